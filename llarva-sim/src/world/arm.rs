//! Building the arm: the robot's links and fingers as a rapier multibody with position motors,
//! from the [`Robot`] table. It builds once; moving the arm is the stepping module's job.

use super::*;

/// The arm in rapier: body handles of the base, the links and the fingers, and the multibody
/// link ids in joint order.
#[derive(Debug, Clone)]
pub(super) struct Arm {
    pub(super) bodies: Vec<RigidBodyHandle>,
    /// Multibody link ids of the moving links, then the two fingers.
    pub(super) link_ids: Vec<usize>,
    pub(super) finger_ids: [usize; 2],
    pub(super) multibody: MultibodyIndex,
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

    // Two fingers sliding along the gripper's +y and -y.
    let finger_frame = mount * Pose::from_translation(DVec3::new(0.0, 0.0, g.finger_base_z_m));
    let last_world = *base * *frames.last().unwrap_or(&Pose::IDENTITY);
    let mut fingers = Vec::with_capacity(2);
    for side in [1.0, -1.0] {
        let x_to_side = Pose::new(
            DVec3::ZERO,
            DQuat::from_rotation_arc(DVec3::X, DVec3::new(0.0, side, 0.0)),
        );
        let open = g.finger_travel_m;
        let start =
            last_world * finger_frame * Pose::from_translation(DVec3::new(0.0, side * open, 0.0));
        let body = physics.insert_body(
            RigidBodyBuilder::dynamic()
                .gravity_scale(0.0)
                .can_sleep(false)
                .pose(start.to_rapier()),
        );
        let fh = g.finger_half_extents_m;
        let c = ColliderBuilder::cuboid(fh[0] as f32, fh[1] as f32, fh[2] as f32)
            .translation(Vector::new(0.0, (side * fh[1]) as f32, fh[2] as f32))
            .mass(g.finger_mass_kg as f32)
            .friction(1.0)
            .collision_groups(groups(GROUP_HAND))
            .user_data(colours.len() as u128);
        colours.push((FINGER_COLOUR, SEGMENT_ROBOT));
        physics.insert_collider(c, Some(body));
        let data = GenericJointBuilder::new(JointAxesMask::LOCKED_PRISMATIC_AXES)
            .local_frame1((finger_frame * x_to_side).to_rapier())
            .local_frame2(x_to_side.to_rapier())
            .limits(JointAxis::LinX, [0.0, open as f32])
            .motor_model(JointAxis::LinX, MotorModel::ForceBased)
            .motor_position(
                JointAxis::LinX,
                open as f32,
                s.finger_stiffness_n_m as f32,
                s.finger_damping_n_s_m as f32,
            )
            .motor_max_force(JointAxis::LinX, g.max_force_n.min(s.squeeze_force_n) as f32)
            .build();
        physics
            .insert_multibody_joint(last, body, data)
            .ok_or(SimError::EpisodeState("rapier refused a finger joint"))?;
        fingers.push(body);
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
    let finger_ids = [
        link_of(physics, fingers[0])?.id,
        link_of(physics, fingers[1])?.id,
    ];
    Ok(Arm {
        bodies,
        link_ids,
        finger_ids,
        multibody: first.multibody,
    })
}
