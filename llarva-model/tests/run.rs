//! The training run of the library, as `llarva pretrain` and `fine-tune` make it: a
//! pretrain and a fine-tune stopped and resumed give the loss curves of uninterrupted ones,
//! the folders they write open with [`ModelFolder::open`], and a resume on other data is
//! refused.
#![allow(clippy::unwrap_used)]

use std::path::{Path, PathBuf};

use llarva_model::run::{
    named_config, read_points, LlarvaStart, LlarvaTraining, RunConfig, RunEvent, TRAIN_LOG,
};
use llarva_model::{AdapterChoice, LoraConfig, ModelError, ModelFolder};
use llarva_prompt::{Format, Instruction, Layout, Point, Record, RecordId, Response};

/// A dataset of `episodes` episodes of 3 frames each, 32x32 images, in `dir`.
fn dataset(dir: &Path, episodes: usize) -> PathBuf {
    let mut records = Vec::new();
    for episode in 0..episodes {
        for frame in 0..3 {
            let relative = format!("reach/{episode}/front_rgb/{frame}.png");
            let path = dir.join(&relative);
            std::fs::create_dir_all(path.parent().unwrap()).unwrap();
            let shade = (40 * episode + 10 * frame) as u8;
            image::RgbImage::from_pixel(32, 32, image::Rgb([shade, 100, 200 - shade]))
                .save(&path)
                .unwrap();
            let response = Response {
                trace: Some(vec![
                    Point {
                        x: 4 + frame as i32,
                        y: 8,
                    },
                    Point {
                        x: 20,
                        y: 24 - episode as i32,
                    },
                ]),
                actions: vec![vec![
                    0.01 * frame as f64,
                    -0.02,
                    0.0,
                    0.03,
                    0.0,
                    0.0,
                    0.05,
                    1.0,
                ]],
            };
            records.push(Record::new(
                RecordId::Text(format!("{episode}_{frame}")),
                Some(relative),
                &Instruction::example(),
                &response,
                &Format::default(),
            ));
        }
    }
    let file = dir.join("records.json");
    llarva_prompt::write_dataset(&file, &records, Layout::Array).unwrap();
    file
}

fn training(data: &Path, out: &Path) -> LlarvaTraining {
    LlarvaTraining {
        config: RunConfig {
            datasets: vec![data.to_path_buf()],
            out: out.to_path_buf(),
            max_steps: Some(5),
            batch_size: 2,
            checkpoint_every: Some(2),
            val_fraction: Some(0.25),
            val_records: 3,
            seed: 1,
            ..RunConfig::default()
        },
        start: LlarvaStart::Pretrain {
            config: Some(Box::new(named_config("micro").unwrap())),
            init: None,
            vision_init: None,
            freeze_vision: false,
            grounding: Vec::new(),
            grounding_share: 0.5,
        },
    }
}

fn losses(out: &Path) -> Vec<f64> {
    read_points(&out.join(TRAIN_LOG), 0)
        .unwrap()
        .into_iter()
        .map(|(_, loss)| loss)
        .collect()
}

