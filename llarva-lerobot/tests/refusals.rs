//! Broken copies of the LeRobot fixtures, made in a temporary folder: each fault is a typed
//! error naming the file (and the episode, where one is read), never a panic.
// The helpers outside the #[test] functions unwrap too: a failure there is a test failure.
#![allow(clippy::unwrap_used)]

use std::path::{Path, PathBuf};

use llarva_lerobot::{Dataset, LeRobotError, Limits};

fn fixture(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures")
        .join(name)
}

/// A writable copy of a fixture folder.
fn copy_of(name: &str) -> (tempfile::TempDir, PathBuf) {
    fn copy(from: &Path, to: &Path) {
        std::fs::create_dir_all(to).unwrap();
        for entry in std::fs::read_dir(from).unwrap() {
            let entry = entry.unwrap();
            let target = to.join(entry.file_name());
            if entry.file_type().unwrap().is_dir() {
                copy(&entry.path(), &target);
            } else {
                // Contents only: the shared fixtures are read-only files.
                std::fs::write(&target, std::fs::read(entry.path()).unwrap()).unwrap();
            }
        }
    }
    let temp = tempfile::tempdir().unwrap();
    let dir = temp.path().join("dataset");
    copy(&fixture(name), &dir);
    (temp, dir)
}

fn edit_info(dir: &Path, edit: impl FnOnce(&mut serde_json::Value)) {
    let path = dir.join("meta/info.json");
    let mut info: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
    edit(&mut info);
    std::fs::write(&path, serde_json::to_string_pretty(&info).unwrap()).unwrap();
}

fn truncate(path: &Path, keep: usize) {
    let bytes = std::fs::read(path).unwrap();
    std::fs::write(path, &bytes[..keep]).unwrap();
}

const CAMERA: &str = "observation.images.front";
const V3: &str = "lerobot-0.4.4/image";
const V2: &str = "lerobot-0.3.3/image";
const DATA_V3: &str = "data/chunk-000/file-000.parquet";

#[test]
fn a_torn_or_missing_footer_names_the_file_and_the_episode() {
    for keep in [|n: usize| n - 100, |n: usize| n / 2, |_| 7] {
        let (_temp, dir) = copy_of(V3);
        let data = dir.join(DATA_V3);
        let size = std::fs::metadata(&data).unwrap().len() as usize;
        truncate(&data, keep(size));
        let dataset = Dataset::open(&dir).unwrap();
        let err = dataset.read_episode(2, Some(CAMERA)).unwrap_err();
        assert!(
            matches!(
                err,
                LeRobotError::Footer {
                    episode: Some(2),
                    ..
                }
            ),
            "{err:?}"
        );
        let text = err.to_string();
        assert!(
            text.contains("file-000.parquet") && text.contains("episode 2"),
            "{text}"
        );
    }
    // A table without its footer: the dataset does not open.
    let (_temp, dir) = copy_of(V3);
    let tasks = dir.join("meta/tasks.parquet");
    let size = std::fs::metadata(&tasks).unwrap().len() as usize;
    truncate(&tasks, size - 3);
    let err = Dataset::open(&dir).unwrap_err();
    assert!(matches!(err, LeRobotError::Footer { .. }), "{err:?}");
    assert!(err.to_string().contains("tasks.parquet"), "{err}");
}

#[test]
fn an_unknown_codebase_version_is_refused() {
    for version in ["v2.0", "v4.0", "3.0"] {
        let (_temp, dir) = copy_of(V3);
        edit_info(&dir, |info| info["codebase_version"] = version.into());
        match Dataset::open(&dir) {
            Err(LeRobotError::UnknownVersion { version: v, path }) => {
                assert_eq!(v, version);
                assert!(path.ends_with("meta/info.json"));
            }
            other => panic!("{version}: {other:?}"),
        }
    }
}

#[test]
fn lance_storage_is_refused() {
    for format in ["lance", "zarr"] {
        let (_temp, dir) = copy_of(V3);
        edit_info(&dir, |info| info["storage_format"] = format.into());
        let err = Dataset::open(&dir).unwrap_err();
        assert!(matches!(err, LeRobotError::StorageFormat { .. }), "{err:?}");
        assert!(err.to_string().contains(format), "{err}");
    }
    let (_temp, dir) = copy_of(V3);
    edit_info(&dir, |info| info["storage_format"] = "parquet".into());
    assert!(Dataset::open(&dir).is_ok());
}

