//! Episodes survive a round trip through disk, and their traces come from the camera.

#![allow(clippy::unwrap_used)] // helpers outside #[test] functions unwrap too

use llarva_sim::{record_episode, CameraSpec, Env, EnvConfig, Episode, ExpertPolicy, Task};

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
