//! Issue 41: `llarva pretrain` and `llarva fine-tune` train on LeRobot dataset folders
//! (`--data lerobot:DIR`, or a folder detected by its `meta/info.json`), a few steps of a
//! micro model on each image-mode fixture, the records the run saw checked by their counts and
//! tasks; such a run is the run on the records of `llarva data import lerobot`, loss for loss;
//! a resume on other data is refused, and a broken dataset is one clear error naming the file;
//! `llarva image-bc` reads them as well.
#![allow(clippy::unwrap_used)]

mod common;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use common::{arg as s, assert_clear_error, json, llarva, ok, text};

fn fixture(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../llarva-lerobot/tests/fixtures")
        .join(name)
}

const V3: &str = "lerobot-0.4.4/image";
const V2: &str = "lerobot-0.3.3/image";

/// `lerobot:DIR` with `options` after a `#` when there are any.
fn spec(dir: &Path, options: &str) -> String {
    match options {
        "" => format!("lerobot:{}", dir.display()),
        _ => format!("lerobot:{}#{options}", dir.display()),
    }
}

/// The fixtures' tasks per record: episodes 0 and 2 open the drawer, episode 1 closes it,
/// each with `per_episode` records.
fn fixture_tasks(per_episode: u64) -> BTreeMap<String, u64> {
    BTreeMap::from([
        ("open the top drawer".to_string(), 2 * per_episode),
        ("close the top drawer".to_string(), per_episode),
    ])
}

/// The robots, control modes and tasks of a run's `llarva_prompt.json`, with its h and n.
fn prompt_spec(out: &Path) -> (u64, u64, BTreeMap<String, u64>, serde_json::Value) {
    let spec = json(&out.join("llarva_prompt.json"));
    let tasks = serde_json::from_value(spec["tasks"].clone()).unwrap();
    (
        spec["history"].as_u64().unwrap(),
        spec["steps"].as_u64().unwrap(),
        tasks,
        serde_json::json!([spec["robots"], spec["controls"]]),
    )
}

fn fine_tune(base: &Path, data: &str, out: &Path, extra: &[&str]) -> std::process::Output {
    let mut args = vec![
        "fine-tune",
        "--base",
        s(base),
        "--data",
        data,
        "--out",
        s(out),
        "--lora-r",
        "2",
        "--batch-size",
        "4",
        "--max-steps",
        "3",
    ];
    args.extend_from_slice(extra);
    llarva(&args)
}

