//! End to end: `llarva train-keyframes` trains a (tiny) keyframe model in the simulator, resumes
//! after an interruption, and `llarva eval --sim`, `eval --probe` and `predict --depth` run it.
#![allow(clippy::unwrap_used)]

mod common;

use std::path::Path;

use common::{assert_clear_error, llarva, text};

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

fn train(out: &Path, steps: &str, extra: &[&str]) -> std::process::Output {
    let mut args = vec![
        "train-keyframes",
        "--out",
        s(out),
        "--task",
        "reach_target",
        "--keyframes-per-task",
        "6",
        "--steps",
        steps,
        "--batch-size",
        "2",
        "--checkpoint-every",
        "2",
    ];
    args.extend_from_slice(extra);
    llarva(&args)
}

#[test]
fn a_keyframe_model_trains_resumes_and_runs_in_eval_probe_and_predict() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("kf");
    let run = train(&out, "2", &[]);
    assert!(run.status.success(), "{}", text(&run.stderr));
    assert!(out.join("checkpoints/last/optimizer.safetensors").is_file());
    assert!(out.join("loss_curve.png").is_file());
    // More steps with the same settings are refused without --resume's match: a run of 4
    // steps is other settings, so it is a clear error to resume it from the 2-step run.
    let run = train(&out, "4", &["--resume"]);
    assert_clear_error(&run, "other settings");
    // The same settings resume (and the model is written again), without making the data
    // again: the run had finished.
    let run = train(&out, "2", &["--resume"]);
    assert!(run.status.success(), "{}", text(&run.stderr));
    assert!(
        !text(&run.stderr).contains("keyframes from"),
        "{}",
        text(&run.stderr)
    );
    let log = std::fs::read_to_string(out.join("keyframe_log.jsonl")).unwrap();
    assert_eq!(
        log.lines().count(),
        2,
        "a finished run resumed takes no more steps"
    );

    // Closed loop: keyframe control is the model's own, so --control is not needed.
    let report = dir.path().join("report.json");
    let run = llarva(&[
        "eval",
        "--sim",
        "--model",
        s(&out),
        "--task",
        "reach_target",
        "--episodes",
        "1",
        "--seeds",
        "1",
        "--json",
        s(&report),
    ]);
    assert!(run.status.success(), "{}", text(&run.stderr));
    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&report).unwrap()).unwrap();
    assert_eq!(report["control"], "end-effector keyframe", "{report}");
    let runs = report["runs"].as_array().unwrap();
    assert!(runs[0]["predictions"].as_u64().unwrap() >= 1);
    assert_eq!(runs[0]["parse_failures"], 0);

    // Another control mode is a clear error naming the fix.
    let run = llarva(&[
        "eval",
        "--sim",
        "--model",
        s(&out),
        "--task",
        "reach_target",
        "--control",
        "joint velocity",
        "--episodes",
        "1",
        "--seeds",
        "1",
    ]);
    assert_clear_error(&run, "--control keyframe");

    let run = llarva(&[
        "eval",
        "--sim",
        "--probe",
        "--control",
        "keyframe",
        "--model",
        s(&out),
        "--task",
        "reach_target",
        "--episodes",
        "1",
        "--json",
    ]);
    assert!(run.status.success(), "{}", text(&run.stderr));
    let probe: serde_json::Value = serde_json::from_slice(&run.stdout).unwrap();
    let row = &probe["summary"][0];
    for field in ["position_cm_p50", "depth_cm_p50", "lateral_cm_p50"] {
        assert!(row[field].as_f64().unwrap().is_finite(), "{field}: {row}");
    }

    let repo = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let image = repo.join("samples/open_drawer.png");
    let depth = repo.join("samples/open_drawer_depth.png");
    let run = llarva(&[
        "predict",
        s(&image),
        "--task",
        "open the top drawer",
        "--model",
        s(&out),
        "--depth",
        s(&depth),
        "--json",
    ]);
    assert!(run.status.success(), "{}", text(&run.stderr));
    let prediction: serde_json::Value = serde_json::from_slice(&run.stdout).unwrap();
    let answer = llarva_prompt::Response::parse(prediction["answer"].as_str().unwrap()).unwrap();
    assert_eq!(answer.actions[0].len(), 7, "a pose and the gripper");
    let run = llarva(&[
        "predict",
        s(&image),
        "--task",
        "open the top drawer",
        "--model",
        s(&out),
    ]);
    assert_clear_error(&run, "--depth");
}

