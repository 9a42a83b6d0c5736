//! Keyframe control: an action is the next TCP pose, reached over many control ticks; a pose
//! out of reach or behind an obstacle ends its segment short, reported, never an error.

#![allow(clippy::unwrap_used)]

use llarva_sim::glam::DVec3;
use llarva_sim::{
    evaluate, keyframe_values, Action, ControlMode, Env, EnvConfig, ExpertPolicy, Policy,
    RobotKind, SegmentEnd, Task, TABLE_TOP_Z_M,
};

fn config(robot: RobotKind) -> EnvConfig {
    EnvConfig {
        robot,
        control: ControlMode::EndEffectorKeyframe,
        render_images: false,
        ..EnvConfig::default()
    }
}

/// The keyframe `offset` (metres) from where the gripper is, pointing as it does.
fn keyframe_at(env: &mut Env, offset: DVec3, open: bool) -> Action {
    let mut tcp = env.observe().unwrap().tcp;
    tcp.translation += offset;
    Action::new(
        ControlMode::EndEffectorKeyframe,
        keyframe_values(&tcp).to_vec(),
        if open { 1.0 } else { 0.0 },
    )
}

#[test]
fn a_keyframe_is_reached_over_many_ticks_and_counts_as_one_step() {
    for robot in [RobotKind::Franka, RobotKind::Sawyer] {
        let mut env = Env::new(config(robot)).unwrap();
        env.reset(Task::PickAndLift, 3).unwrap();
        let offset = DVec3::new(0.1, 0.05, -0.1);
        let goal = env.observe().unwrap().tcp.translation + offset;
        let action = keyframe_at(&mut env, offset, true);
        let out = env.step(&action).unwrap();
        assert_eq!(out.segment, SegmentEnd::Arrived, "{robot}");
        assert!(
            out.ticks > 10,
            "{robot}: a 15 cm move took {} ticks",
            out.ticks
        );
        assert_eq!((env.steps(), env.ticks()), (1, out.ticks));
        assert_eq!(out.observation.step, 1);
        let off = (out.observation.tcp.translation - goal).length();
        assert!(off < 0.005, "{robot}: arrived {off} m from the keyframe");
    }
}

#[test]
fn a_keyframe_out_of_reach_ends_its_segment_short_and_the_episode_goes_on() {
    let mut env = Env::new(config(RobotKind::Franka)).unwrap();
    env.reset(Task::ReachTarget, 0).unwrap();
    let far = keyframe_at(&mut env, DVec3::new(2.0, 0.0, 0.0), true);
    let out = env.step(&far).unwrap();
    assert_eq!(out.segment, SegmentEnd::Unreachable);
    assert!(!out.done);
    // The arm stopped where the path left its reach, and takes the next keyframe from there.
    let back = keyframe_at(&mut env, DVec3::new(-0.05, 0.0, 0.0), true);
    assert_eq!(env.step(&back).unwrap().segment, SegmentEnd::Arrived);
}

#[test]
fn a_keyframe_inside_the_table_is_blocked() {
    let mut env = Env::new(config(RobotKind::Franka)).unwrap();
    env.reset(Task::ReachTarget, 0).unwrap();
    let z = env.observe().unwrap().tcp.translation.z;
    let down = keyframe_at(
        &mut env,
        DVec3::new(0.0, 0.0, TABLE_TOP_Z_M - 0.1 - z),
        true,
    );
    let out = env.step(&down).unwrap();
    assert_eq!(
        out.segment,
        SegmentEnd::Blocked,
        "after {} ticks",
        out.ticks
    );
    assert!(out.observation.tcp.translation.z > TABLE_TOP_Z_M - 0.02);
}

#[test]
fn the_episode_limit_counts_keyframes() {
    let mut env = Env::new(config(RobotKind::Franka)).unwrap();
    env.reset(Task::PickAndLift, 0).unwrap();
    let stay = keyframe_at(&mut env, DVec3::ZERO, true);
    let limit = Task::PickAndLift.keyframe_limit();
    assert_eq!(env.action_limit(), Some(limit));
    for k in 1..=limit {
        let out = env.step(&stay).unwrap();
        assert_eq!(out.done, k == limit, "keyframe {k}");
    }
    assert!(env.step(&stay).is_err(), "the episode is over");
}