#[test]
fn stopped_and_resumed_runs_continue_the_same_curve() {
    let dir = tempfile::tempdir().unwrap();
    let data = dataset(dir.path(), 4);
    let device = candle_core::Device::Cpu;

    let whole = dir.path().join("whole");
    let mut events = Vec::new();
    let outcome = training(&data, &whole)
        .run(&device, &mut |e| events.push(*e))
        .unwrap();
    assert_eq!((outcome.steps, outcome.stopped_early), (5, false));
    assert_eq!((outcome.train_records, outcome.val_records), (9, 3));
    let steps = events
        .iter()
        .filter(|e| matches!(e, RunEvent::Step(_)))
        .count();
    assert_eq!(steps, 5);
    assert!(events
        .iter()
        .any(|e| matches!(e, RunEvent::Validation { step: 2, .. })));

    // Step 1 stopped after 3 steps and resumed.
    let pre = dir.path().join("pre");
    let mut first = training(&data, &pre);
    first.config.stop_after = Some(3);
    assert!(first.run(&device, &mut |_| {}).unwrap().stopped_early);
    let mut rest = training(&data, &pre);
    rest.config.resume = true;
    rest.run(&device, &mut |_| {}).unwrap();
    let (a, b) = (losses(&whole), losses(&pre));
    for (x, y) in a.iter().zip(&b) {
        assert!((x - y).abs() < 1e-4, "pretrain: {a:?} vs {b:?}");
    }

    // Step 2 on that base, in one go and stopped after 3 steps then resumed.
    let fine_tune = |out: &Path| LlarvaTraining {
        start: LlarvaStart::FineTune {
            base: whole.clone(),
            lora: LoraConfig::new(4, 8.0),
            peft_layout: llarva_model::PeftLayout::default(),
        },
        ..training(&data, out)
    };
    let adapter = dir.path().join("adapter");
    fine_tune(&adapter).run(&device, &mut |_| {}).unwrap();
    let parts = dir.path().join("parts");
    let mut first = fine_tune(&parts);
    first.config.stop_after = Some(3);
    let stopped = first.run(&device, &mut |_| {}).unwrap();
    assert!(stopped.stopped_early);
    assert!(!parts.join("adapter_model.safetensors").exists());
    let mut rest = fine_tune(&parts);
    rest.config.resume = true;
    let resumed = rest.run(&device, &mut |_| {}).unwrap();
    assert_eq!(resumed.resumed_from_step, Some(3));
    let (a, b) = (losses(&adapter), losses(&parts));
    assert_eq!(a.len(), 5);
    assert_eq!(a.len(), b.len());
    for (x, y) in a.iter().zip(&b) {
        assert!((x - y).abs() < 1e-4, "{a:?} vs {b:?}");
    }
    let tuned = ModelFolder::open(&whole, AdapterChoice::Given(parts.clone())).unwrap();
    assert_eq!(tuned.adapter.as_deref(), Some(parts.as_path()));

    let folder = ModelFolder::open(&whole, AdapterChoice::Default).unwrap();
    assert_eq!(folder.adapter, None);
    assert_eq!((folder.spec.history, folder.spec.steps), (5, 1));

    // Other data: a resume is refused, naming the checkpoint.
    let other = dir.path().join("other");
    std::fs::create_dir_all(&other).unwrap();
    let fewer = dataset(&other, 3);
    let mut wrong = training(&fewer, &parts);
    wrong.config.resume = true;
    let err = wrong.run(&device, &mut |_| {}).unwrap_err();
    assert!(
        matches!(err, ModelError::Nn(llarva_nn::NnError::OtherData { .. })),
        "{err}"
    );
    assert!(err.to_string().contains("same data"), "{err}");
}

/// Issue 42: a resume on other records of the same counts was accepted. The checkpoint's digest
/// of the records now refuses it, and the same records found through another folder resume.
#[test]
fn a_resume_on_other_records_of_the_same_counts_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    let data = dataset(&dir.path().join("a"), 4);
    let out = dir.path().join("out");
    let device = candle_core::Device::Cpu;
    let mut first = training(&data, &out);
    first.config.stop_after = Some(3);
    assert!(first.run(&device, &mut |_| {}).unwrap().stopped_early);
    let edited = dataset(&dir.path().join("b"), 4);
    let text = std::fs::read_to_string(&edited).unwrap();
    assert!(text.contains("-0.02"), "{text}");
    std::fs::write(&edited, text.replacen("-0.02", "-0.03", 1)).unwrap();
    let mut wrong = training(&edited, &out);
    wrong.config.resume = true;
    let err = wrong.run(&device, &mut |_| {}).unwrap_err().to_string();
    assert!(err.contains("another content"), "{err}");
    let same = dataset(&dir.path().join("c"), 4);
    let mut rest = training(&same, &out);
    rest.config.resume = true;
    let resumed = rest.run(&device, &mut |_| {}).unwrap();
    assert_eq!(resumed.resumed_from_step, Some(3));
}

/// The file operations of a checkpoint commit, where `LLARVA_TEST_ABORT_AT` can stop the
/// process as `kill -9` would.
const COMMIT_POINTS: [&str; 4] = [
    "checkpoint-staged",
    "checkpoint-old-moved",
    "checkpoint-new-moved",
    "checkpoint-old-removed",
];