#[test]
fn shapes_other_than_declared_are_refused_with_the_episode() {
    for version in [V3, V2] {
        let (_temp, dir) = copy_of(version);
        edit_info(&dir, |info| {
            info["features"]["observation.state"]["shape"] = serde_json::json!([7])
        });
        let err = Dataset::open(&dir)
            .unwrap()
            .read_episode(1, None)
            .unwrap_err();
        assert!(
            matches!(
                err,
                LeRobotError::Shape {
                    episode: Some(1),
                    ..
                }
            ),
            "{err:?}"
        );
        assert!(
            err.to_string().contains("observation.state has 8 values"),
            "{err}"
        );
        assert!(err.to_string().contains(".parquet"), "{err}");

        let (_temp, dir) = copy_of(version);
        edit_info(&dir, |info| {
            info["features"][CAMERA]["shape"] = serde_json::json!([64, 96, 3])
        });
        let err = Dataset::open(&dir)
            .unwrap()
            .read_episode(0, Some(CAMERA))
            .unwrap_err();
        assert!(matches!(err, LeRobotError::Shape { .. }), "{err:?}");
        assert!(err.to_string().contains("128 x 128"), "{err}");

        let (_temp, dir) = copy_of(version);
        edit_info(&dir, |info| {
            info["features"]["action"]["shape"] = serde_json::json!([8, 1])
        });
        let err = Dataset::open(&dir).unwrap_err();
        assert!(matches!(err, LeRobotError::Shape { .. }), "{err:?}");
    }
}

#[test]
fn an_episode_range_past_the_data_is_refused() {
    // v3.0: a data file that holds only the first episode's rows.
    let (_temp, dir) = copy_of(V3);
    std::fs::write(
        dir.join(DATA_V3),
        std::fs::read(fixture(V2).join("data/chunk-000/episode_000000.parquet")).unwrap(),
    )
    .unwrap();
    let dataset = Dataset::open(&dir).unwrap();
    assert_eq!(dataset.read_episode(0, Some(CAMERA)).unwrap().len(), 20);
    let err = dataset.read_episode(1, Some(CAMERA)).unwrap_err();
    match &err {
        LeRobotError::EpisodeRange { episode, path, .. } => {
            assert_eq!(*episode, 1);
            assert!(path.ends_with(DATA_V3));
        }
        other => panic!("{other:?}"),
    }
    assert!(err.to_string().contains("run past the file"), "{err}");

    // v2.1: an episodes table that says more frames than the file holds.
    let (_temp, dir) = copy_of(V2);
    let episodes = dir.join("meta/episodes.jsonl");
    let text = std::fs::read_to_string(&episodes).unwrap();
    std::fs::write(
        &episodes,
        text.replacen("\"length\": 20", "\"length\": 25", 1),
    )
    .unwrap();
    let err = Dataset::open(&dir)
        .unwrap()
        .read_episode(0, None)
        .unwrap_err();
    assert!(
        matches!(err, LeRobotError::EpisodeRange { episode: 0, .. }),
        "{err:?}"
    );

    // v2.1: an episode's file holding another episode's rows.
    let (_temp, dir) = copy_of(V2);
    std::fs::write(
        dir.join("data/chunk-000/episode_000001.parquet"),
        std::fs::read(dir.join("data/chunk-000/episode_000000.parquet")).unwrap(),
    )
    .unwrap();
    let err = Dataset::open(&dir)
        .unwrap()
        .read_episode(1, None)
        .unwrap_err();
    assert!(err.to_string().contains("another episode's rows"), "{err}");

    let dataset = Dataset::open(fixture(V3)).unwrap();
    assert!(matches!(
        dataset.read_episode(3, None),
        Err(LeRobotError::NoEpisode {
            episode: 3,
            episodes: 3,
            ..
        })
    ));
}

#[test]
fn a_missing_camera_lists_the_cameras_there_are() {
    let dataset = Dataset::open(fixture(V3)).unwrap();
    for attempt in [
        dataset.camera(Some("observation.images.wrist")).map(|_| ()),
        dataset
            .read_episode(0, Some("observation.images.wrist"))
            .map(|_| ()),
        // A feature that is not a camera is not one either.
        dataset.camera(Some("observation.state")).map(|_| ()),
    ] {
        let err = attempt.unwrap_err();
        match &err {
            LeRobotError::MissingCamera { available, .. } => {
                assert_eq!(available, &vec![CAMERA.to_string()])
            }
            other => panic!("{other:?}"),
        }
        assert!(
            err.to_string().contains("\"observation.images.front\""),
            "{err}"
        );
    }
}

