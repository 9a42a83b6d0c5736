//! A LeRobot fixture imported as LLARVA records and read back: the records parse, name the
//! frames' bytes as stored, and carry the mapping of `records`.
// The helpers outside the #[test] functions unwrap too: a failure there is a test failure.
#![allow(clippy::unwrap_used)]

use std::path::{Path, PathBuf};

use llarva_lerobot::import::{import, ImportEvent, ImportOptions};
use llarva_lerobot::{Dataset, LeRobotError};
use llarva_prompt::{read_dataset, ControlPhrase};

fn fixture(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures")
        .join(name)
}

#[test]
fn imported_records_read_back_with_the_frames_states_and_actions() {
    for name in ["lerobot-0.4.4/image", "lerobot-0.3.3/image"] {
        let temp = tempfile::tempdir().unwrap();
        let out = temp.path().join("records");
        let options = ImportOptions {
            robot: Some("Franka".into()),
            control: Some("delta joint position".into()),
            history: 3,
            steps: 2,
            ..ImportOptions::default()
        };
        let mut events = Vec::new();
        let summary = import(&fixture(name), &out, &options, |e| events.push(e)).unwrap();
        assert_eq!(
            events.first(),
            Some(&ImportEvent::Started {
                episodes: 3,
                frames: 60
            })
        );
        assert_eq!(events.len(), 4);
        // n = 2: the last frame of each episode has one action after it.
        assert_eq!(
            (summary.records, summary.frames_skipped_short_tail),
            (57, 3)
        );
        assert_eq!(summary.camera, "observation.images.front");
        let samples = read_dataset(out.join("annotations.json")).unwrap();
        assert_eq!(samples.len(), 57);
        let dataset = Dataset::open(fixture(name)).unwrap();
        let frames = dataset
            .read_episode(1, Some("observation.images.front"))
            .unwrap();
        // Episode 1, frame 0: the history padded with zeros, the state last.
        let first = samples[19].as_ref().unwrap();
        assert_eq!(first.id.to_string(), "episode_1_0");
        let instruction = &first.instruction;
        assert_eq!(instruction.robot, "Franka");
        assert_eq!(instruction.control, ControlPhrase::DeltaJointPosition);
        assert_eq!(instruction.task, "close the top drawer");
        assert_eq!(instruction.history[..2], [vec![0.0; 8], vec![0.0; 8]]);
        assert_eq!(instruction.history[2], frames[0].state);
        assert_eq!(instruction.horizon, Some(2));
        assert!(!instruction.ask_trace);
        let response = first.response.as_ref().unwrap();
        assert!(response.trace.is_none());
        assert_eq!(
            response.actions,
            vec![frames[0].action.clone(), frames[1].action.clone()]
        );
        // Frame 5: the last three states.
        let later = samples[24].as_ref().unwrap();
        assert_eq!(
            later.instruction.history,
            vec![
                frames[3].state.clone(),
                frames[4].state.clone(),
                frames[5].state.clone()
            ]
        );
        // Each image is the stored PNG, byte for byte.
        for (t, frame) in frames.iter().enumerate().take(19) {
            let sample = samples[19 + t].as_ref().unwrap();
            let image = out.join(sample.image.as_ref().unwrap());
            assert!(
                std::fs::read(&image).unwrap() == frame.image.as_ref().unwrap().bytes,
                "{}",
                image.display()
            );
        }
        assert_eq!(
            samples[19].as_ref().unwrap().image.as_deref(),
            Some("episodes/episode_000001/observation.images.front/frame_000000.png")
        );
        // Nothing is left beside the output.
        let names: Vec<_> = std::fs::read_dir(temp.path())
            .unwrap()
            .map(|e| e.unwrap().file_name())
            .collect();
        assert_eq!(names, vec!["records"]);
    }
}

#[test]
fn an_import_refuses_an_occupied_output_and_leaves_nothing_on_failure() {
    let temp = tempfile::tempdir().unwrap();
    let out = temp.path().join("records");
    std::fs::create_dir_all(&out).unwrap();
    std::fs::write(out.join("keep.txt"), "mine").unwrap();
    let err = import(
        &fixture("lerobot-0.4.4/image"),
        &out,
        &ImportOptions::default(),
        |_| {},
    )
    .unwrap_err();
    assert!(err.to_string().contains("not empty"), "{err}");
    assert_eq!(
        std::fs::read_to_string(out.join("keep.txt")).unwrap(),
        "mine"
    );

    // A dataset whose data file is torn fails part way, and leaves nothing but what was
    // there: an empty folder is kept as is.
    let torn = temp.path().join("torn");
    for dir in ["meta/episodes/chunk-000", "data/chunk-000"] {
        std::fs::create_dir_all(torn.join(dir)).unwrap();
    }
    for file in [
        "meta/info.json",
        "meta/stats.json",
        "meta/tasks.parquet",
        "meta/episodes/chunk-000/file-000.parquet",
        "data/chunk-000/file-000.parquet",
    ] {
        std::fs::copy(fixture("lerobot-0.4.4/image").join(file), torn.join(file)).unwrap();
    }
    let data = torn.join("data/chunk-000/file-000.parquet");
    let bytes = std::fs::read(&data).unwrap();
    std::fs::write(&data, &bytes[..bytes.len() - 100]).unwrap();
    let empty = temp.path().join("empty");
    std::fs::create_dir_all(&empty).unwrap();
    let err = import(&torn, &empty, &ImportOptions::default(), |_| {}).unwrap_err();
    assert!(matches!(err, LeRobotError::Footer { .. }), "{err:?}");
    assert_eq!(std::fs::read_dir(&empty).unwrap().count(), 0);
    let mut names: Vec<_> = std::fs::read_dir(temp.path())
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    names.sort();
    assert_eq!(names, vec!["empty", "records", "torn"]);

    // A missing camera fails the same way, naming the cameras there are.
    let err = import(
        &fixture("lerobot-0.4.4/image"),
        &temp.path().join("new"),
        &ImportOptions {
            camera: Some("observation.images.top".into()),
            ..ImportOptions::default()
        },
        |_| {},
    )
    .unwrap_err();
    assert!(
        err.to_string().contains("observation.images.front"),
        "{err}"
    );
    assert!(!temp.path().join("new").exists());
}
