//! Datasets written by [`DatasetWriter`] read back with the frames, states, actions, tasks and
//! indices given, carry the schema LeRobot's own files have (the fixtures LeRobot 0.4.4 wrote),
//! and a refused or unfinished write leaves nothing behind.
// The helpers outside the #[test] functions unwrap too: a failure there is a test failure.
#![allow(clippy::unwrap_used)]

use std::path::Path;

use image::{Rgb, RgbImage};
use llarva_lerobot::{Dataset, DatasetWriter, FrameToWrite, LeRobotError, WriterOptions};
use parquet::file::reader::{FileReader, SerializedFileReader};

fn options() -> WriterOptions {
    WriterOptions {
        robot_type: Some("franka".into()),
        ..WriterOptions::new(
            20,
            24,
            16,
            vec!["q1".into(), "q2".into(), "gripper".into()],
            vec!["v1".into(), "v2".into(), "gripper".into()],
        )
    }
}

/// Frame `f` of episode `e`: a background of the episode's colour with one pixel per frame
/// lit, and states and actions that name both.
fn frame_image(e: usize, f: usize) -> RgbImage {
    let mut image = RgbImage::from_pixel(24, 16, Rgb([40 * e as u8, 100, 200]));
    image.put_pixel(f as u32, 3, Rgb([255, 255, 255]));
    image
}

fn values(e: usize, f: usize, sign: f32) -> Vec<f32> {
    (0..3)
        .map(|j| sign * (100 * e + 10 * f + j) as f32)
        .collect()
}

fn write_two_episodes(out: &Path) -> llarva_lerobot::WriteSummary {
    let mut writer = DatasetWriter::create(out, options()).unwrap();
    for (e, (task, length)) in [("push the red button", 5), ("open the top drawer", 3)]
        .into_iter()
        .enumerate()
    {
        let images: Vec<RgbImage> = (0..length).map(|f| frame_image(e, f)).collect();
        let frames: Vec<FrameToWrite> = images
            .iter()
            .enumerate()
            .map(|(f, image)| FrameToWrite {
                image,
                state: values(e, f, 1.0),
                action: values(e, f, -1.0),
            })
            .collect();
        assert_eq!(writer.add_episode(task, &frames).unwrap(), e);
    }
    writer.finish().unwrap()
}

#[test]
fn a_written_dataset_reads_back_frame_for_frame() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("ds");
    let summary = write_two_episodes(&out);
    assert_eq!((summary.episodes, summary.frames, summary.tasks), (2, 8, 2));

    let dataset = Dataset::open(&out).unwrap();
    assert_eq!(dataset.version().as_str(), "v3.0");
    assert_eq!(dataset.info().fps, 20.0);
    assert_eq!(dataset.cameras(), ["observation.images.front"]);
    let tasks: Vec<&str> = dataset.episodes().iter().map(|e| e.task()).collect();
    assert_eq!(tasks, ["push the red button", "open the top drawer"]);
    for (e, length) in [(0, 5), (1, 3)] {
        let frames = dataset
            .read_episode(e, Some("observation.images.front"))
            .unwrap();
        assert_eq!(frames.len(), length);
        for (f, frame) in frames.iter().enumerate() {
            assert_eq!(frame.episode_index, e);
            assert_eq!(frame.frame_index, f);
            assert_eq!(frame.index, (if e == 0 { 0 } else { 5 } + f) as u64);
            assert_eq!(frame.task_index, e);
            assert_eq!(frame.timestamp_s as f32, f as f32 / 20.0);
            let state: Vec<f32> = frame.state.iter().map(|&v| v as f32).collect();
            let action: Vec<f32> = frame.action.iter().map(|&v| v as f32).collect();
            assert_eq!(state, values(e, f, 1.0));
            assert_eq!(action, values(e, f, -1.0));
            let image = frame.image.as_ref().unwrap().decode_rgb(8192).unwrap();
            assert_eq!(image, frame_image(e, f), "episode {e} frame {f}");
        }
    }
    // No temporary folder is left beside the dataset.
    let names: Vec<_> = std::fs::read_dir(dir.path())
        .unwrap()
        .map(|e| e.unwrap().file_name())
        .collect();
    assert_eq!(names, ["ds"]);
}

#[test]
fn the_statistics_are_those_of_the_frames() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("ds");
    write_two_episodes(&out);
    let stats: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("meta/stats.json")).unwrap())
            .unwrap();
    // The state's first element: 0, 10, .., 40 and 100, 110, 120.
    let state = &stats["observation.state"];
    assert_eq!(state["min"][0], 0.0);
    assert_eq!(state["max"][0], 120.0);
    assert_eq!(state["count"][0], 8);
    assert_eq!(
        state["mean"][0],
        (0.0 + 10.0 + 20.0 + 30.0 + 40.0 + 100.0 + 110.0 + 120.0) / 8.0
    );
    assert_eq!(stats["action"]["max"][2], -2.0);
    assert_eq!(stats["index"]["max"][0], 7);
    assert_eq!(stats["episode_index"]["min"][0], 0);
    // The camera's green channel is 100 everywhere but the lit pixel of each frame.
    let green = &stats["observation.images.front"];
    assert_eq!(green["max"][1][0][0], 1.0);
    let median = green["q50"][1][0][0].as_f64().unwrap();
    assert!((median - 100.0 / 255.0).abs() < 1e-12, "{median}");
}

