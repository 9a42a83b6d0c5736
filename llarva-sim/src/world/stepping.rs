//! Commands and time: joint targets, the gripper, stepping one control period with physics
//! substeps, and welding a graspable object between the pads to the hand (and releasing it).
//!
//! Building the world and querying objects live beside this file.

use super::*;

/// How far a sliding finger stops short of what it meets, metres.
const FINGER_SKIN_M: f64 = 0.0005;

impl World {
    /// Sets joint position targets (radians), clamped into the joint limits. Non-finite values
    /// are an error and change nothing.
    pub fn set_joint_targets(&mut self, targets: &[f64]) -> Result<(), SimError> {
        self.robot.check_joints("joint targets", targets)?;
        let mut t = targets.to_vec();
        self.robot.clamp_to_limits(&mut t);
        self.joint_targets = t;
        Ok(())
    }

    /// Opens or closes the gripper. Closing on a graspable object between the pads welds it to the
    /// hand (checked during [`World::step`]); opening releases it.
    pub fn set_gripper(&mut self, open: bool) {
        self.gripper_open = open;
        if open {
            self.release();
        }
    }

    pub(super) fn release(&mut self) {
        if let Some((joint, object)) = self.weld.take() {
            self.physics.remove_impulse_joint(joint);
            self.set_hand_contacts(object, true);
        }
        self.held_fingers = None;
    }

    /// Turns contacts between an object and the hand on or off. A welded object does not touch
    /// the fingers: squeezing it through contacts while the weld also holds it makes the two
    /// fight and drags the arm.
    pub(super) fn set_hand_contacts(&mut self, object: ObjectHandle, on: bool) {
        let Some(body) = self.objects.get(object.0).map(|o| o.body) else {
            return;
        };
        let colliders: Vec<ColliderHandle> = self
            .physics
            .bodies
            .get(body)
            .map(|b| b.colliders().to_vec())
            .unwrap_or_default();
        for handle in colliders {
            if let Some(c) = self.physics.colliders.get_mut(handle) {
                let mut g = c.collision_groups();
                g.filter = if on {
                    g.filter | GROUP_HAND
                } else {
                    g.filter & !GROUP_HAND
                };
                c.set_collision_groups(g);
            }
        }
    }

    /// Places the arm at `joints` (radians, clamped into the limits) at rest, with matching
    /// targets; for resets. Welds are released.
    pub fn teleport_joints(&mut self, joints: &[f64], fingers_open: bool) -> Result<(), SimError> {
        self.robot.check_joints("joint positions", joints)?;
        let mut q = joints.to_vec();
        self.robot.clamp_to_limits(&mut q);
        self.release();
        let finger = if fingers_open {
            self.robot.gripper.finger_travel_m
        } else {
            0.0
        };
        let link_ids = self.arm.link_ids.clone();
        let Some(mb) = self
            .physics
            .multibody_joints
            .get_multibody_mut(self.arm.multibody)
        else {
            return Err(SimError::EpisodeState("the arm's multibody is missing"));
        };
        for (&id, &target) in link_ids.iter().zip(&q) {
            if let Some(link) = mb.link_mut(id) {
                let current = link.joint.coords()[3];
                link.joint.apply_displacement(&[target as f32 - current]);
            }
        }
        mb.generalized_velocity_mut().fill(0.0);
        mb.forward_kinematics(&self.physics.bodies, true);
        mb.update_rigid_bodies(&mut self.physics.bodies, true);
        self.finger_openings = [finger; 2];
        for (f, opening) in self.arm.fingers.into_iter().zip(self.finger_openings) {
            if let Some(c) = self.physics.colliders.get_mut(f.collider) {
                c.set_position_wrt_parent(f.collider_pose(opening).to_rapier());
            }
        }
        self.joint_targets = q;
        self.gripper_open = fingers_open;
        self.apply_motor_targets(&self.joint_targets.clone(), &vec![0.0; self.robot.dof()]);
        self.refresh_queries();
        Ok(())
    }

    /// Notes that collider poses or the query structure lag behind a change until the next
    /// physics step. (rapier's collision-only update would also clear the change flags the
    /// physics pipeline needs to register new bodies, so it is not used.)
    pub(super) fn refresh_queries(&mut self) {
        self.stale = true;
    }

    /// Whether objects were added or moved since the last physics step: rendering and scene
    /// queries see them only after the next [`World::step`] or [`World::settle`].
    pub fn is_stale(&self) -> bool {
        self.stale
    }

