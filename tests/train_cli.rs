//! End-to-end: `llarva demos` → `llarva pretrain` (micro config, seconds) → `llarva
//! fine-tune`, interrupted and resumed → `llarva eval --sim --policy model` with the adapter,
//! and the report JSON parsed and checked.
#![allow(clippy::unwrap_used)]

mod common;

use std::path::Path;

use common::{arg as s, json, llarva, losses, ok, text};

#[test]
fn demos_pretrain_fine_tune_resume_and_eval() {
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
        "--out",
        s(&demos),
    ]);
    let data = demos.join("annotations.json");

    // Step 1: every weight of a micro model.
    let base = root.join("base");
    let out = ok(&[
        "pretrain",
        "--data",
        s(&data),
        "--out",
        s(&base),
        "--config",
        "micro",
        "--max-steps",
        "6",
        "--batch-size",
        "4",
        "--checkpoint-every",
        "3",
        "--val-fraction",
        "0.5",
    ]);
    assert!(out.contains("pretrain: 6 steps"), "{out}");
    for file in [
        "config.json",
        "model.safetensors",
        "tokenizer.json",
        "normalization.json",
        "llarva_prompt.json",
        "loss_curve.png",
        "training.json",
    ] {
        assert!(
            base.join(file).is_file(),
            "{file} missing in {}",
            base.display()
        );
    }
    let curve = image::open(base.join("loss_curve.png")).unwrap();
    assert!(curve.width() > 100);
    let summary = json(&base.join("training.json"));
    assert_eq!(summary["steps"], 6);
    assert!(summary["val_records"].as_u64().unwrap() > 0, "{summary}");
    assert!(summary["final_val_loss"].as_f64().unwrap().is_finite());
    let spec = json(&base.join("llarva_prompt.json"));
    assert_eq!(
        (spec["history"].as_u64(), spec["steps"].as_u64()),
        (Some(5), Some(1))
    );
    assert_eq!(losses(&base.join("train_log.jsonl")).len(), 6);

    // A second run into the same folder refuses to clobber it.
    let run = llarva(&[
        "pretrain",
        "--data",
        s(&data),
        "--out",
        s(&base),
        "--config",
        "micro",
    ]);
    assert_ne!(run.status.code(), Some(0));
    assert!(
        text(&run.stderr).contains("--resume"),
        "{}",
        text(&run.stderr)
    );

    // Step 2, in one go and interrupted after 2 steps then resumed: the same loss curve.
    let fine_tune = |out: &Path, extra: &[&str]| {
        let mut args = vec![
            "fine-tune",
            "--base",
            s(&base),
            "--data",
            s(&data),
            "--out",
            s(out),
            "--max-steps",
            "5",
            "--batch-size",
            "4",
            "--lora-r",
            "4",
            "--checkpoint-every",
            "2",
        ];
        args.extend_from_slice(extra);
        ok(&args)
    };
    let whole = root.join("adapter-whole");
    fine_tune(&whole, &[]);
    let adapter = root.join("adapter");
    let out = fine_tune(&adapter, &["--stop-after", "3"]);
    assert!(out.contains("stopped at step 3 of 5"), "{out}");
    assert!(!adapter.join("adapter_model.safetensors").exists());
    fine_tune(&adapter, &["--resume"]);
    let (a, b) = (
        losses(&whole.join("train_log.jsonl")),
        losses(&adapter.join("train_log.jsonl")),
    );
    assert_eq!(a.len(), 5);
    assert_eq!(a.len(), b.len());
    for (x, y) in a.iter().zip(&b) {
        assert!((x - y).abs() < 1e-4, "{a:?} vs {b:?}");
    }
    for file in [
        "adapter_config.json",
        "adapter_model.safetensors",
        "llarva_prompt.json",
        "loss_curve.png",
    ] {
        assert!(adapter.join(file).is_file(), "{file} missing");
    }
    assert_eq!(json(&adapter.join("adapter_config.json"))["r"], 4);
    assert_eq!(json(&adapter.join("training.json"))["resumed_from_step"], 3);

    // The adapter drives the simulated robot; the report is parsed and checked.
    let report = root.join("report.json");
    let media = root.join("media");
    let table = ok(&[
        "eval",
        "--sim",
        "--policy",
        "model",
        "--model",
        s(&base),
        "--adapter",
        s(&adapter),
        "--task",
        "reach_target",
        "--episodes",
        "2",
        "--seeds",
        "1",
        "--max-steps",
        "4",
        "--json",
        s(&report),
        "--save-episodes",
        s(&media),
    ]);
    assert!(table.contains("reach_target"), "{table}");
    let report = json(&report);
    assert_eq!(report["policy"], "model");
    let runs = report["runs"].as_array().unwrap();
    assert_eq!(runs.len(), 2);
    for run in runs {
        assert_eq!(run["task"], "reach_target");
        assert!(run["steps"].as_u64().unwrap() <= 4, "{run}");
        assert!(run["success"].is_boolean());
    }
    let summary = &report["summary"][0];
    assert_eq!(summary["episodes"], 2);
    assert_eq!(summary["parse_failures"], 0, "{summary}");
    assert!(summary["predictions"].as_u64().unwrap() >= 2, "{summary}");
    let gif = media.join("reach_target/seed0_ep0.gif");
    assert!(
        image::open(&gif).is_ok(),
        "{} does not decode",
        gif.display()
    );
    assert!(media.join("reach_target/seed0_ep1_trace.png").is_file());

    // Resuming on another split of the data is refused, naming the flag (issue 42).
    let run = llarva(&[
        "fine-tune",
        "--base",
        s(&base),
        "--data",
        s(&data),
        "--out",
        s(&adapter),
        "--resume",
        "--val-fraction",
        "0",
    ]);
    assert_ne!(run.status.code(), Some(0));
    assert!(
        text(&run.stderr).contains("--val-fraction is 0 where the checkpoint's is 0.05"),
        "{}",
        text(&run.stderr)
    );
}