#[test]
fn metadata_that_disagrees_or_is_missing_is_refused() {
    let (_temp, dir) = copy_of(V3);
    edit_info(&dir, |info| info["total_episodes"] = 4.into());
    let err = Dataset::open(&dir).unwrap_err();
    assert!(err.to_string().contains("total_episodes is 4"), "{err}");

    let (_temp, dir) = copy_of(V3);
    std::fs::remove_file(dir.join("meta/info.json")).unwrap();
    let err = Dataset::open(&dir).unwrap_err();
    assert!(
        err.to_string().contains("not a LeRobot dataset folder"),
        "{err}"
    );

    let (_temp, dir) = copy_of(V2);
    std::fs::write(dir.join("meta/tasks.jsonl"), "{\"task_index\": 0}\n").unwrap();
    let err = Dataset::open(&dir).unwrap_err();
    assert!(
        matches!(err, LeRobotError::Json { .. }) && err.to_string().contains("line 1"),
        "{err:?}"
    );

    let (_temp, dir) = copy_of(V3);
    edit_info(&dir, |info| {
        info["features"].as_object_mut().unwrap().remove("action");
    });
    let err = Dataset::open(&dir).unwrap_err();
    assert!(err.to_string().contains("no feature \"action\""), "{err}");

    let (_temp, dir) = copy_of(V3);
    edit_info(&dir, |info| {
        info["data_path"] = "../{chunk_index}.parquet".into()
    });
    let err = Dataset::open(&dir).unwrap_err();
    assert!(err.to_string().contains("not a path inside"), "{err}");
}

#[test]
fn limits_are_checked_before_reading() {
    let limits = Limits {
        image_bytes: 100,
        ..Limits::default()
    };
    let dataset = Dataset::open_with_limits(fixture(V3), limits).unwrap();
    assert!(matches!(
        dataset.read_episode(0, Some(CAMERA)),
        Err(LeRobotError::TooLarge { .. })
    ));
    let limits = Limits {
        metadata_bytes: 100,
        ..Limits::default()
    };
    assert!(matches!(
        Dataset::open_with_limits(fixture(V3), limits),
        Err(LeRobotError::TooLarge { .. })
    ));
    let limits = Limits {
        image_side: 64,
        ..Limits::default()
    };
    let dataset = Dataset::open_with_limits(fixture(V2), limits).unwrap();
    assert!(matches!(
        dataset.read_episode(0, Some(CAMERA)),
        Err(LeRobotError::Image { .. })
    ));
}

/// Bytes flipped all over the data file: every read ends in a frame list or an error, and
/// no corruption panics.
#[test]
fn corrupt_bytes_anywhere_never_panic() {
    let original = std::fs::read(fixture(V3).join(DATA_V3)).unwrap();
    let (_temp, dir) = copy_of(V3);
    let mut errors = 0;
    for step in 0..64 {
        let mut bytes = original.clone();
        let at = 4 + (step * 7919) % (bytes.len() - 8);
        for b in &mut bytes[at..(at + 16).min(original.len() - 8)] {
            *b ^= 0x5a;
        }
        std::fs::write(dir.join(DATA_V3), &bytes).unwrap();
        let dataset = Dataset::open(&dir).unwrap();
        for episode in 0..3 {
            if dataset.read_episode(episode, Some(CAMERA)).is_err() {
                errors += 1;
            }
        }
    }
    assert!(errors > 0);
}

/// LeRobot 0.7 names the tasks table's text column `task` (0.4 wrote the pandas index as
/// `__index_level_0__`): a tasks table of that shape, written here without pandas metadata
/// and in another row order, reads the same.
#[test]
fn a_tasks_table_with_a_task_column_reads_as_0_7_writes_it() {
    use parquet::data_type::{ByteArray, ByteArrayType, Int64Type};
    use parquet::file::writer::SerializedFileWriter;
    let (_temp, dir) = copy_of(V3);
    let schema = parquet::schema::parser::parse_message_type(
        "message schema { REQUIRED INT64 task_index; REQUIRED BYTE_ARRAY task (UTF8); }",
    )
    .unwrap();
    let file = std::fs::File::create(dir.join("meta/tasks.parquet")).unwrap();
    let mut writer =
        SerializedFileWriter::new(file, std::sync::Arc::new(schema), Default::default()).unwrap();
    let mut group = writer.next_row_group().unwrap();
    let mut column = group.next_column().unwrap().unwrap();
    column
        .typed::<Int64Type>()
        .write_batch(&[1, 0], None, None)
        .unwrap();
    column.close().unwrap();
    let mut column = group.next_column().unwrap().unwrap();
    let texts = [
        ByteArray::from("close the top drawer"),
        ByteArray::from("open the top drawer"),
    ];
    column
        .typed::<ByteArrayType>()
        .write_batch(&texts, None, None)
        .unwrap();
    column.close().unwrap();
    group.close().unwrap();
    writer.close().unwrap();
    let dataset = Dataset::open(&dir).unwrap();
    let tasks: Vec<(usize, &str)> = dataset.tasks().collect();
    assert_eq!(
        tasks,
        vec![(0, "open the top drawer"), (1, "close the top drawer")]
    );
    let frames = dataset.read_episode(1, None).unwrap();
    assert_eq!(
        dataset.task(frames[0].task_index),
        Some("close the top drawer")
    );
}