    /// Steps physics `physics_steps` times with the current targets, so that new objects come to
    /// rest and the query structure catches up.
    pub fn settle(&mut self, physics_steps: usize) {
        let targets = self.joint_targets.clone();
        self.apply_motor_targets(&targets, &vec![0.0; targets.len()]);
        for _ in 0..physics_steps {
            self.move_fingers();
            self.physics_step();
        }
    }

    fn apply_motor_targets(&mut self, targets: &[f64], velocities: &[f64]) {
        let s = self.settings;
        let link_ids = self.arm.link_ids.clone();
        let Some(mb) = self
            .physics
            .multibody_joints
            .get_multibody_mut(self.arm.multibody)
        else {
            return;
        };
        for ((&id, &t), &v) in link_ids.iter().zip(targets).zip(velocities) {
            if let Some(link) = mb.link_mut(id) {
                link.joint.data.set_motor(
                    JointAxis::AngX,
                    t as f32,
                    v as f32,
                    s.joint_stiffness as f32,
                    s.joint_damping as f32,
                );
            }
        }
    }

    /// Advances one control period: the motor targets move linearly from the previous targets to
    /// the current ones over the substeps (with the matching feed-forward velocity), then the
    /// grasp weld is updated.
    pub fn step(&mut self) {
        let substeps = self.settings.substeps;
        let start = self.motor_targets();
        let end = self.joint_targets.clone();
        let velocities: Vec<f64> = start
            .iter()
            .zip(&end)
            .map(|(a, b)| (b - a) / self.settings.control_dt_s)
            .collect();
        for k in 1..=substeps {
            let s = k as f64 / substeps as f64;
            let t: Vec<f64> = start
                .iter()
                .zip(&end)
                .map(|(a, b)| a + (b - a) * s)
                .collect();
            self.apply_motor_targets(&t, &velocities);
            self.move_fingers();
            self.physics_step();
        }
        self.apply_motor_targets(&end, &vec![0.0; end.len()]);
        if self.gripper_open {
            self.closed_ticks = 0;
        } else {
            self.closed_ticks += 1;
            // The fingers get a few ticks to close onto the object before it is welded.
            if self.weld.is_none() && self.closed_ticks >= 3 {
                self.try_weld();
            }
        }
    }

    /// Slides each finger toward its target (open, closed, or where it held an object) by at
    /// most `finger_speed_m_s` times one physics step, stopping short of the first collider a
    /// cast of its box meets on the way (the table, furniture, an object not welded to the
    /// hand). The fingers are colliders of the last link, so what they touch pushes on the arm.
    fn move_fingers(&mut self) {
        let travel_m = self.robot.gripper.finger_travel_m;
        let targets = match self.held_fingers {
            Some(held) => held,
            None if self.gripper_open => [travel_m; 2],
            None => [0.0; 2],
        };
        if targets == self.finger_openings {
            return;
        }
        let step_m =
            self.settings.finger_speed_m_s * f64::from(self.physics.integration_parameters.dt);
        let last_body = self.arm.bodies[self.robot.dof()];
        let last = self.last_link_pose();
        let h = self.robot.gripper.finger_half_extents_m;
        let shape = Cuboid::new(Vector::new(h[0] as f32, h[1] as f32, h[2] as f32));
        // What the hand touches, the hand itself aside; a cast that starts in contact and moves
        // away is free to go.
        let filter = QueryFilter::new()
            .groups(groups(GROUP_HAND))
            .exclude_rigid_body(last_body);
        let options = rapier3d::parry::query::ShapeCastOptions {
            max_time_of_impact: 1.0,
            target_distance: 0.0,
            stop_at_penetration: false,
            compute_impact_geometry_on_penetration: false,
        };
        for (i, f) in self.arm.fingers.into_iter().enumerate() {
            let from = self.finger_openings[i];
            let wanted = (targets[i] - from).clamp(-step_m, step_m);
            if wanted == 0.0 {
                continue;
            }
            let direction = last.transform_vector(f.opening_axis() * wanted.signum());
            let hit = self.physics.query_pipeline_with_filter(filter).cast_shape(
                &(last * f.collider_pose(from)).to_rapier(),
                to_vector(direction * wanted.abs()),
                &shape,
                options,
            );
            let moved = hit.map_or(wanted.abs(), |(_, hit)| {
                (f64::from(hit.time_of_impact) * wanted.abs() - FINGER_SKIN_M).max(0.0)
            });
            let opening = (from + wanted.signum() * moved).clamp(0.0, travel_m);
            self.finger_openings[i] = opening;
            if let Some(c) = self.physics.colliders.get_mut(f.collider) {
                c.set_position_wrt_parent(f.collider_pose(opening).to_rapier());
            }
        }
    }