#[test]
fn pretrain_and_fine_tune_run_on_each_lerobot_fixture() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path();

    // Step 1 on the v3.0 fixture, all 60 records trained on.
    let base = root.join("base");
    let started = std::time::Instant::now();
    ok(&[
        "pretrain",
        "--data",
        &spec(&fixture(V3), ""),
        "--out",
        s(&base),
        "--config",
        "micro",
        "--max-steps",
        "2",
        "--batch-size",
        "4",
        "--val-fraction",
        "0",
    ]);
    eprintln!(
        "pretrain, 2 steps: {:.1} s",
        started.elapsed().as_secs_f64()
    );
    let summary = json(&base.join("training.json"));
    assert_eq!(
        (
            summary["train_records"].as_u64(),
            summary["val_records"].as_u64()
        ),
        (Some(60), Some(0))
    );
    let (h, n, tasks, robots_controls) = prompt_spec(&base);
    assert_eq!((h, n, tasks), (5, 1, fixture_tasks(20)));
    assert_eq!(
        robots_controls,
        serde_json::json!([{"synthetic": 60}, {"absolute joint position": 60}])
    );

    // Step 2 on each fixture, in each spelling, and on the video-mode one where the ffmpeg
    // binary that decodes it is (without it, llarva-lerobot's tests check the error).
    let mut cases = vec![
        (V3, spec(&fixture(V3), ""), 60, (5, 1)),
        (V2, spec(&fixture(V2), ""), 60, (5, 1)),
        // A folder with meta/info.json is detected without the prefix; options after `#`.
        (
            V2,
            format!("{}#history=2,steps=3,robot=Franka", fixture(V2).display()),
            54,
            (2, 3),
        ),
    ];
    let ffmpeg =
        std::process::Command::new(std::env::var("LLARVA_FFMPEG").unwrap_or("ffmpeg".into()))
            .arg("-version")
            .output()
            .is_ok_and(|o| o.status.success());
    if ffmpeg {
        let video = "lerobot-0.4.4/video";
        cases.push((video, spec(&fixture(video), ""), 60, (5, 1)));
    }
    for (i, (name, data, records, (h, n))) in cases.into_iter().enumerate() {
        let out = root.join(format!("adapter-{i}"));
        let started = std::time::Instant::now();
        let run = fine_tune(&base, &data, &out, &["--val-fraction", "0.3"]);
        assert!(run.status.success(), "{name}: {}", text(&run.stderr));
        eprintln!(
            "{name}: fine-tune, 3 steps: {:.1} s",
            started.elapsed().as_secs_f64()
        );
        assert!(out.join("adapter_model.safetensors").is_file(), "{name}");
        let summary = json(&out.join("training.json"));
        assert_eq!(summary["steps"], 3, "{name}");
        let (train, val) = (
            summary["train_records"].as_u64().unwrap(),
            summary["val_records"].as_u64().unwrap(),
        );
        // One whole episode of the three is held out (0.3 of 3, rounded).
        let per_episode = records / 3;
        assert_eq!((train, val), (records - per_episode, per_episode), "{name}");
        let (got_h, got_n, tasks, robots_controls) = prompt_spec(&out);
        assert_eq!((got_h, got_n), (h, n), "{name}");
        let robot = if i == 2 { "Franka" } else { "synthetic" };
        assert_eq!(
            robots_controls[0],
            serde_json::json!({ robot: train }),
            "{name}"
        );
        // The tasks of the trained records: two episodes' worth of one task or one of each.
        let total: u64 = tasks.values().sum();
        assert_eq!(total, train, "{name}");
        let all = fixture_tasks(per_episode);
        assert!(
            tasks
                .iter()
                .all(|(task, count)| all.get(task) >= Some(count)),
            "{name}: {tasks:?}"
        );
    }
}

#[test]
fn a_resume_on_other_lerobot_data_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    let base = dir.path().join("base");
    common::write_micro_model(&base, 32, 0);
    let out = dir.path().join("adapter");
    let data = spec(&fixture(V3), "");
    let run = fine_tune(&base, &data, &out, &["--stop-after", "1"]);
    assert!(run.status.success(), "{}", text(&run.stderr));
    // Other records of the same dataset (n = 2: 57 of them) are other data.
    let other = spec(&fixture(V3), "steps=2");
    let refused = fine_tune(&base, &other, &out, &["--resume"]);
    assert_clear_error(&refused, "resume with the same data");
    // The same data continues the run.
    let run = fine_tune(&base, &data, &out, &["--resume"]);
    assert!(run.status.success(), "{}", text(&run.stderr));
    assert_eq!(json(&out.join("training.json"))["resumed_from_step"], 1);
}

#[test]
fn a_lerobot_run_trains_on_the_records_of_data_import() {
    let dir = tempfile::tempdir().unwrap();
    let base = dir.path().join("base");
    common::write_micro_model(&base, 32, 0);
    let records = dir.path().join("records");
    ok(&[
        "data",
        "import",
        "lerobot",
        s(&fixture(V2)),
        "--out",
        s(&records),
    ]);
    let imported = records.join("annotations.json");
    let (direct, via_import) = (dir.path().join("direct"), dir.path().join("imported"));
    for (data, out) in [
        (spec(&fixture(V2), ""), &direct),
        (s(&imported).to_string(), &via_import),
    ] {
        let run = fine_tune(&base, &data, out, &["--val-fraction", "0.3", "--seed", "3"]);
        assert!(run.status.success(), "{data}: {}", text(&run.stderr));
    }
    let losses = |out: &Path| common::losses(&out.join("train_log.jsonl"));
    assert_eq!(losses(&direct).len(), 3);
    assert_eq!(losses(&direct), losses(&via_import));
    let records = |out: &Path| {
        let summary = json(&out.join("training.json"));
        (
            summary["train_records"].clone(),
            summary["val_records"].clone(),
        )
    };
    assert_eq!(records(&direct), records(&via_import));
}

