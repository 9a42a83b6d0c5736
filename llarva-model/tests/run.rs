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
            checkpoint_every: 2,
            val_fraction: 0.25,
            val_records: 3,
            seed: 1,
            ..RunConfig::default()
        },
        start: LlarvaStart::Pretrain {
            config: Some(Box::new(named_config("micro").unwrap())),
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
    assert!(matches!(err, ModelError::OtherData { .. }), "{err}");
    assert!(err.to_string().contains("same data"), "{err}");
}
