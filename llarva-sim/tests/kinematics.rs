//! The rapier multibody follows the robot data, and IK inverts FK.

#![allow(clippy::unwrap_used)] // helpers outside #[test] functions unwrap too

use llarva_sim::glam::DVec3;
use llarva_sim::{IkOptions, Robot, RobotKind, World};
use proptest::prelude::*;

#[test]
fn the_rapier_arm_matches_forward_kinematics() {
    for kind in RobotKind::ALL {
        let robot = kind.robot();
        let q = [0.3, -0.5, 0.4, -1.9, -0.3, 1.6, 0.6];
        let world = World::builder()
            .robot(robot.clone())
            .joints(q.to_vec())
            .build()
            .unwrap();
        let measured = world.joint_positions();
        for (a, b) in measured.iter().zip(&q) {
            assert!((a - b).abs() < 1e-3, "{kind}: joint {a} vs {b}");
        }
        let expected = world.base() * robot.tcp_pose(&q).unwrap();
        let tcp = world.tcp_pose();
        assert!(
            (tcp.translation - expected.translation).length() < 2e-3,
            "{kind}"
        );
    }
}

fn within_limits(robot: &Robot) -> impl Strategy<Value = Vec<f64>> {
    let ranges: Vec<_> = robot
        .joints
        .iter()
        .map(|j| (j.lower_rad + 0.3)..(j.upper_rad - 0.3))
        .collect();
    ranges
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(48))]

    #[test]
    fn ik_recovers_a_reachable_pose_from_a_nearby_seed(
        q in within_limits(&Robot::franka()),
        nudge in prop::collection::vec(-0.05f64..0.05, 7),
    ) {
        let robot = Robot::franka();
        let goal = robot.tcp_pose(&q).unwrap();
        let seed: Vec<f64> = q.iter().zip(&nudge).map(|(a, b)| a + b).collect();
        let ik = robot.inverse_kinematics(&goal, &seed, &IkOptions { max_iterations: 300, ..IkOptions::default() }).unwrap();
        for (v, j) in ik.joints.iter().zip(&robot.joints) {
            prop_assert!(*v >= j.lower_rad && *v <= j.upper_rad);
        }
        let reached = robot.tcp_pose(&ik.joints).unwrap();
        prop_assert!((reached.translation - goal.translation).length() < 2e-3,
            "error {:?}", reached.translation - goal.translation);
        prop_assert!(reached.rotation.angle_between(goal.rotation) < 1e-2);
    }

    #[test]
    fn tcp_is_a_rigid_offset_from_the_flange(q in within_limits(&Robot::sawyer())) {
        let robot = Robot::sawyer();
        let flange = robot.flange_pose(&q).unwrap();
        let tcp = robot.tcp_pose(&q).unwrap();
        let d = flange.inverse().transform_point(tcp.translation);
        prop_assert!((d - DVec3::new(0.0, 0.0, robot.gripper.tcp_z_m)).length() < 1e-9);
    }
}
