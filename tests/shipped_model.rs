//! The shipped default model, `models/llarva-tiny`: its files are complete and small enough to
//! ship, and `llarva predict` and `llarva eval --sim` use it (with its default adapter, the
//! keyframe model, in keyframe control) when no model is named; its per-step `rlbench`
//! adapter stays beside it.
#![allow(clippy::unwrap_used)]

mod common;

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use common::text;

fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

fn shipped() -> PathBuf {
    repo().join("models/llarva-tiny")
}

/// `llarva` with no `$LLARVA_MODEL`, so the checkout's default model is the one used.
fn llarva_default(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_llarva"))
        .args(args)
        .env_remove("LLARVA_MODEL")
        .output()
        .unwrap()
}

fn folder_bytes(dir: &Path) -> u64 {
    std::fs::read_dir(dir)
        .unwrap()
        .map(|e| {
            let e = e.unwrap();
            let meta = e.metadata().unwrap();
            if meta.is_dir() {
                folder_bytes(&e.path())
            } else {
                meta.len()
            }
        })
        .sum()
}

#[test]
fn the_shipped_model_is_complete_and_under_50_mb() {
    let dir = shipped();
    for file in [
        "config.json",
        "model.safetensors",
        "tokenizer.json",
        "normalization.json",
        "llarva_prompt.json",
        "README.md",
        "default_adapter",
    ] {
        assert!(
            dir.join(file).is_file(),
            "models/llarva-tiny/{file} is missing"
        );
    }
    let default = std::fs::read_to_string(dir.join("default_adapter")).unwrap();
    assert_eq!(default.trim(), "keyframe");
    let keyframe = dir.join("adapters/keyframe");
    // An ensemble of two networks (release 9), height/ and height3/: both read the first frame
    // too and mid-air keyframes as heights along the camera's rays, and read out over a
    // window of radius 4; named by the manifest.
    for file in [
        "llarva_prompt.json",
        "keyframe_ensemble.json",
        "height/keyframe_config.json",
        "height/keyframe_model.safetensors",
        "height/keyframe_training.json",
        "height3/keyframe_config.json",
        "height3/keyframe_model.safetensors",
        "height3/keyframe_training.json",
    ] {
        assert!(
            keyframe.join(file).is_file(),
            "{}/{file}",
            keyframe.display()
        );
    }
    let manifest: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(keyframe.join("keyframe_ensemble.json")).unwrap(),
    )
    .unwrap();
    assert_eq!(
        manifest["members"],
        serde_json::json!(["height", "height3"])
    );
    for (member, seed) in [("height", 2), ("height3", 3)] {
        let read = |file: &str| -> serde_json::Value {
            serde_json::from_str(
                &std::fs::read_to_string(keyframe.join(member).join(file)).unwrap(),
            )
            .unwrap()
        };
        let config = read("keyframe_config.json");
        assert!(config["height_reading"].is_object(), "{member}: {config}");
        assert_eq!(config["readout_radius"], 4, "{member}");
        assert_eq!(config["first_frame"], true, "{member}");
        let training = read("keyframe_training.json");
        assert_eq!(training["seed"], seed, "{member}: {training}");
        assert_eq!(training["steps"], 5000, "{member}: {training}");
    }
    let rlbench = dir.join("adapters/rlbench");
    for file in [
        "adapter_config.json",
        "adapter_model.safetensors",
        "llarva_prompt.json",
    ] {
        assert!(rlbench.join(file).is_file(), "{}/{file}", rlbench.display());
    }
    let bytes = folder_bytes(&dir);
    assert!(bytes < 50 << 20, "models/llarva-tiny holds {bytes} bytes");
    // The weights are the trained ones the card describes, not a random initialisation.
    let training: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("training.json")).unwrap()).unwrap();
    assert_eq!(training["command"], "pretrain");
    assert!(training["steps"].as_u64().unwrap() >= 1000);
}

/// `llarva predict --json` on the sample frame with the default model and `extra` arguments:
/// the parsed answer.
fn predict_sample(extra: &[&str]) -> llarva_prompt::Response {
    let sample = repo().join("samples/open_drawer.png");
    let mut args = vec![
        "predict",
        sample.to_str().unwrap(),
        "--task",
        "open the top drawer",
        "--json",
    ];
    args.extend_from_slice(extra);
    let run = llarva_default(&args);
    assert!(run.status.success(), "{}", text(&run.stderr));
    let prediction: serde_json::Value = serde_json::from_slice(&run.stdout).unwrap();
    llarva_prompt::Response::parse(prediction["answer"].as_str().unwrap()).unwrap()
}

/// `llarva eval --sim` on one reach_target episode with the default model and `extra`
/// arguments: the JSON report.
fn eval_one_episode(extra: &[&str]) -> serde_json::Value {
    let dir = tempfile::tempdir().unwrap();
    let report = dir.path().join("report.json");
    let mut args = vec![
        "eval",
        "--sim",
        "--task",
        "reach_target",
        "--episodes",
        "1",
        "--seeds",
        "1",
        "--json",
        report.to_str().unwrap(),
    ];
    args.extend_from_slice(extra);
    let run = llarva_default(&args);
    assert!(run.status.success(), "{}", text(&run.stderr));
    serde_json::from_str(&std::fs::read_to_string(&report).unwrap()).unwrap()
}

#[test]
fn predict_and_eval_use_the_shipped_model_by_default() {
    let depth = repo().join("samples/open_drawer_depth.png");
    let response = predict_sample(&["--depth", depth.to_str().unwrap()]);
    assert_eq!(response.actions.len(), 1);
    assert_eq!(
        response.actions[0].len(),
        7,
        "a gripper pose and the gripper"
    );
    assert!(response.actions[0].iter().all(|v| v.is_finite()));

    let report = eval_one_episode(&[]);
    assert_eq!(report["policy"], "model");
    assert_eq!(report["control"], "end-effector keyframe");
    let adapter = report["adapter"].as_str().unwrap();
    assert!(adapter.ends_with("adapters/keyframe"), "{adapter}");
    let runs = report["runs"].as_array().unwrap();
    assert_eq!(runs.len(), 1);
    assert!(runs[0]["predictions"].as_u64().unwrap() >= 1);
    assert_eq!(runs[0]["parse_failures"], 0);
}

#[test]
fn the_per_step_adapter_still_runs_in_joint_velocity_control() {
    let history = repo().join("samples/open_drawer_history.json");
    let response = predict_sample(&[
        "--adapter",
        "rlbench",
        "--history-file",
        history.to_str().unwrap(),
    ]);
    assert_eq!(
        response.actions[0].len(),
        8,
        "7 joint velocities and the gripper"
    );
    let report = eval_one_episode(&["--adapter", "rlbench", "--max-steps", "3"]);
    assert_eq!(report["control"], "joint velocity");
    assert!(report["adapter"]
        .as_str()
        .unwrap()
        .ends_with("adapters/rlbench"));
    assert_eq!(report["runs"][0]["predictions"], 3);
}

/// Issue 42: `predict --keyframe 18446744073709551615` was read as the model's last keyframe.
#[test]
fn an_absurd_keyframe_count_is_refused_naming_the_flag() {
    let sample = repo().join("samples/open_drawer.png");
    let depth = repo().join("samples/open_drawer_depth.png");
    let run = llarva_default(&[
        "predict",
        sample.to_str().unwrap(),
        "--task",
        "open the top drawer",
        "--depth",
        depth.to_str().unwrap(),
        "--keyframe",
        &u64::MAX.to_string(),
    ]);
    common::assert_clear_error(&run, "--keyframe 18446744073709551615");
}