#[test]
fn training_input_errors_are_clear() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path();
    let check = |args: &[&str], needle: &str| {
        let run = llarva(args);
        let stderr = text(&run.stderr);
        assert_ne!(run.status.code(), Some(0), "{stderr}");
        assert!(stderr.starts_with("error: "), "{stderr}");
        assert!(stderr.contains(needle), "expected {needle:?} in {stderr}");
        assert!(!stderr.contains("panicked"), "{stderr}");
    };
    let missing = root.join("missing.json");
    let out = root.join("out");
    check(
        &["pretrain", "--data", s(&missing), "--out", s(&out)],
        "missing.json",
    );

    let broken = root.join("broken.json");
    std::fs::write(&broken, "[{\"id\": 1, \"conversations\": 3}]").unwrap();
    check(
        &["pretrain", "--data", s(&broken), "--out", s(&out)],
        "broken.json",
    );

    let no_image = root.join("no_image.json");
    let record = llarva_prompt::Record::new(
        llarva_prompt::RecordId::Number(7),
        Some("frames/0.png".into()),
        &llarva_prompt::Instruction::example(),
        &llarva_prompt::Response::example(),
        &llarva_prompt::Format::default(),
    );
    llarva_prompt::write_dataset(&no_image, &[record], llarva_prompt::Layout::Array).unwrap();
    check(
        &["pretrain", "--data", s(&no_image), "--out", s(&out)],
        "frames/0.png",
    );

    check(
        &[
            "pretrain",
            "--data",
            s(&no_image),
            "--out",
            s(&out),
            "--config",
            "huge",
        ],
        "huge",
    );
    check(
        &[
            "fine-tune",
            "--base",
            s(&root.join("no-base")),
            "--data",
            s(&no_image),
            "--out",
            s(&out),
        ],
        "no-base",
    );
    check(
        &[
            "fine-tune",
            "--base",
            s(root),
            "--data",
            s(&no_image),
            "--out",
            s(&out),
            "--resume",
        ],
        // No checkpoint yet: the resume starts from the beginning, which needs a base.
        "no model there",
    );
}