/// The leaf columns of a parquet file: path, physical type, logical type, levels.
fn leaves(path: &Path) -> Vec<String> {
    let reader = SerializedFileReader::new(std::fs::File::open(path).unwrap()).unwrap();
    let schema = reader.metadata().file_metadata().schema_descr_ptr();
    schema
        .columns()
        .iter()
        .map(|c| {
            format!(
                "{} {:?} {:?} def {} rep {}",
                c.path().string(),
                c.physical_type(),
                c.logical_type_ref(),
                c.max_def_level(),
                c.max_rep_level()
            )
        })
        .collect()
}

fn key_value(path: &Path, key: &str) -> Option<serde_json::Value> {
    let reader = SerializedFileReader::new(std::fs::File::open(path).unwrap()).unwrap();
    let metadata = reader.metadata().file_metadata().key_value_metadata()?;
    let value = metadata.iter().find(|kv| kv.key == key)?.value.as_ref()?;
    Some(serde_json::from_str(value).unwrap())
}

#[test]
fn the_files_have_the_schemas_lerobot_writes() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("ds");
    write_two_episodes(&out);
    let lerobot = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/lerobot-0.4.4/image");
    let data = "data/chunk-000/file-000.parquet";
    // The fixture's state and action have 8 elements where ours have 3; the columns' types and
    // levels are what must match.
    assert_eq!(leaves(&out.join(data)), leaves(&lerobot.join(data)));
    assert_eq!(
        leaves(&out.join("meta/tasks.parquet")),
        leaves(&lerobot.join("meta/tasks.parquet"))
    );
    // The episodes table: LeRobot's own columns less its per-episode statistics, which its
    // loader drops.
    let episodes = "meta/episodes/chunk-000/file-000.parquet";
    let theirs: Vec<String> = leaves(&lerobot.join(episodes))
        .into_iter()
        .filter(|c| !c.starts_with("stats/"))
        .collect();
    assert_eq!(leaves(&out.join(episodes)), theirs);
    // The footers: `datasets` features with the element counts, and the tasks' pandas index.
    let features = key_value(&out.join(data), "huggingface").unwrap();
    let fixture = key_value(&lerobot.join(data), "huggingface").unwrap();
    assert_eq!(
        features["info"]["features"]["observation.state"]["length"],
        3
    );
    assert_eq!(
        features["info"]["features"]["timestamp"],
        fixture["info"]["features"]["timestamp"]
    );
    assert_eq!(
        features["info"]["features"]["observation.images.front"],
        fixture["info"]["features"]["observation.images.front"]
    );
    let pandas = key_value(&out.join("meta/tasks.parquet"), "pandas").unwrap();
    assert_eq!(
        pandas["index_columns"],
        serde_json::json!(["__index_level_0__"])
    );
    // info.json: every key LeRobot writes, in its order.
    let keys = |p: &Path| -> Vec<String> {
        let text = std::fs::read_to_string(p.join("meta/info.json")).unwrap();
        let value: serde_json::Value = serde_json::from_str(&text).unwrap();
        let mut keys: Vec<String> = value.as_object().unwrap().keys().cloned().collect();
        keys.sort();
        keys
    };
    assert_eq!(keys(&out), keys(&lerobot));
}

#[test]
fn a_refused_or_unfinished_write_leaves_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("ds");
    let image = RgbImage::new(24, 16);
    let small = RgbImage::new(8, 8);
    {
        let mut writer = DatasetWriter::create(&out, options()).unwrap();
        let frame = |image, state: Vec<f32>| FrameToWrite {
            image,
            state,
            action: vec![0.0; 3],
        };
        let wrong_size = writer
            .add_episode("t", &[frame(&small, vec![0.0; 3])])
            .unwrap_err();
        assert!(
            matches!(wrong_size, LeRobotError::Shape { .. }),
            "{wrong_size}"
        );
        assert!(wrong_size.to_string().contains("8 x 8"), "{wrong_size}");
        let short = writer
            .add_episode("t", &[frame(&image, vec![0.0; 2])])
            .unwrap_err();
        assert!(
            short.to_string().contains("2 state values for 3 names"),
            "{short}"
        );
        let nan = writer
            .add_episode("t", &[frame(&image, vec![f32::NAN; 3])])
            .unwrap_err();
        assert!(nan.to_string().contains("not finite"), "{nan}");
        assert!(writer.add_episode("t", &[]).is_err());
        assert!(writer
            .add_episode(" ", &[frame(&image, vec![0.0; 3])])
            .is_err());
        writer
            .add_episode("t", &[frame(&image, vec![0.0; 3])])
            .unwrap();
        // Dropped unfinished.
    }
    assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 0);
    let empty = DatasetWriter::create(&out, options())
        .unwrap()
        .finish()
        .unwrap_err();
    assert!(empty.to_string().contains("no episode"), "{empty}");
    assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 0);

    // A folder that holds files is refused and kept as it was.
    std::fs::create_dir(&out).unwrap();
    std::fs::write(out.join("notes.txt"), "mine").unwrap();
    let taken = DatasetWriter::create(&out, options()).err().unwrap();
    assert!(taken.to_string().contains("already holds files"), "{taken}");
    assert_eq!(
        std::fs::read_to_string(out.join("notes.txt")).unwrap(),
        "mine"
    );
    let zero_fps = WriterOptions {
        fps: 0,
        ..options()
    };
    assert!(DatasetWriter::create(dir.path().join("x"), zero_fps).is_err());
}