/// Copies a fixture's files (the shared fixtures are read-only: contents only).
fn copy(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for entry in std::fs::read_dir(from).unwrap() {
        let entry = entry.unwrap();
        let target = to.join(entry.file_name());
        if entry.file_type().unwrap().is_dir() {
            copy(&entry.path(), &target);
        } else {
            std::fs::write(&target, std::fs::read(entry.path()).unwrap()).unwrap();
        }
    }
}

#[test]
fn a_broken_lerobot_dataset_is_one_clear_error_naming_the_file() {
    let dir = tempfile::tempdir().unwrap();
    let base = dir.path().join("base");
    common::write_micro_model(&base, 32, 0);
    let out = |name: &str| dir.path().join(name);

    // A data file torn before its footer.
    let torn = dir.path().join("torn");
    copy(&fixture(V3), &torn);
    let data = torn.join("data/chunk-000/file-000.parquet");
    let bytes = std::fs::read(&data).unwrap();
    std::fs::write(&data, &bytes[..bytes.len() - 100]).unwrap();
    let run = fine_tune(&base, &spec(&torn, ""), &out("a"), &[]);
    assert_clear_error(&run, "file-000.parquet");
    assert_clear_error(&run, "PAR1");

    // A folder that is not a dataset, an unknown camera, a bad option.
    let cases = [
        (spec(&dir.path().join("nothing"), ""), "meta/info.json"),
        (
            spec(&fixture(V3), "camera=observation.images.wrist"),
            "observation.images.front",
        ),
        (spec(&fixture(V3), "frames=3"), "unknown option \"frames\""),
        (
            spec(&fixture(V3), "steps=0"),
            "steps=0 must be a whole number of at least 1",
        ),
    ];
    for (i, (data, needle)) in cases.iter().enumerate() {
        let run = fine_tune(&base, data, &out(&format!("case-{i}")), &[]);
        assert_clear_error(&run, needle);
    }
}

/// `llarva image-bc` takes a LeRobot dataset as `--data` too, as the records of its import.
#[test]
fn image_bc_trains_on_a_lerobot_dataset_as_on_its_import() {
    let dir = tempfile::tempdir().unwrap();
    let records = dir.path().join("records");
    ok(&[
        "data",
        "import",
        "lerobot",
        s(&fixture(V3)),
        "--out",
        s(&records),
    ]);
    let imported = records.join("annotations.json");
    let (direct, via_import) = (dir.path().join("direct"), dir.path().join("imported"));
    for (data, out) in [
        (spec(&fixture(V3), ""), &direct),
        (s(&imported).to_string(), &via_import),
    ] {
        ok(&[
            "image-bc",
            "--config",
            "micro",
            "--data",
            &data,
            "--out",
            s(out),
            "--max-steps",
            "2",
            "--batch-size",
            "4",
            "--val-fraction",
            "0.3",
            "--seed",
            "3",
            // The fixtures have no end-effector positions, so no trace.
            "--trace-points",
            "0",
        ]);
    }
    let losses = |out: &Path| common::losses(&out.join("train_log.jsonl"));
    assert_eq!(losses(&direct).len(), 2);
    assert_eq!(losses(&direct), losses(&via_import));
    let summary = json(&direct.join("training.json"));
    let counted =
        summary["train_records"].as_u64().unwrap() + summary["val_records"].as_u64().unwrap();
    assert_eq!(counted, 60, "3 episodes of 20 frames: {summary}");
}