#[test]
fn bad_keyframes_are_refused_and_leave_the_world_untouched() {
    let mut env = Env::new(config(RobotKind::Franka)).unwrap();
    env.reset(Task::ReachTarget, 0).unwrap();
    let before = env.world().unwrap().physics_steps();
    for bad in [
        Action::new(
            ControlMode::EndEffectorKeyframe,
            vec![0.4, 0.0, f64::NAN, 0.0, 0.0, 0.0],
            1.0,
        ),
        Action::new(ControlMode::EndEffectorKeyframe, vec![0.4, 0.0, 1.0], 1.0),
        Action::new(ControlMode::JointVelocity, vec![0.0; 7], 1.0),
    ] {
        assert!(env.step(&bad).is_err(), "{bad:?}");
    }
    assert_eq!(env.world().unwrap().physics_steps(), before);
    assert_eq!(env.steps(), 0);
}

#[test]
fn the_expert_solves_tasks_in_a_few_keyframes_and_the_same_way_twice() {
    let seeds = [0, 1, 2];
    for robot in [RobotKind::Franka, RobotKind::Sawyer] {
        for task in [Task::PickAndLift, Task::OpenDrawer] {
            let first = evaluate(&mut ExpertPolicy::new(), &config(robot), task, &seeds).unwrap();
            for o in &first {
                assert!(o.success, "{robot} {task} seed {}", o.seed);
                assert!(o.steps <= 6 && o.ticks > 4 * o.steps, "{o:?}");
                assert_eq!(o.short_keyframes, 0, "{o:?}");
            }
            let again = evaluate(&mut ExpertPolicy::new(), &config(robot), task, &seeds).unwrap();
            let ticks =
                |v: &[llarva_sim::EpisodeOutcome]| v.iter().map(|o| o.ticks).collect::<Vec<_>>();
            assert_eq!(ticks(&first), ticks(&again));
        }
    }
}

#[test]
fn the_expert_passes_every_stage_before_it_succeeds() {
    for task in Task::ALL {
        let mut env = Env::new(config(RobotKind::Franka)).unwrap();
        let mut observation = env.reset(task, 4).unwrap();
        assert_eq!(env.scene().unwrap().stages_reached(), 0, "{task}");
        let mut expert = ExpertPolicy::new();
        expert.reset(&env).unwrap();
        let mut solved = false;
        let mut before = 0;
        'episode: while !solved && env.steps() < task.keyframe_limit() {
            for action in expert.act(&observation).unwrap() {
                let outcome = env.step(&action).unwrap();
                observation = outcome.observation;
                // The stages are counted on the ticks before success, not filled in by it.
                let reached = env.scene().unwrap().stages_reached();
                if outcome.success {
                    assert_eq!(reached, task.stages().len(), "{task}");
                    solved = true;
                    break 'episode;
                }
                assert!(reached >= before, "{task}: stages are never lost");
                before = reached;
            }
        }
        assert!(solved, "{task}: the expert did not solve seed 4");
    }
    // An episode that does nothing reaches no stage, and says so.
    let still = evaluate(
        &mut Still,
        &config(RobotKind::Franka),
        Task::PutInDrawer,
        &[4],
    )
    .unwrap();
    assert_eq!(still[0].stages_reached, Some(0));
}

/// A policy that keeps the gripper where it is.
struct Still;

impl Policy for Still {
    fn name(&self) -> &str {
        "still"
    }

    fn act(
        &mut self,
        observation: &llarva_sim::Observation,
    ) -> Result<Vec<Action>, llarva_sim::SimError> {
        Ok(vec![Action::new(
            ControlMode::EndEffectorKeyframe,
            keyframe_values(&observation.tcp).to_vec(),
            1.0,
        )])
    }
}