#[test]
fn pretrain_with_the_pointing_loss_and_grounding_questions() {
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
        "64",
        "--out",
        s(&demos),
    ]);
    let data = demos.join("annotations.json");
    let base = root.join("base");
    let pretrain = |out: &Path, weight: &str| {
        llarva(&[
            "pretrain",
            "--data",
            s(&data),
            "--out",
            s(out),
            "--config",
            "micro",
            "--max-steps",
            "3",
            "--batch-size",
            "4",
            "--pointing-weight",
            weight,
        ])
    };
    let run = pretrain(&base, "1");
    assert!(run.status.success(), "{}", text(&run.stderr));
    let config = json(&base.join("config.json"));
    assert_eq!(config["pointing_weight"].as_f64(), Some(1.0));
    let tensors =
        llarva_model::read_safetensors(&base.join("model.safetensors"), &candle_core::Device::Cpu)
            .unwrap();
    for name in ["pointing_head.query.weight", "pointing_head.key.weight"] {
        assert!(tensors.contains_key(name), "{name} is not saved");
    }
    // Step 2 keeps the loss (the head frozen with the base) and trains as usual.
    let adapter = root.join("adapter");
    let out = ok(&[
        "fine-tune",
        "--base",
        s(&base),
        "--data",
        s(&data),
        "--out",
        s(&adapter),
        "--max-steps",
        "2",
        "--batch-size",
        "4",
        "--lora-r",
        "2",
    ]);
    assert!(out.contains("fine-tune: 2 steps"), "{out}");
    // Co-trained on grounding questions about the demos' frames (64 px, so that the spheres
    // are seen by enough pixels): half the steps.
    let grounded = root.join("grounded");
    let out = ok(&[
        "pretrain",
        "--data",
        s(&data),
        "--out",
        s(&grounded),
        "--config",
        "micro",
        "--max-steps",
        "4",
        "--batch-size",
        "4",
        "--pointing-weight",
        "1",
        "--grounding",
        s(&demos.join("grounding.json")),
    ]);
    assert!(out.contains("pretrain: 4 steps"), "{out}");
    let summary = json(&grounded.join("training.json"));
    assert!(
        summary["grounding_records"].as_u64().unwrap() > 0,
        "{summary}"
    );
    let run = llarva(&[
        "pretrain",
        "--data",
        s(&data),
        "--out",
        s(&root.join("share")),
        "--config",
        "micro",
        "--grounding",
        s(&demos.join("grounding.json")),
        "--grounding-share",
        "1",
    ]);
    assert!(!run.status.success());
    assert!(text(&run.stderr).contains("--grounding-share 1"));
    // A weight that is not a number >= 0 is refused by name.
    let run = pretrain(&root.join("bad"), "-1");
    assert!(!run.status.success());
    let stderr = text(&run.stderr);
    assert!(stderr.contains("--pointing-weight -1"), "{stderr}");
    assert!(!stderr.contains("panicked"), "{stderr}");
}

/// Issue 42: the same `pretrain` command again with `--resume` added continues the run; a
/// resume whose `--config` differs from the checkpoint's is refused, naming a setting that
/// differs. Before, any `--config` on a resume was refused, the run's own too.
#[test]
fn the_same_command_with_resume_added_continues_the_run() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path();
    let demos = root.join("demos");
    let episodes = ["--task", "reach_target", "--episodes", "1"];
    ok(&[
        &["demos"],
        &episodes[..],
        &["--image-size", "32", "--out", s(&demos)],
    ]
    .concat());
    let data = demos.join("annotations.json");
    let out = root.join("run");
    let command = [
        "pretrain",
        "--data",
        s(&data),
        "--out",
        s(&out),
        "--config",
        "micro",
        "--max-steps",
        "4",
        "--batch-size",
        "2",
        "--checkpoint-every",
        "2",
        "--val-fraction",
        "0",
    ];
    let stopped = ok(&[&command[..], &["--stop-after", "2"]].concat());
    assert!(stopped.contains("--resume"), "{stopped}");

    let mut other = command.to_vec();
    other[6] = "tiny";
    let run = llarva(&[&other[..], &["--resume"]].concat());
    let stderr = text(&run.stderr);
    assert_ne!(run.status.code(), Some(0), "{stderr}");
    assert!(
        stderr.contains("checkpoint's architecture") && stderr.contains("text_config."),
        "{stderr}"
    );

    ok(&[&command[..], &["--resume"]].concat());
    let summary = json(&out.join("training.json"));
    assert_eq!(summary["steps"], 4, "{summary}");
    assert_eq!(summary["resumed_from_step"], 2, "{summary}");
    assert_eq!(losses(&out.join("train_log.jsonl")).len(), 4);
}

