//! Every task passes its expert check on a few seeds, on both robots; the 100-episode figures
//! come from `examples/expert_success.rs` in release mode.

#![allow(clippy::unwrap_used)] // helpers outside #[test] functions unwrap too

use llarva_sim::{evaluate, ControlMode, EnvConfig, ExpertPolicy, RobotKind, Task};

fn config(robot: RobotKind, control: ControlMode) -> EnvConfig {
    EnvConfig {
        robot,
        control,
        render_images: false,
        ..EnvConfig::default()
    }
}

#[test]
fn expert_solves_every_task_with_the_franka() {
    let config = config(RobotKind::Franka, ControlMode::JointVelocity);
    for task in Task::ALL {
        let outcomes = evaluate(&mut ExpertPolicy::new(), &config, task, &[0, 1]).unwrap();
        for o in &outcomes {
            assert!(
                o.success,
                "{task} seed {} failed after {} steps",
                o.seed, o.steps
            );
            assert!(o.steps < task.step_limit());
        }
    }
}

#[test]
fn expert_solves_every_task_with_the_sawyer() {
    let config = config(RobotKind::Sawyer, ControlMode::JointVelocity);
    for task in Task::ALL {
        let outcomes = evaluate(&mut ExpertPolicy::new(), &config, task, &[2]).unwrap();
        assert!(outcomes[0].success, "{task} failed with the Sawyer");
    }
}

#[test]
fn expert_works_in_every_control_mode() {
    for control in ControlMode::ALL {
        let config = config(RobotKind::Franka, control);
        let outcomes =
            evaluate(&mut ExpertPolicy::new(), &config, Task::PickAndLift, &[3]).unwrap();
        assert!(
            outcomes[0].success,
            "pick_and_lift failed under {control} control"
        );
    }
}

#[test]
fn chunked_expert_succeeds_like_the_single_step_one() {
    let config = config(RobotKind::Franka, ControlMode::DeltaJointPosition);
    let outcomes = evaluate(
        &mut ExpertPolicy::new().with_chunk(8),
        &config,
        Task::ReachTarget,
        &[4, 5],
    )
    .unwrap();
    assert!(outcomes.iter().all(|o| o.success));
}

#[test]
fn feedback_expert_solves_every_task_in_every_mode() {
    let franka = config(RobotKind::Franka, ControlMode::JointVelocity);
    for task in Task::ALL {
        let outcomes = evaluate(
            &mut ExpertPolicy::new().with_feedback(),
            &franka,
            task,
            &[0, 1],
        )
        .unwrap();
        for o in &outcomes {
            assert!(
                o.success,
                "{task} seed {} failed after {} steps",
                o.seed, o.steps
            );
        }
    }
    let sawyer = config(RobotKind::Sawyer, ControlMode::JointVelocity);
    let outcomes = evaluate(
        &mut ExpertPolicy::new().with_feedback(),
        &sawyer,
        Task::PickAndLift,
        &[2],
    )
    .unwrap();
    assert!(outcomes[0].success, "pick_and_lift failed with the Sawyer");
    for control in ControlMode::ALL {
        let config = config(RobotKind::Franka, control);
        let outcomes = evaluate(
            &mut ExpertPolicy::new().with_feedback(),
            &config,
            Task::PickAndLift,
            &[3],
        )
        .unwrap();
        assert!(
            outcomes[0].success,
            "pick_and_lift failed under {control} control"
        );
    }
    let chunked = config(RobotKind::Franka, ControlMode::DeltaJointPosition);
    let outcomes = evaluate(
        &mut ExpertPolicy::new().with_feedback().with_chunk(8),
        &chunked,
        Task::ReachTarget,
        &[4],
    )
    .unwrap();
    assert!(outcomes[0].success, "the chunked feedback expert failed");
}

#[test]
fn the_feedback_expert_answers_a_state_not_a_time() {
    use llarva_sim::{Env, Policy};
    let mut env = Env::new(config(RobotKind::Franka, ControlMode::JointVelocity)).unwrap();
    let start = env.reset(Task::ReachTarget, 7).unwrap();
    // Asked three times about the same state (as if the arm had not moved), the feedback
    // expert gives the same command; the planned expert's clock moves on.
    for (mut expert, same) in [
        (ExpertPolicy::new().with_feedback(), true),
        (ExpertPolicy::new(), false),
    ] {
        expert.reset(&env).unwrap();
        let first = expert.act(&start).unwrap();
        expert.act(&start).unwrap();
        let third = expert.act(&start).unwrap();
        assert_eq!(first == third, same, "feedback: {same}");
    }
}
