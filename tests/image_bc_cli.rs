//! End-to-end: `llarva demos` → `llarva image-bc --trace-only` (vision pre-training) →
//! `llarva pretrain --vision-init`; and `llarva image-bc` as a baseline, interrupted and
//! resumed, then driving the simulated robot with `llarva eval --policy image-bc`.
#![allow(clippy::unwrap_used)]

mod common;

use std::path::Path;

use common::{arg as s, assert_clear_error, json, llarva, losses, ok};

#[test]
fn vision_pretraining_starts_step_one_and_the_baseline_acts() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path();
    let demos = root.join("demos");
    ok(&[
        "demos",
        "--task",
        "reach_target",
        "--episodes",
        "2",
        "--image-size",
        "32",
        "--noise",
        "0.2",
        "--out",
        s(&demos),
    ]);
    let data = demos.join("annotations.json");
    let run = llarva(&[
        "demos",
        "--task",
        "reach_target",
        "--episodes",
        "1",
        "--noise",
        "-1",
        "--out",
        s(&root.join("bad-noise")),
    ]);
    assert_clear_error(&run, "--noise -1");
    let train = |out: &Path, extra: &[&str]| {
        let mut args = vec![
            "image-bc",
            "--config",
            "micro",
            "--data",
            s(&data),
            "--out",
            s(out),
            "--max-steps",
            "4",
            "--batch-size",
            "4",
            "--checkpoint-every",
            "2",
            "--trace-points",
            "4",
            "--val-fraction",
            "0.5",
        ];
        args.extend_from_slice(extra);
        ok(&args)
    };

    // Vision pre-training: the trace from the image alone.
    let vision = root.join("vision");
    let out = train(&vision, &["--trace-only"]);
    assert!(out.contains("image-bc: 4 steps"), "{out}");
    for file in [
        "image_bc.json",
        "model.safetensors",
        "loss_curve.png",
        "training.json",
    ] {
        assert!(vision.join(file).is_file(), "{file} missing");
    }
    let summary = json(&vision.join("training.json"));
    assert_eq!(summary["trace_only"], true);
    assert!(summary["final_val_loss"].as_f64().unwrap().is_finite());
    let config = json(&vision.join("image_bc.json"));
    assert_eq!(
        (
            config["trace_points"].as_u64(),
            config["action_dim"].as_u64()
        ),
        (Some(4), Some(0))
    );

    // Grounding: demos label where each named object is seen; the encoder learns to find
    // them by name, through attention readouts with a pointing loss.
    let labels = json(&demos.join("grounding.json"));
    let frames = labels.as_array().unwrap();
    assert!(!frames.is_empty());
    let first = &frames[0]["objects"].as_array().unwrap()[0];
    assert!(
        first["name"].as_str().unwrap().ends_with(" sphere"),
        "{first}"
    );
    assert!(
        (0.0..32.0).contains(&first["x"].as_f64().unwrap()),
        "{first}"
    );
    let grounded = root.join("grounding");
    let grounding = demos.join("grounding.json");
    let out = ok(&[
        "image-bc",
        "--config",
        "micro",
        "--grounding",
        "--data",
        s(&grounding),
        "--attention-heads",
        "2",
        "--pointing-weight",
        "1",
        "--out",
        s(&grounded),
        "--max-steps",
        "2",
        "--batch-size",
        "4",
    ]);
    assert!(out.contains("image-bc: 2 steps"), "{out}");
    let config = json(&grounded.join("image_bc.json"));
    assert_eq!(config["trace_points"], 1);
    assert_eq!(config["attention_heads"], 2);
    let words: Vec<&str> = config["task_words"]
        .as_array()
        .unwrap()
        .iter()
        .map(|w| w.as_str().unwrap())
        .collect();
    assert!(words.contains(&"sphere"), "{words:?}");
    let run = llarva(&[
        "image-bc",
        "--config",
        "micro",
        "--grounding",
        "--data",
        s(&data),
        "--out",
        s(&root.join("not-grounding")),
    ]);
    assert_clear_error(&run, "annotations.json");

    // Step 1 starts from that encoder.
    let step_one = |out: &Path, extra: &[&str]| {
        let mut args = vec![
            "pretrain",
            "--config",
            "micro",
            "--data",
            s(&data),
            "--out",
            s(out),
            "--max-steps",
            "2",
            "--batch-size",
            "4",
            "--vision-init",
            s(&vision),
        ];
        args.extend_from_slice(extra);
        ok(&args)
    };
    let base = root.join("base");
    step_one(&base, &[]);
    assert!(base.join("model.safetensors").is_file());
    // With --freeze-vision only the projector and the decoder learn: the encoder is saved as
    // it came in, bit for bit.
    let frozen = root.join("frozen");
    step_one(&frozen, &["--freeze-vision"]);
    let cpu = candle_core::Device::Cpu;
    let read = |dir: &Path| llarva_model::read_safetensors(&dir.join("model.safetensors"), &cpu);
    let (init, after, moved) = (
        read(&vision).unwrap(),
        read(&frozen).unwrap(),
        read(&base).unwrap(),
    );
    let bits = |t: &candle_core::Tensor| -> Vec<u32> {
        let v: Vec<f32> = t.flatten_all().unwrap().to_vec1().unwrap();
        v.into_iter().map(f32::to_bits).collect()
    };
    let vision_names: Vec<&String> = init
        .keys()
        .filter(|k| k.starts_with(llarva_model::VISION_TOWER))
        .collect();
    assert!(!vision_names.is_empty());
    for name in &vision_names {
        assert_eq!(bits(&init[*name]), bits(&after[*name]), "{name} moved");
    }
    assert!(
        vision_names
            .iter()
            .any(|n| bits(&init[*n]) != bits(&moved[*n])),
        "without --freeze-vision the encoder trains"
    );
    let summary = json(&frozen.join("training.json"));
    let all = json(&base.join("training.json"));
    assert!(
        summary["trainable_parameters"].as_u64() < all["trainable_parameters"].as_u64(),
        "{summary}"
    );
    // Freezing needs an encoder to keep.
    let run = llarva(&[
        "pretrain",
        "--config",
        "micro",
        "--data",
        s(&data),
        "--out",
        s(&root.join("freeze-nothing")),
        "--freeze-vision",
    ]);
    assert_clear_error(&run, "--vision-init");
    // An encoder of another shape is refused, naming the flag.
    let run = llarva(&[
        "pretrain",
        "--config",
        "tiny",
        "--data",
        s(&data),
        "--out",
        s(&root.join("wrong")),
        "--max-steps",
        "1",
        "--vision-init",
        s(&vision),
    ]);
    assert_clear_error(&run, "--vision-init");

    // The baseline: image and state in, action out; a run stopped and resumed is the same run.
    let whole = root.join("bc-whole");
    train(&whole, &[]);
    let bc = root.join("bc");
    let out = train(&bc, &["--stop-after", "3"]);
    assert!(out.contains("stopped at step 3 of 4"), "{out}");
    // Resuming on another split of the data is refused, naming the flag (issue 42).
    let run = llarva(&[
        "image-bc",
        "--config",
        "micro",
        "--data",
        s(&data),
        "--out",
        s(&bc),
        "--resume",
        "--val-fraction",
        "0",
    ]);
    assert_clear_error(&run, "--val-fraction is 0 where the checkpoint's is 0.5");
    train(&bc, &["--resume"]);
    let (a, b) = (
        losses(&whole.join("train_log.jsonl")),
        losses(&bc.join("train_log.jsonl")),
    );
    assert_eq!(a.len(), 4);
    for (x, y) in a.iter().zip(&b) {
        assert!((x - y).abs() < 1e-4, "{a:?} vs {b:?}");
    }
    assert!(bc.join("normalization.json").is_file());

    let report = root.join("report.json");
    ok(&[
        "eval",
        "--sim",
        "--policy",
        "image-bc",
        "--model",
        s(&bc),
        "--task",
        "reach_target",
        "--episodes",
        "1",
        "--seeds",
        "1",
        "--max-steps",
        "3",
        "--json",
        s(&report),
    ]);
    let report = json(&report);
    assert_eq!(report["policy"], "image-bc");
    let summary = &report["summary"][0];
    assert_eq!(summary["predictions"], 3, "{summary}");
    assert_eq!(summary["parse_failures"], 0, "{summary}");

    // A trace-only model cannot act, and the baseline has no default model.
    let run = llarva(&[
        "eval",
        "--sim",
        "--policy",
        "image-bc",
        "--model",
        s(&vision),
        "--task",
        "reach_target",
        "--episodes",
        "1",
        "--seeds",
        "1",
        "--max-steps",
        "2",
    ]);
    assert_clear_error(&run, "--trace-only");
    let run = llarva(&["eval", "--sim", "--policy", "image-bc", "--episodes", "1"]);
    assert_clear_error(&run, "--model");
}