#[test]
fn a_first_frame_model_and_an_ensemble_run_in_eval_and_predict() {
    let dir = tempfile::tempdir().unwrap();
    let plain = dir.path().join("kf");
    let run = train(&plain, "2", &[]);
    assert!(run.status.success(), "{}", text(&run.stderr));
    // A model that reads the episode's first frame beside the current one, as the ensemble's
    // second member (its readout is the same shape; its inputs may differ).
    let first = plain.join("first");
    let run = train(&first, "2", &["--first-frame", "--seed", "1"]);
    assert!(run.status.success(), "{}", text(&run.stderr));
    let config: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(first.join("keyframe_config.json")).unwrap())
            .unwrap();
    assert_eq!(config["first_frame"], true);
    std::fs::write(
        plain.join("keyframe_ensemble.json"),
        r#"{"members": [".", "first"]}"#,
    )
    .unwrap();

    for model in [&first, &plain] {
        let run = llarva(&[
            "eval",
            "--sim",
            "--model",
            s(model),
            "--task",
            "pick_and_lift",
            "--episodes",
            "1",
            "--seeds",
            "1",
            "--json",
        ]);
        assert!(run.status.success(), "{}", text(&run.stderr));
        let report: serde_json::Value = serde_json::from_slice(&run.stdout).unwrap();
        assert!(report["runs"][0]["predictions"].as_u64().unwrap() >= 1);
        assert_eq!(report["runs"][0]["parse_failures"], 0, "{report}");
    }

    let repo = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let image = repo.join("samples/open_drawer.png");
    let depth = repo.join("samples/open_drawer_depth.png");
    let predict = |extra: &[&str]| {
        let mut args = vec![
            "predict",
            s(&image),
            "--task",
            "open the top drawer",
            "--model",
            s(&plain),
            "--depth",
            s(&depth),
            "--keyframe",
            "2",
            "--json",
        ];
        args.extend_from_slice(extra);
        llarva(&args)
    };
    // Without --first-image the image is its own first frame; with it, the first frame given.
    for extra in [
        &[][..],
        &["--first-image", s(&image), "--first-depth", s(&depth)][..],
    ] {
        let run = predict(extra);
        assert!(run.status.success(), "{extra:?}: {}", text(&run.stderr));
        let prediction: serde_json::Value = serde_json::from_slice(&run.stdout).unwrap();
        let answer =
            llarva_prompt::Response::parse(prediction["answer"].as_str().unwrap()).unwrap();
        assert_eq!(answer.actions[0].len(), 7, "a pose and the gripper");
    }
    assert_clear_error(&predict(&["--first-image", s(&image)]), "--first-depth");
    assert_clear_error(&predict(&["--first-depth", s(&depth)]), "--first-image");

    // An ensemble member that is not there is named.
    std::fs::write(
        plain.join("keyframe_ensemble.json"),
        r#"{"members": [".", "elsewhere"]}"#,
    )
    .unwrap();
    assert_clear_error(&predict(&[]), "elsewhere");
}