/// The process that is killed: a run of [`training`] with the data and output folder its
/// parent names. It aborts at the parent's crash point, so it never returns.
#[test]
#[ignore = "the child process of a_kill_at_any_step_of_a_checkpoint_commit_resumes_the_same_run"]
fn crash_child() {
    let data = std::env::var("LLARVA_CRASH_DATA").expect("run by its parent test only");
    let out = std::env::var("LLARVA_CRASH_OUT").expect("run by its parent test only");
    let device = candle_core::Device::Cpu;
    training(Path::new(&data), Path::new(&out))
        .run(&device, &mut |_| {})
        .unwrap();
    panic!("the run went past its crash point");
}

#[test]
fn a_kill_at_any_step_of_a_checkpoint_commit_resumes_the_same_run() {
    let dir = tempfile::tempdir().unwrap();
    let data = dataset(dir.path(), 4);
    let device = candle_core::Device::Cpu;
    let whole = dir.path().join("whole");
    training(&data, &whole).run(&device, &mut |_| {}).unwrap();
    for point in COMMIT_POINTS {
        let out = dir.path().join(point);
        // Killed in the second commit (step 4 of 5), when a first checkpoint exists.
        let child = std::process::Command::new(std::env::current_exe().unwrap())
            .args(["crash_child", "--exact", "--ignored", "--nocapture"])
            .env("LLARVA_CRASH_DATA", &data)
            .env("LLARVA_CRASH_OUT", &out)
            .env("LLARVA_TEST_ABORT_AT", format!("{point}:2"))
            .output()
            .unwrap();
        assert!(
            !child.status.success() && child.status.code().is_none(),
            "{point}: the child should die by a signal: {}",
            String::from_utf8_lossy(&child.stderr)
        );
        let mut rest = training(&data, &out);
        rest.config.resume = true;
        let resumed = rest
            .run(&device, &mut |_| {})
            .unwrap_or_else(|e| panic!("{point}: resume failed: {e}"));
        assert!(resumed.resumed_from_step.is_some(), "{point}");
        let (a, b) = (losses(&whole), losses(&out));
        assert_eq!(a.len(), b.len(), "{point}: {a:?} vs {b:?}");
        for (x, y) in a.iter().zip(&b) {
            assert!((x - y).abs() < 1e-4, "{point}: {a:?} vs {b:?}");
        }
        let weights = |d: &Path| std::fs::read(d.join("model.safetensors")).unwrap();
        assert_eq!(weights(&whole), weights(&out), "{point}: other weights");
    }
}

#[test]
fn a_resume_with_no_checkpoint_yet_starts_from_the_beginning() {
    let dir = tempfile::tempdir().unwrap();
    let data = dataset(dir.path(), 4);
    let out = dir.path().join("out");
    // A run killed before its first checkpoint leaves a log and nothing to resume.
    std::fs::create_dir_all(&out).unwrap();
    std::fs::write(out.join(TRAIN_LOG), "{\"step\": 0, \"loss\": 9.0}\n{\"st").unwrap();
    let mut run = training(&data, &out);
    run.config.resume = true;
    let outcome = run.run(&candle_core::Device::Cpu, &mut |_| {}).unwrap();
    assert_eq!((outcome.steps, outcome.resumed_from_step), (5, None));
    let curve = losses(&out);
    assert_eq!(curve.len(), 5);
    assert!(curve[0] < 9.0, "the old log was replaced: {curve:?}");
}

