//! End-to-end: `llarva eval --sim --policy model` with a tiny random model the test writes
//! itself: the report, zero parse failures (constrained decoding keeps even a random model's
//! answers valid), the episode media, the Markdown table, and clear errors.
#![allow(clippy::unwrap_used)]

mod common;

use common::{arg as s, assert_clear_error, llarva, text, write_micro_model};
use llarva_model::LoraConfig;

#[test]
fn a_model_policy_is_evaluated_with_media_and_a_markdown_table() {
    let dir = tempfile::tempdir().unwrap();
    let model = dir.path().join("model");
    write_micro_model(&model, 32, 1);
    let json = dir.path().join("out.json");
    let markdown = dir.path().join("table.md");
    let media = dir.path().join("media");
    let run = llarva(&[
        "eval",
        "--sim",
        "--policy",
        "model",
        "--model",
        s(&model),
        "--task",
        "reach_target",
        "--episodes",
        "2",
        "--seeds",
        "1",
        "--max-steps",
        "5",
        "--json",
        s(&json),
        "--report",
        s(&markdown),
        "--save-episodes",
        s(&media),
    ]);
    assert!(run.status.success(), "{}", text(&run.stderr));
    let table = text(&run.stdout);
    assert!(table.contains("reach_target"), "{table}");
    assert!(table.contains("parse fails"), "{table}");

    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    assert_eq!(report["policy"], "model");
    assert_eq!(report["max_steps"], 5);
    let runs = report["runs"].as_array().unwrap();
    assert_eq!(runs.len(), 2);
    for run in runs {
        assert_eq!(run["steps"], 5, "{run}");
        assert_eq!(run["parse_failures"], 0, "{run}");
        // n = 1 (the default prompt spec): one prediction per step.
        assert_eq!(run["predictions"], 5, "{run}");
    }
    let row = &report["summary"][0];
    assert_eq!(row["parse_failures"], 0);
    assert_eq!(row["predictions"], 10);
    assert!(
        row["policy_ms_per_step_p50"].as_f64().unwrap() > 0.0,
        "{row}"
    );

    let md = std::fs::read_to_string(&markdown).unwrap();
    assert!(
        md.contains("```sh\nllarva eval --sim --policy model"),
        "{md}"
    );
    assert!(md.contains("| reach_target |"), "{md}");
    assert!(md.contains("| 0/10 |"), "{md}");

    for e in 0..2 {
        let gif = media.join(format!("reach_target/seed0_ep{e}.gif"));
        let file = std::io::BufReader::new(std::fs::File::open(&gif).unwrap());
        let decoder = image::codecs::gif::GifDecoder::new(file).unwrap();
        let frames = image::AnimationDecoder::into_frames(decoder)
            .collect_frames()
            .unwrap();
        // The first observation and one per step, each upscaled 2x from 128x128.
        assert_eq!(frames.len(), 6);
        assert_eq!(frames[0].buffer().dimensions(), (256, 256));
        let png = image::open(media.join(format!("reach_target/seed0_ep{e}_trace.png"))).unwrap();
        assert_eq!((png.width(), png.height()), (512, 512));
    }
}

#[test]
fn unusable_answers_are_counted_and_held_not_fatal() {
    let dir = tempfile::tempdir().unwrap();
    let model = dir.path().join("model");
    write_micro_model(&model, 32, 2);
    // The model was trained (so says its prompt spec) on joint velocity only.
    std::fs::write(
        model.join("llarva_prompt.json"),
        r#"{"history": 5, "steps": 1, "trace": false, "controls": {"joint velocity": 10}}"#,
    )
    .unwrap();
    // Delta end-effector actions have 7 values; this model writes 8 (7 joints and the
    // gripper), so every answer has the wrong shape.
    let run = llarva(&[
        "eval",
        "--sim",
        "--policy",
        "model",
        "--model",
        s(&model),
        "--control",
        "delta end-effector",
        "--task",
        "reach_target",
        "--episodes",
        "1",
        "--seeds",
        "1",
        "--max-steps",
        "3",
        "--json",
    ]);
    assert!(run.status.success(), "{}", text(&run.stderr));
    let stderr = text(&run.stderr);
    assert_eq!(
        stderr.matches("trained on joint velocity control").count(),
        1,
        "{stderr}"
    );
    assert_eq!(stderr.matches("unusable answer").count(), 3, "{stderr}");
    let report: serde_json::Value = serde_json::from_slice(&run.stdout).unwrap();
    assert_eq!(report["runs"][0]["steps"], 3);
    assert_eq!(report["summary"][0]["predictions"], 3);
    assert_eq!(report["summary"][0]["parse_failures"], 3);
}