#[test]
fn a_keyframe_run_killed_after_a_checkpoint_and_moved_resumes_to_the_same_weights() {
    let dir = tempfile::tempdir().unwrap();
    let straight = dir.path().join("straight");
    let run = train(&straight, "4", &[]);
    assert!(run.status.success(), "{}", text(&run.stderr));
    // Killed (as by `kill -9`) right after the first checkpoint, at step 2 of 4.
    let killed = dir.path().join("killed");
    let mut args = vec![
        "train-keyframes",
        "--out",
        s(&killed),
        "--task",
        "reach_target",
        "--keyframes-per-task",
        "6",
        "--steps",
        "4",
        "--batch-size",
        "2",
        "--checkpoint-every",
        "2",
    ];
    let run = common::llarva_env(
        &args,
        &[(
            "LLARVA_TEST_ABORT_AT",
            Path::new("checkpoint-old-removed:1"),
        )],
    );
    assert!(!run.status.success(), "the crash hook did not stop the run");
    assert!(!killed.join("keyframe_model.safetensors").exists());
    // The run folder moved before the resume (issue 42): the run continues there and writes
    // nothing where it used to be.
    let moved = dir.path().join("moved");
    std::fs::rename(&killed, &moved).unwrap();
    args[2] = s(&moved);
    args.push("--resume");
    let run = llarva(&args);
    assert!(run.status.success(), "{}", text(&run.stderr));
    assert!(
        !killed.exists(),
        "the resumed run wrote into its old folder"
    );
    let weights = |out: &Path| std::fs::read(out.join("keyframe_model.safetensors")).unwrap();
    assert!(
        weights(&straight) == weights(&moved),
        "the resumed run trained other weights"
    );
    let log = std::fs::read_to_string(moved.join("keyframe_log.jsonl")).unwrap();
    assert_eq!(log.lines().count(), 4, "{log}");
    assert!(moved.join("checkpoints/last/run_data.json").is_file());
}

/// Issue 42, for `train-keyframes`: a run started with a relative `--out` in one working
/// directory, killed after a checkpoint, copied and resumed from a third working directory,
/// logs only into the copy and leaves the original's log as it was; the original, moved,
/// resumes too. Before, the checkpoint kept the log's path relative to the first working
/// directory, and a resume from elsewhere appended there or failed. `--checkpoint-every`
/// left out on the resume is the run's own; given and different, it is refused by name.
#[test]
fn a_keyframe_run_copied_or_moved_resumes_from_any_working_directory() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path();
    let (first, third) = (root.join("w1"), root.join("w3"));
    for cwd in [&first, &third] {
        std::fs::create_dir_all(cwd).unwrap();
    }
    let command = |out: &'static str| {
        let data = ["train-keyframes", "--out", out, "--task", "reach_target"];
        let steps = [
            "--keyframes-per-task",
            "6",
            "--steps",
            "4",
            "--batch-size",
            "2",
        ];
        [&data[..], &steps].concat()
    };
    let run = |cwd: &Path, args: &[&str], abort: bool| {
        let mut command = std::process::Command::new(env!("CARGO_BIN_EXE_llarva"));
        command.args(args).current_dir(cwd);
        if abort {
            command.env("LLARVA_TEST_ABORT_AT", "checkpoint-old-removed:1");
        }
        command.output().unwrap()
    };
    let every = ["--checkpoint-every", "2"];
    let killed = run(&first, &[&command("kf")[..], &every].concat(), true);
    assert!(
        !killed.status.success(),
        "the crash hook did not stop the run"
    );
    let original = first.join("kf");
    let log = |out: &Path| std::fs::read_to_string(out.join("keyframe_log.jsonl")).unwrap();
    let original_log = log(&original);
    assert_eq!(original_log.lines().count(), 2, "{original_log}");
    let copy = root.join("copy");
    std::fs::create_dir_all(copy.join("checkpoints/last")).unwrap();
    for entry in walk(&original) {
        let target = copy.join(entry.strip_prefix(&original).unwrap());
        std::fs::copy(&entry, target).unwrap();
    }

    let resume = |out: &'static str, extra: &[&str]| {
        run(
            &third,
            &[&command(out)[..], &["--resume"], extra].concat(),
            false,
        )
    };
    // A checkpoint interval other than the run's is refused by name (issue 42).
    let refused = resume("../copy", &["--checkpoint-every", "3"]);
    assert!(!refused.status.success());
    let says = "--checkpoint-every is 3 where the checkpoint's is 2";
    assert!(
        text(&refused.stderr).contains(says),
        "{}",
        text(&refused.stderr)
    );
    let resumed = resume("../copy", &every);
    assert!(resumed.status.success(), "{}", text(&resumed.stderr));
    assert_eq!(log(&copy).lines().count(), 4);
    assert_eq!(
        log(&original),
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
    // Left out, the run's own interval comes back (before, the default 250 was refused).
    let resumed = resume("../moved", &[]);
    assert!(resumed.status.success(), "{}", text(&resumed.stderr));
    assert_eq!(log(&root.join("moved")).lines().count(), 4);
    let settings = std::fs::read_to_string(root.join("moved/keyframe_training.json")).unwrap();
    let settings: serde_json::Value = serde_json::from_str(&settings).unwrap();
    assert_eq!(settings["checkpoint_every"], 2, "{settings}");
    assert!(!original.exists(), "the moved run wrote where it was");
    assert_eq!(
        written(&third),
        0,
        "the resume wrote into its working directory"
    );
}

