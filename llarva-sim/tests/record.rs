//! Episodes survive a round trip through disk, and their traces come from the camera.

#![allow(clippy::unwrap_used)] // helpers outside #[test] functions unwrap too

use llarva_sim::{
    record_episode, record_episode_labelled, record_episode_with, Action, ActionNoise, CameraSpec,
    ControlMode, Env, EnvConfig, Episode, ExpertPolicy, Observation, Policy, SimError, Task,
};

/// The expert's keyframes, 10 cm too high: a policy that always misses reach_target's sphere.
struct TooHigh(ExpertPolicy);

impl Policy for TooHigh {
    fn reset(&mut self, env: &Env) -> Result<(), SimError> {
        self.0.reset(env)
    }

    fn act(&mut self, observation: &Observation) -> Result<Vec<Action>, SimError> {
        let mut chunk = self.0.act(observation)?;
        for action in &mut chunk {
            action.values[2] += 0.10;
        }
        Ok(chunk)
    }
}

#[test]
fn a_labelled_episode_goes_where_the_executor_goes_and_records_the_experts_keyframes() {
    let mut env = Env::new(EnvConfig {
        camera: CameraSpec::front().with_size(32, 32),
        control: ControlMode::EndEffectorKeyframe,
        ..EnvConfig::default()
    })
    .unwrap();
    let task = Task::ReachTarget;
    let (clean, _) = record_episode(&mut env, &mut ExpertPolicy::new(), task, 4).unwrap();
    let target = clean.steps[0].action.clone().unwrap();
    let (episode, outcome) = record_episode_labelled(
        &mut env,
        &mut TooHigh(ExpertPolicy::new()),
        &mut ExpertPolicy::new(),
        task,
        4,
    )
    .unwrap();
    assert!(!outcome.success, "10 cm above the sphere is a miss");
    assert!(
        outcome.steps > 1,
        "the executor tries again: {}",
        outcome.steps
    );
    assert_eq!(episode.steps.len(), outcome.steps + 1);
    for (i, step) in episode.steps[..outcome.steps].iter().enumerate() {
        // The recorded keyframe is the expert's, from the state the executor reached...
        let action = step.action.as_ref().unwrap();
        assert!(
            (action[2] - target[2]).abs() < 0.01,
            "step {i}: recorded z {} where the expert's is {}",
            action[2],
            target[2]
        );
        // ...and the gripper went where the executor sent it, 10 cm above.
        let reached = episode.steps[i + 1].tcp_position_m[2];
        assert!(
            (reached - action[2] - 0.10).abs() < 0.03,
            "step {i}: reached z {reached}, recorded {}",
            action[2]
        );
    }
}

#[test]
fn an_episode_round_trips_through_disk() {
    let mut env = Env::new(EnvConfig {
        camera: CameraSpec::front().with_size(32, 32),
        ..EnvConfig::default()
    })
    .unwrap();
    let (episode, outcome) =
        record_episode(&mut env, &mut ExpertPolicy::new(), Task::ReachTarget, 9).unwrap();
    assert!(outcome.success);
    assert_eq!(episode.steps.len(), outcome.steps + 1);
    assert_eq!(episode.frames.len(), episode.steps.len());
    assert!(episode.steps[..outcome.steps]
        .iter()
        .all(|s| s.action.as_ref().is_some_and(|a| a.len() == 8)));

    let dir = tempfile::tempdir().unwrap();
    let folder = dir.path().join("reach_target").join("episode_000009");
    episode.save(&folder).unwrap();
    assert!(folder.join("episode.json").is_file());
    assert!(folder.join("front_rgb").join("000000.png").is_file());
    // Saving again replaces the folder; no temporary folder is left behind.
    episode.save(&folder).unwrap();
    let leftovers: Vec<_> = std::fs::read_dir(folder.parent().unwrap())
        .unwrap()
        .map(|e| e.unwrap().file_name())
        .collect();
    assert_eq!(leftovers.len(), 1, "{leftovers:?}");

    let back = Episode::load(&folder).unwrap();
    assert_eq!(back, episode);

    // The trace is the TCP projected through the recorded camera, one point per visible frame.
    let trace = episode.trace().unwrap();
    assert!(trace.len() >= episode.steps.len() - 1);
    let first = episode
        .camera
        .project(episode.steps[0].tcp_position_m)
        .unwrap();
    assert_eq!(trace.points()[0].pixel, first);
}

