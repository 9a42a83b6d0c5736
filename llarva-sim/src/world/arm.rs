//! Building the arm: the robot's links as a rapier multibody with position motors, and the two
//! fingers as colliders on the last link, from the [`Robot`] table. It builds once; moving the
//! arm and the fingers is the stepping module's job.
//!
//! The fingers are not bodies of their own: a finger on a prismatic joint, whether in the
//! multibody (9 dof) or on an impulse joint to it, made the solver carry its coupling to the
//! whole arm every iteration, and that was most of a physics step (docs/sim.md). As colliders
//! of the last link they push on the arm through their contacts as before, the multibody has
//! the arm's 7 dof, and the world slides them along the gripper's y axis itself, stopping each
//! where a cast of its box meets something.

use super::*;

/// The arm in rapier: body handles of the base and the links, the multibody link ids in joint
/// order, and the fingers.
#[derive(Debug, Clone)]
pub(super) struct Arm {
    pub(super) bodies: Vec<RigidBodyHandle>,
    /// Multibody link ids of the moving links.
    pub(super) link_ids: Vec<usize>,
    pub(super) multibody: MultibodyIndex,
    /// The fingers along the gripper's +y and -y.
    pub(super) fingers: [Finger; 2],
}

/// One finger: its collider on the last link and where it slides.
#[derive(Debug, Clone, Copy)]
pub(super) struct Finger {
    pub(super) collider: ColliderHandle,
    /// The finger's pose in the last link's frame at zero opening.
    pub(super) frame: Pose,
    /// +1 or -1: the finger opens along the frame's `side * y`.
    pub(super) side: f64,
    /// The finger box's centre in the finger's frame (its inner face is on the frame's origin).
    pub(super) box_offset: DVec3,
}

impl Finger {
    /// The collider's pose in the last link's frame at `opening_m`.
    pub(super) fn collider_pose(&self, opening_m: f64) -> Pose {
        self.frame
            * Pose::from_translation(DVec3::new(0.0, self.side * opening_m, 0.0) + self.box_offset)
    }

    /// The direction the finger opens along, in the last link's frame.
    pub(super) fn opening_axis(&self) -> DVec3 {
        self.frame.transform_vector(DVec3::new(0.0, self.side, 0.0))
    }
}

pub(super) fn build_arm(
    physics: &mut PhysicsWorld,
    robot: &Robot,
    base: &Pose,
    joints: &[f64],
    s: &PhysicsSettings,
    colours: &mut Vec<(Rgb, u16)>,
) -> Result<Arm, SimError> {
    let frames = robot.link_poses(joints)?;
    let dof = robot.dof();
    let mut bodies = Vec::with_capacity(dof + 1);
    // Joint frames in rapier turn their x axis onto our z axis: revolute joints turn about z.
    let x_to_z = Pose::new(
        DVec3::ZERO,
        DQuat::from_rotation_y(-std::f64::consts::FRAC_PI_2),
    );
    for (i, frame) in frames.iter().enumerate() {
        let world = *base * *frame;
        let builder = if i == 0 {
            RigidBodyBuilder::fixed()
        } else {
            RigidBodyBuilder::dynamic()
                .gravity_scale(0.0)
                .can_sleep(false)
        };
        let body = physics.insert_body(builder.pose(world.to_rapier()));
        // A capsule from this link's origin to the next joint's origin (or the flange).
        let next = if i < dof {
            robot.joints[i].origin.translation
        } else {
            robot.flange.translation
        };
        let radius = robot.link_radii_m.get(i).copied().unwrap_or(0.05);
        let shape = Shape::Capsule {
            a: DVec3::ZERO,
            b: next,
            radius_m: radius,
        };
        let colour = if i % 2 == 0 { ARM_COLOUR } else { JOINT_COLOUR };
        let c = shape
            .collider()
            .density(400.0)
            .collision_groups(groups(GROUP_ARM))
            .user_data(colours.len() as u128);
        colours.push((colour, SEGMENT_ROBOT));
        physics.insert_collider(c, Some(body));
        bodies.push(body);
    }
    // The palm, on the last link.
    let g = &robot.gripper;
    let mount = robot.flange * robot.gripper_mount;
    let last = *bodies
        .last()
        .ok_or(SimError::EpisodeState("robot has no links"))?;
    let palm = mount * Pose::from_translation(DVec3::new(0.0, 0.0, g.palm_center_z_m));
    let h = g.palm_half_extents_m;
    let c = ColliderBuilder::cuboid(h[0] as f32, h[1] as f32, h[2] as f32)
        .position(palm.to_rapier())
        .density(400.0)
        .collision_groups(groups(GROUP_HAND))
        .user_data(colours.len() as u128);
    colours.push((ARM_COLOUR, SEGMENT_ROBOT));
    physics.insert_collider(c, Some(last));

    let mut joint_handles = Vec::with_capacity(dof);
    for (i, joint) in robot.joints.iter().enumerate() {
        let data = GenericJointBuilder::new(JointAxesMask::LOCKED_REVOLUTE_AXES)
            .local_frame1((joint.origin * x_to_z).to_rapier())
            .local_frame2(x_to_z.to_rapier())
            .limits(
                JointAxis::AngX,
                [joint.lower_rad as f32, joint.upper_rad as f32],
            )
            .motor_position(
                JointAxis::AngX,
                joints[i] as f32,
                s.joint_stiffness as f32,
                s.joint_damping as f32,
            )
            .build();
        let handle = physics
            .insert_multibody_joint(bodies[i], bodies[i + 1], data)
            .ok_or(SimError::EpisodeState("rapier refused an arm joint"))?;
        joint_handles.push(handle);
    }

    // Two fingers sliding along the gripper's +y and -y, open.
    let finger_frame = mount * Pose::from_translation(DVec3::new(0.0, 0.0, g.finger_base_z_m));
    let fh = g.finger_half_extents_m;
    let mut fingers = Vec::with_capacity(2);
    for side in [1.0, -1.0] {
        let mut finger = Finger {
            collider: ColliderHandle::invalid(),
            frame: finger_frame,
            side,
            box_offset: DVec3::new(0.0, side * fh[1], fh[2]),
        };
        let c = ColliderBuilder::cuboid(fh[0] as f32, fh[1] as f32, fh[2] as f32)
            .position(finger.collider_pose(g.finger_travel_m).to_rapier())
            .mass(g.finger_mass_kg as f32)
            .friction(1.0)
            .collision_groups(groups(GROUP_HAND))
            .user_data(colours.len() as u128);
        colours.push((FINGER_COLOUR, SEGMENT_ROBOT));
        finger.collider = physics.insert_collider(c, Some(last));
        fingers.push(finger);
    }
    let link_of = |physics: &PhysicsWorld, body: RigidBodyHandle| {
        physics
            .multibody_joints
            .rigid_body_link(body)
            .copied()
            .ok_or(SimError::EpisodeState(
                "an arm link is not in the multibody",
            ))
    };
    let first = link_of(physics, bodies[1])?;
    let mut link_ids = Vec::with_capacity(dof);
    for body in &bodies[1..] {
        link_ids.push(link_of(physics, *body)?.id);
    }
    Ok(Arm {
        bodies,
        link_ids,
        multibody: first.multibody,
        fingers: [fingers[0], fingers[1]],
    })
}