/// Runs `llarva` with `args` in the working directory `cwd`.
fn llarva_in(cwd: &Path, args: &[&str]) -> std::process::Output {
    std::process::Command::new(env!("CARGO_BIN_EXE_llarva"))
        .args(args)
        .current_dir(cwd)
        .output()
        .unwrap()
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

/// A dataset of `episodes` reach_target demos at 32 px in `root/demos`.
fn demos(root: &Path, episodes: &str) -> std::path::PathBuf {
    let demos = root.join("demos");
    let size = ["--image-size", "32", "--out", s(&demos)];
    ok(&[
        &["demos", "--task", "reach_target", "--episodes", episodes][..],
        &size,
    ]
    .concat());
    demos.join("annotations.json")
}

/// Issue 42: a run folder is self-contained. A run started with a relative `--out` in one
/// working directory, copied elsewhere and resumed from a third, logs only into the copy and
/// leaves the original's log as it was; the run folder moved resumes too. Before, the
/// checkpoint kept the log's path relative to the first working directory, and a resume
/// appended there (or failed: "No such file or directory").
#[test]
fn a_copied_or_moved_run_resumes_from_any_working_directory_writing_only_inside_out() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path();
    let data = demos(root, "1");
    let (first, third) = (root.join("w1"), root.join("w3"));
    for cwd in [&first, &third] {
        std::fs::create_dir_all(cwd).unwrap();
    }
    let command = |out: &'static str| {
        let steps = [
            "--max-steps",
            "4",
            "--batch-size",
            "2",
            "--checkpoint-every",
            "2",
        ];
        let data = [
            "pretrain",
            "--data",
            s(&data),
            "--out",
            out,
            "--config",
            "micro",
        ];
        [&data[..], &steps, &["--val-fraction", "0"]].concat()
    };
    let run = llarva_in(
        &first,
        &[&command("run")[..], &["--stop-after", "2"]].concat(),
    );
    assert!(run.status.success(), "{}", text(&run.stderr));
    let original = first.join("run");
    let original_log = std::fs::read(original.join("train_log.jsonl")).unwrap();
    copy_dir(&original, &root.join("copy"));

    let resume =
        |out: &'static str| llarva_in(&third, &[&command(out)[..], &["--resume"]].concat());
    let run = resume("../copy");
    assert!(run.status.success(), "{}", text(&run.stderr));
    assert_eq!(losses(&root.join("copy/train_log.jsonl")).len(), 4);
    assert_eq!(json(&root.join("copy/training.json"))["steps"], 4);
    assert_eq!(
        std::fs::read(original.join("train_log.jsonl")).unwrap(),
        original_log,
        "the copy wrote into the original's log"
    );
    let written = |cwd: &Path| std::fs::read_dir(cwd).unwrap().count();
    assert_eq!(
        written(&third),
        0,
        "the resume wrote into its working directory"
    );

    std::fs::rename(&original, root.join("moved")).unwrap();
    let run = resume("../moved");
    assert!(run.status.success(), "{}", text(&run.stderr));
    assert_eq!(losses(&root.join("moved/train_log.jsonl")).len(), 4);
    assert!(!original.exists(), "the moved run wrote where it was");
    assert_eq!(
        written(&third),
        0,
        "the resume wrote into its working directory"
    );
}

/// Issue 42: `--val-fraction` and `--checkpoint-every` come back from the checkpoint. Left out
/// on `--resume`, the run's own are used (the same two held-out episodes, a validation
/// every 2 steps); given and different, the resume is refused naming the flag and both values.
/// Before, a resume took the defaults (0.05 and 200) for them.
#[test]
fn a_resume_keeps_the_runs_val_fraction_and_checkpoint_interval() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path();
    let data = demos(root, "3");
    let out = root.join("run");
    let base = [
        "pretrain",
        "--data",
        s(&data),
        "--out",
        s(&out),
        "--config",
        "micro",
    ];
    let steps = ["--max-steps", "6", "--batch-size", "2"];
    let command = [&base[..], &steps].concat();
    let settings = ["--checkpoint-every", "2", "--val-fraction", "0.67"];
    ok(&[&command[..], &settings, &["--stop-after", "2"]].concat());
    // Two of the three episodes held out (the default, 0.05, holds out one).
    let val_records = json(&out.join("checkpoints/last/run_data.json"))["val_records"].clone();
    let records = json(&data).as_array().unwrap().len() as u64;
    assert!(
        val_records.as_u64().unwrap() * 2 > records,
        "{val_records} of {records}"
    );

    for (flag, given, kept) in [
        ("--val-fraction", "0.25", "0.67"),
        ("--checkpoint-every", "3", "2"),
    ] {
        let run = llarva(&[&command[..], &["--resume", flag, given]].concat());
        let stderr = text(&run.stderr);
        assert_ne!(run.status.code(), Some(0), "{stderr}");
        let named = format!("{flag} is {given} where the checkpoint's is {kept}");
        assert!(stderr.contains(&named), "{stderr}");
    }

    ok(&[&command[..], &["--resume"]].concat());
    let summary = json(&out.join("training.json"));
    assert_eq!(summary["steps"], 6, "{summary}");
    assert_eq!(summary["val_records"], val_records, "{summary}");
    let val_steps: Vec<u64> = std::fs::read_to_string(out.join("val_log.jsonl"))
        .unwrap()
        .lines()
        .map(|l| {
            serde_json::from_str::<serde_json::Value>(l).unwrap()["step"]
                .as_u64()
                .unwrap()
        })
        .collect();
    assert_eq!(val_steps, [2, 4, 6]);
}