/// The files under `dir`, recursively.
#[test]
fn demos_played_by_a_model_record_the_experts_keyframes_from_the_states_it_reaches() {
    let dir = tempfile::tempdir().unwrap();
    let model = Path::new(env!("CARGO_MANIFEST_DIR")).join("../models/llarva-tiny");
    let demos = |out: &Path, extra: &[&str]| {
        let mut args = vec![
            "demos",
            "--task",
            "reach_target",
            "--control",
            "keyframe",
            "--episodes",
            "2",
            "--seed",
            "900000",
            "--json",
            "--out",
            s(out),
        ];
        args.extend_from_slice(extra);
        llarva(&args)
    };
    let expert = dir.path().join("expert");
    assert!(demos(&expert, &[]).status.success());
    let played = dir.path().join("played");
    let run = demos(&played, &["--executor", s(&model)]);
    assert!(run.status.success(), "{}", text(&run.stderr));
    let summary: serde_json::Value = serde_json::from_slice(&run.stdout).unwrap();
    assert_eq!(summary["episodes_kept"], 2, "{summary}");
    let read = |dir: &Path| -> Vec<llarva_prompt::Sample> {
        let samples = llarva_prompt::read_dataset(dir.join("annotations.json")).unwrap();
        samples.into_iter().map(|s| s.unwrap()).collect()
    };
    let (expert, played) = (read(&expert), read(&played));
    // Whatever state the model reached, the recorded keyframe is the expert's: reach_target's
    // one keyframe, the target (the plain demo's keyframe of the same scene).
    assert!(played.len() >= 2);
    for sample in &played {
        let id = sample.id.to_string();
        let episode = id.rsplit_once('_').unwrap().0;
        let plain = expert
            .iter()
            .find(|e| e.id.to_string().rsplit_once('_').unwrap().0 == episode)
            .unwrap();
        assert_eq!(
            sample.response.as_ref().unwrap().actions,
            plain.response.as_ref().unwrap().actions,
            "{id}"
        );
    }
    // A model that plays takes no noise.
    let run = demos(
        &dir.path().join("both"),
        &["--executor", s(&model), "--noise", "0.5"],
    );
    assert!(!run.status.success());
}

fn walk(dir: &Path) -> Vec<std::path::PathBuf> {
    let mut files = Vec::new();
    for entry in std::fs::read_dir(dir).unwrap() {
        let path = entry.unwrap().path();
        if path.is_dir() {
            files.extend(walk(&path));
        } else {
            files.push(path);
        }
    }
    files
}