#[test]
fn a_chunked_adapter_predicts_once_per_n_steps() {
    let dir = tempfile::tempdir().unwrap();
    let model = dir.path().join("model");
    let adapter = dir.path().join("adapter");
    write_micro_model(&model, 32, 4)
        .with_new_adapter(LoraConfig::new(4, 8.0), 5)
        .unwrap()
        .save_adapter(&adapter)
        .unwrap();
    // The adapter's prompt spec wins over the model's (which has none: h = 5, n = 1).
    std::fs::write(
        adapter.join("llarva_prompt.json"),
        r#"{"history": 3, "steps": 2, "trace": false}"#,
    )
    .unwrap();
    let run = llarva(&[
        "eval",
        "--sim",
        "--policy",
        "model",
        "--model",
        s(&model),
        "--adapter",
        s(&adapter),
        "--task",
        "reach_target",
        "--episodes",
        "1",
        "--seeds",
        "1",
        "--max-steps",
        "4",
        "--json",
    ]);
    assert!(run.status.success(), "{}", text(&run.stderr));
    let report: serde_json::Value = serde_json::from_slice(&run.stdout).unwrap();
    assert_eq!(report["adapter"], s(&adapter));
    assert_eq!(report["runs"][0]["steps"], 4);
    assert_eq!(report["runs"][0]["predictions"], 2);
    assert_eq!(report["runs"][0]["parse_failures"], 0);
}

#[test]
fn model_shards_merge_with_their_counts() {
    let dir = tempfile::tempdir().unwrap();
    let model = dir.path().join("model");
    write_micro_model(&model, 32, 3);
    let mut shards = Vec::new();
    for i in 0..2 {
        let shard = dir.path().join(format!("shard{i}.json"));
        let run = llarva(&[
            "eval",
            "--sim",
            "--policy",
            "model",
            "--model",
            s(&model),
            "--task",
            "reach_target",
            "--episodes",
            "2",
            "--seeds",
            "1",
            "--max-steps",
            "2",
            "--shard",
            &format!("{i}/2"),
            "--json",
            s(&shard),
        ]);
        assert!(run.status.success(), "{}", text(&run.stderr));
        shards.push(shard);
    }
    let merged = llarva(&["report", "merge", s(&shards[0]), s(&shards[1]), "--json"]);
    assert!(merged.status.success(), "{}", text(&merged.stderr));
    let merged: serde_json::Value = serde_json::from_slice(&merged.stdout).unwrap();
    assert_eq!(merged["runs"].as_array().unwrap().len(), 2);
    assert_eq!(merged["summary"][0]["predictions"], 4);
    assert_eq!(merged["summary"][0]["parse_failures"], 0);

    // Parallel workers play the same episodes: the same outcomes, in the same order.
    let outcomes = |report: &serde_json::Value| -> Vec<(u64, u64, bool, u64)> {
        report["runs"]
            .as_array()
            .unwrap()
            .iter()
            .map(|r| {
                (
                    r["seed_index"].as_u64().unwrap(),
                    r["episode"].as_u64().unwrap(),
                    r["success"].as_bool().unwrap(),
                    r["steps"].as_u64().unwrap(),
                )
            })
            .collect()
    };
    let parallel = llarva(&[
        "eval",
        "--sim",
        "--policy",
        "model",
        "--model",
        s(&model),
        "--task",
        "reach_target",
        "--episodes",
        "2",
        "--seeds",
        "1",
        "--max-steps",
        "2",
        "--jobs",
        "2",
        "--json",
    ]);
    assert!(parallel.status.success(), "{}", text(&parallel.stderr));
    let parallel: serde_json::Value = serde_json::from_slice(&parallel.stdout).unwrap();
    assert_eq!(outcomes(&parallel), outcomes(&merged));
    assert_eq!(parallel["summary"][0]["predictions"], 4);
}

#[test]
fn scripted_policies_save_media_too() {
    let dir = tempfile::tempdir().unwrap();
    let media = dir.path().join("media");
    let run = llarva(&[
        "eval",
        "--sim",
        "--policy",
        "expert",
        "--task",
        "reach_target",
        "--episodes",
        "1",
        "--seeds",
        "1",
        "--max-steps",
        "8",
        "--json",
        "--save-episodes",
        s(&media),
    ]);
    assert!(run.status.success(), "{}", text(&run.stderr));
    let report: serde_json::Value = serde_json::from_slice(&run.stdout).unwrap();
    assert_eq!(report["runs"][0]["steps"], 8);
    assert_eq!(report["runs"][0]["predictions"], 0);
    assert!(media.join("reach_target/seed0_ep0.gif").is_file());
    image::open(media.join("reach_target/seed0_ep0_trace.png")).unwrap();
}

#[test]
fn model_policy_errors_are_clear() {
    let dir = tempfile::tempdir().unwrap();
    let base = ["eval", "--sim", "--task", "reach_target", "--episodes", "1"];
    let with = |extra: &[&str]| {
        let mut args = base.to_vec();
        args.extend_from_slice(extra);
        llarva(&args)
    };
    // Without --model, $LLARVA_MODEL names the default model.
    let missing_default = dir.path().join("no-such-default");
    let mut args = base.to_vec();
    args.extend_from_slice(&["--policy", "model"]);
    assert_clear_error(
        &common::llarva_env(&args, &[("LLARVA_MODEL", &missing_default)]),
        "no-such-default",
    );
    let missing = dir.path().join("no-such-model");
    assert_clear_error(
        &with(&["--policy", "model", "--model", s(&missing)]),
        "no-such-model",
    );
    // A folder that exists but holds no model names the file it lacks.
    let empty = dir.path().join("empty-model");
    std::fs::create_dir(&empty).unwrap();
    assert_clear_error(
        &with(&["--policy", "model", "--model", s(&empty)]),
        "empty-model",
    );
    assert_clear_error(
        &with(&["--policy", "expert", "--model", s(&empty)]),
        "--policy model",
    );
    assert_clear_error(&with(&["--max-steps", "0"]), "--max-steps");
}