#[test]
fn a_resume_with_other_settings_is_refused_not_ignored() {
    let dir = tempfile::tempdir().unwrap();
    let data = dataset(dir.path(), 4);
    let out = dir.path().join("out");
    let device = candle_core::Device::Cpu;
    let mut first = training(&data, &out);
    first.config.stop_after = Some(2);
    assert!(first.run(&device, &mut |_| {}).unwrap().stopped_early);
    type Change = fn(&mut RunConfig);
    let changes: [(&str, Change); 3] = [
        ("--max-steps", |c| c.max_steps = Some(9)),
        ("--lr", |c| c.lr = Some(0.5)),
        ("--batch-size", |c| c.batch_size = 3),
    ];
    for (flag, change) in changes {
        let mut rest = training(&data, &out);
        rest.config.resume = true;
        change(&mut rest.config);
        let err = rest.run(&device, &mut |_| {}).unwrap_err().to_string();
        assert!(
            err.contains(flag) && err.contains("checkpoint's"),
            "{flag}: {err}"
        );
    }
    // The same settings resume.
    let mut rest = training(&data, &out);
    rest.config.resume = true;
    assert_eq!(
        rest.run(&device, &mut |_| {}).unwrap().resumed_from_step,
        Some(2)
    );
}

#[test]
fn a_run_started_from_a_model_continues_from_its_weights_and_architecture() {
    let dir = tempfile::tempdir().unwrap();
    let data = dataset(dir.path(), 4);
    let first = dir.path().join("first");
    let mut run = training(&data, &first);
    run.config.max_steps = Some(12);
    run.run(&candle_core::Device::Cpu, &mut |_| {}).unwrap();
    // Starting from `first`: its config, and its trained weights (so a lower first loss than
    // the random start's).
    let second = dir.path().join("second");
    let mut from = training(&data, &second);
    if let LlarvaStart::Pretrain { config, init, .. } = &mut from.start {
        *config = None;
        *init = Some(first.clone());
    }
    from.run(&candle_core::Device::Cpu, &mut |_| {}).unwrap();
    let read = |d: &Path| std::fs::read_to_string(d.join("config.json")).unwrap();
    assert_eq!(read(&first), read(&second));
    let (a, b) = (losses(&first), losses(&second));
    assert!(
        b[0] < a[0],
        "first losses {} (random) and {} (started from it)",
        a[0],
        b[0]
    );
    // A config beside the model is refused, not ignored.
    let third = dir.path().join("third");
    let mut both = training(&data, &third);
    if let LlarvaStart::Pretrain { init, .. } = &mut both.start {
        *init = Some(first.clone());
    }
    let err = both
        .run(&candle_core::Device::Cpu, &mut |_| {})
        .unwrap_err();
    assert!(err.to_string().contains("give no config"), "{err}");
}

/// A run folder is self-contained (issue 42): stopped, moved elsewhere and resumed there, a
/// run continues its log in the new folder and writes nothing where it used to be; a copy
/// resumes on its own, leaving the original's log as it was.
#[test]
fn a_moved_or_copied_run_resumes_and_writes_only_inside_its_folder() {
    let dir = tempfile::tempdir().unwrap();
    let data = dataset(dir.path(), 4);
    let device = candle_core::Device::Cpu;
    let before = dir.path().join("before");
    let mut first = training(&data, &before);
    first.config.stop_after = Some(3);
    assert!(first.run(&device, &mut |_| {}).unwrap().stopped_early);

    let copy = dir.path().join("copy");
    copy_dir(&before, &copy);
    let moved = dir.path().join("moved");
    std::fs::rename(&before, &moved).unwrap();
    let mut rest = training(&data, &moved);
    rest.config.resume = true;
    rest.run(&device, &mut |_| {}).unwrap();
    assert!(
        !before.exists(),
        "the resumed run wrote into its old folder"
    );
    assert_eq!(losses(&moved).len(), 5);

    let mut again = training(&data, &copy);
    again.config.resume = true;
    again.run(&device, &mut |_| {}).unwrap();
    assert_eq!(losses(&copy).len(), 5);
    assert_eq!(
        losses(&moved).len(),
        5,
        "the copy appended to the original's log"
    );
    assert!(!before.exists());
}

/// Copies the folder `from` to `to`, recursively.
fn copy_dir(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for entry in std::fs::read_dir(from).unwrap() {
        let entry = entry.unwrap();
        let target = to.join(entry.file_name());
        if entry.file_type().unwrap().is_dir() {
            copy_dir(&entry.path(), &target);
        } else {
            std::fs::copy(entry.path(), &target).unwrap();
        }
    }
}