#[test]
fn loading_a_broken_episode_names_the_file() {
    let dir = tempfile::tempdir().unwrap();
    std::fs::write(dir.path().join("episode.json"), "{ not json").unwrap();
    let err = Episode::load(dir.path()).unwrap_err();
    assert!(err.to_string().contains("episode.json"), "{err}");
    let missing = Episode::load(dir.path().join("nowhere")).unwrap_err();
    assert!(missing.to_string().contains("nowhere"), "{missing}");
}

#[test]
fn noisy_execution_records_the_experts_clean_commands() {
    for control in [ControlMode::JointVelocity, ControlMode::DeltaEndEffector] {
        let mut env = Env::new(EnvConfig {
            camera: CameraSpec::front().with_size(16, 16),
            control,
            ..EnvConfig::default()
        })
        .unwrap();
        let task = Task::ReachTarget;
        let (clean, _) = record_episode(&mut env, &mut ExpertPolicy::new(), task, 4).unwrap();
        let same = record_episode_with(
            &mut env,
            &mut ExpertPolicy::new(),
            task,
            4,
            Some(ActionNoise::new(0.0)),
        )
        .unwrap()
        .0;
        assert_eq!(same, clean, "zero noise changes nothing");

        let (noisy, outcome) = record_episode_with(
            &mut env,
            &mut ExpertPolicy::new(),
            task,
            4,
            Some(ActionNoise::new(0.3)),
        )
        .unwrap();
        assert!(
            outcome.success,
            "{control:?}: the expert recovers from the noise"
        );
        // The first command is chosen before any noise acts, so it is the clean expert's.
        assert_eq!(noisy.steps[0].action, clean.steps[0].action);
        // The states drift off the clean run's...
        let drift = noisy.steps[10]
            .joint_positions
            .iter()
            .zip(&clean.steps[10].joint_positions)
            .map(|(a, b)| (a - b).abs())
            .fold(0.0, f64::max);
        assert!(drift > 1e-3, "{control:?}: drift {drift}");
        // ...and in joint modes the recorded commands are the expert's corrections from the
        // drifted states; end-effector deltas go to a commanded pose the expert does not see,
        // so there its labels are the plan's, as documented.
        let labels_differ = noisy.steps[1..10]
            .iter()
            .zip(&clean.steps[1..10])
            .any(|(n, c)| n.action != c.action);
        assert_eq!(
            labels_differ,
            control == ControlMode::JointVelocity,
            "{control:?}: labels"
        );
        // Another seed of the noise gives another episode.
        let other = ActionNoise {
            seed: 1,
            ..ActionNoise::new(0.3)
        };
        let (again, _) =
            record_episode_with(&mut env, &mut ExpertPolicy::new(), task, 4, Some(other)).unwrap();
        assert_ne!(
            again.steps[10].joint_positions,
            noisy.steps[10].joint_positions
        );
    }
}

#[test]
fn bad_action_noise_is_refused_by_name() {
    let mut env = Env::new(EnvConfig {
        camera: CameraSpec::front().with_size(16, 16),
        ..EnvConfig::default()
    })
    .unwrap();
    for noise in [
        ActionNoise::new(-0.1),
        ActionNoise::new(f64::NAN),
        ActionNoise {
            rho: 1.0,
            ..ActionNoise::new(0.1)
        },
    ] {
        let err = record_episode_with(
            &mut env,
            &mut ExpertPolicy::new(),
            Task::ReachTarget,
            0,
            Some(noise),
        )
        .unwrap_err();
        assert!(matches!(err, SimError::OutOfRange { .. }), "{err}");
        assert!(err.to_string().contains("action noise"), "{err}");
    }
}
