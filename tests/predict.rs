//! End-to-end: `llarva predict` on a sample image with a small random model the test writes
//! itself, and every bad input as one clear error with a non-zero exit and no panic.
#![allow(clippy::unwrap_used)]

mod common;

use std::path::{Path, PathBuf};

use common::{arg as s, assert_clear_error, llarva, text, write_micro_model};
use llarva_model::LoraConfig;

fn sample_png(dir: &Path) -> PathBuf {
    let path = dir.join("frame.png");
    let image = image::RgbaImage::from_fn(96, 64, |x, y| {
        image::Rgba([(x * 2) as u8, (y * 3) as u8, 120, 255])
    });
    image.save(&path).unwrap();
    path
}

#[test]
fn predict_prints_a_parsed_answer_and_an_overlay() {
    let dir = tempfile::tempdir().unwrap();
    let model = dir.path().join("model");
    write_micro_model(&model, 32, 1);
    let image = sample_png(dir.path());
    let overlay = dir.path().join("overlay.png");
    let run = llarva(&[
        "predict",
        s(&image),
        "--task",
        "open the top drawer",
        "--model",
        s(&model),
        "--overlay",
        s(&overlay),
        "--json",
    ]);
    assert!(run.status.success(), "{}", text(&run.stderr));
    let prediction: serde_json::Value = serde_json::from_slice(&run.stdout).unwrap();
    // A random model, but constrained decoding makes the answer well formed.
    let answer = prediction["answer"].as_str().unwrap();
    let response = llarva_prompt::Response::parse(answer).unwrap();
    assert_eq!(response.actions.len(), 1);
    assert_eq!(response.actions[0].len(), 8);
    let trace = prediction["trace"].as_array().unwrap();
    assert!(!trace.is_empty());
    for point in trace {
        let (x, y) = (point[0].as_i64().unwrap(), point[1].as_i64().unwrap());
        assert!((0..96).contains(&x) && (0..64).contains(&y), "{point}");
    }
    let drawn = image::open(&overlay).unwrap();
    assert!(drawn.width() >= 96);

    // Without --json: the answer text first, then the parsed actions.
    let run = llarva(&[
        "predict",
        s(&image),
        "--task",
        "open the top drawer",
        "--model",
        s(&model),
        "--no-trace",
        "--steps",
        "2",
        "--history",
        "[[0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7]]",
    ]);
    assert!(run.status.success(), "{}", text(&run.stderr));
    let out = text(&run.stdout);
    let first = out.lines().next().unwrap();
    assert!(first.starts_with("The next action step: [["), "{out}");
    assert!(out.contains("action 1: "), "{out}");
}

#[test]
fn bad_inputs_are_clear_errors() {
    let dir = tempfile::tempdir().unwrap();
    let model = dir.path().join("model");
    write_micro_model(&model, 32, 2);
    let good = sample_png(dir.path());
    let predict = |image: &Path, extra: &[&str]| {
        let mut args = vec!["predict", s(image), "--task", "x", "--model", s(&model)];
        args.extend_from_slice(extra);
        llarva(&args)
    };

    let empty = dir.path().join("empty.png");
    std::fs::write(&empty, b"").unwrap();
    assert_clear_error(&predict(&empty, &[]), "empty file");

    let notes = dir.path().join("notes.png");
    std::fs::write(&notes, "hello, not a picture").unwrap();
    assert_clear_error(&predict(&notes, &[]), "not a PNG or JPEG");

    let bytes = std::fs::read(&good).unwrap();
    let truncated = dir.path().join("truncated.png");
    std::fs::write(&truncated, &bytes[..bytes.len() / 2]).unwrap();
    assert_clear_error(&predict(&truncated, &[]), "truncated.png");

    // A PNG whose header (with a valid CRC) claims 60000x60000.
    let mut huge_bytes = bytes.clone();
    huge_bytes[16..20].copy_from_slice(&60000u32.to_be_bytes());
    huge_bytes[20..24].copy_from_slice(&60000u32.to_be_bytes());
    let crc = crc32fast::hash(&huge_bytes[12..29]);
    huge_bytes[29..33].copy_from_slice(&crc.to_be_bytes());
    let huge = dir.path().join("huge.png");
    std::fs::write(&huge, &huge_bytes).unwrap();
    assert_clear_error(&predict(&huge, &[]), "60000x60000");

    assert_clear_error(
        &predict(&good, &["--history", "[[0.1, 0.2], [0.3]]"]),
        "--history",
    );
    assert_clear_error(&predict(&good, &["--history", "[1, 2, 3]"]), "--history");

    // A cause the message already quotes is not printed again: one line, once.
    let broken = dir.path().join("broken-model");
    std::fs::create_dir_all(&broken).unwrap();
    std::fs::write(broken.join("config.json"), "{").unwrap();
    let run = llarva(&["predict", s(&good), "--task", "x", "--model", s(&broken)]);
    assert_clear_error(&run, "invalid JSON");
    let stderr = text(&run.stderr);
    assert_eq!(stderr.lines().count(), 1, "{stderr}");

    let missing = dir.path().join("no-such-model");
    let run = llarva(&["predict", s(&good), "--task", "x", "--model", s(&missing)]);
    assert_clear_error(&run, "no-such-model");

    // An adapter trained on a base of another width.
    let other = dir.path().join("other");
    let other_model = write_micro_model(&other, 48, 3);
    let adapter = dir.path().join("adapter");
    other_model
        .with_new_adapter(LoraConfig::new(4, 8.0), 4)
        .unwrap()
        .save_adapter(&adapter)
        .unwrap();
    assert_clear_error(&predict(&good, &["--adapter", s(&adapter)]), "adapter");
}

/// Issue 42: `predict` accepted an empty or 2-state history where the model was trained on
/// h = 5, values of 1e308, and tokenized whatever it was given.
#[test]
fn a_history_of_another_length_than_h_or_with_absurd_values_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    let model = dir.path().join("model");
    write_micro_model(&model, 32, 5);
    llarva_model::PromptSpec::default().write(&model).unwrap();
    let image = sample_png(dir.path());
    let predict = |history: &str| {
        let args = ["predict", s(&image), "--task", "x", "--model", s(&model)];
        llarva(&[&args[..], &["--history", history]].concat())
    };
    let state = "[0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7]";
    let five = format!("[{}]", [state; 5].join(", "));
    let run = predict(&five);
    assert!(run.status.success(), "{}", text(&run.stderr));
    for (history, needle) in [
        ("[]".to_string(), "--history holds 0 states"),
        (format!("[{state}, {state}]"), "--history holds 2 states"),
        (five.replace("0.3", "1e308"), "holds 100000000000000000000"),
        (five.replace("0.3", "-2e6"), "state 0 holds -2000000"),
    ] {
        let run = predict(&history);
        assert_clear_error(&run, needle);
    }
    // The same from a file, which names the file.
    let file = dir.path().join("history.json");
    std::fs::write(&file, format!("[{state}]")).unwrap();
    let args = ["predict", s(&image), "--task", "x", "--model", s(&model)];
    let run = llarva(&[&args[..], &["--history-file", s(&file)]].concat());
    assert_clear_error(
        &run,
        "history.json holds 1 states; the model was trained on the previous h = 5",
    );
}