    /// Steps physics once without touching the motors; for benchmarks.
    pub fn physics_step(&mut self) {
        self.physics.step();
        self.physics_steps += 1;
        self.stale = false;
    }

    fn motor_targets(&self) -> Vec<f64> {
        let Some(mb) = self.multibody() else {
            return self.joint_targets.clone();
        };
        self.arm
            .link_ids
            .iter()
            .zip(&self.joint_targets)
            .map(|(&id, &fallback)| {
                mb.link(id)
                    .and_then(|l| l.joint.data.motor(JointAxis::AngX))
                    .map_or(fallback, |m| f64::from(m.target_pos))
            })
            .collect()
    }

    /// The graspable object whose centre lies in the closing region between the pads, if any.
    pub fn object_between_pads(&self) -> Option<ObjectHandle> {
        let tcp = self.tcp_pose();
        let g = &self.robot.gripper;
        let reach_y = g.finger_travel_m + 0.01;
        let mut best: Option<(f64, ObjectHandle)> = None;
        for (i, object) in self.objects.iter().enumerate() {
            if !object.graspable || object.kind != BodyKind::Dynamic {
                continue;
            }
            let handle = ObjectHandle(i);
            let Ok(pose) = self.object_pose(handle) else {
                continue;
            };
            // Any part whose centre is between the pads counts (a drawer's handle, say).
            for part in &object.parts {
                let centre = (pose * part.local).translation;
                let local = tcp.inverse().transform_point(centre);
                let inside = local.x.abs() < 0.025
                    && local.y.abs() < reach_y
                    && local.z.abs() < g.finger_half_extents_m[2] + 0.01;
                if inside {
                    let d = local.length();
                    if best.is_none_or(|(b, _)| d < b) {
                        best = Some((d, handle));
                    }
                }
            }
        }
        best.map(|(_, h)| h)
    }

    fn try_weld(&mut self) {
        let Some(object) = self.object_between_pads() else {
            return;
        };
        // The fingers must have closed onto something, not onto each other.
        let [a, b] = self.finger_positions_m();
        if a + b < 0.004 {
            return;
        }
        let hand_body = self.arm.bodies[self.robot.dof()];
        let object_body = self.objects[object.0].body;
        let (Some(hand), Some(obj)) = (
            self.physics.bodies.get(hand_body),
            self.physics.bodies.get(object_body),
        ) else {
            return;
        };
        let rel = hand.position().inverse() * *obj.position();
        let joint = FixedJointBuilder::new()
            .local_frame1(rel)
            .local_frame2(rapier3d::math::Pose::IDENTITY)
            .contacts_enabled(false)
            .build();
        let handle = self
            .physics
            .insert_impulse_joint(hand_body, object_body, joint);
        self.weld = Some((handle, object));
        self.set_hand_contacts(object, false);
        self.held_fingers = Some([a, b]);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn closing_on_a_cube_welds_it_and_opening_releases_it() {
        // The hand straddles a cube on the table.
        let robot = Robot::franka();
        let base = World::builder().build().unwrap().base();
        let at = DVec3::new(0.45, 0.0, TABLE_TOP_Z_M + 0.02);
        let goal = base.inverse() * Pose::new(at, crate::down(0.0));
        let ik = robot
            .inverse_kinematics(&goal, &robot.ready_pose, &crate::IkOptions::default())
            .unwrap();
        assert!(ik.converged);
        let mut world = World::builder().joints(ik.joints).build().unwrap();
        let cube = world
            .insert_object(
                ObjectBuilder::cuboid(DVec3::splat(0.02)).pose(Pose::from_translation(at)),
            )
            .unwrap();
        world.settle(5);
        assert_eq!(world.object_between_pads(), Some(cube));
        world.set_gripper(false);
        for _ in 0..4 {
            world.step();
        }
        assert_eq!(world.grasped(), Some(cube));
        let [a, b] = world.finger_positions_m();
        assert!(
            (a + b - 0.04).abs() < 0.006,
            "fingers {a} + {b} around a 0.04 m cube"
        );
        // Held, it rises with the hand.
        let mut q = world.joint_positions();
        q[3] += 0.3;
        world.set_joint_targets(&q).unwrap();
        for _ in 0..10 {
            world.step();
        }
        let held = world.object_pose(cube).unwrap().translation;
        assert!(held.z > at.z + 0.03, "{held:?}");
        assert!((held - world.tcp_pose().translation).length() < 0.01);
        world.set_gripper(true);
        world.step();
        assert_eq!(world.grasped(), None);
    }
}
