//! Issue 42: every file a command reads is opened only when it is a regular file, and read
//! under a cap: a FIFO as a `data check` or `pretrain --data` input, a `report merge` input or a
//! `--history-file` is refused at once (it would block the open), as is a history file past its
//! 16 MiB cap (a file of millions of states would be tokenized); and a `--resume` that finds no
//! checkpoint does not begin a run of an architecture nobody named.
#![allow(clippy::unwrap_used)]

mod common;

use std::path::Path;
use std::process::{Command, Output, Stdio};
use std::time::{Duration, Instant};

use common::{arg as s, assert_clear_error, write_micro_model};

fn mkfifo(path: &Path) {
    let status = Command::new("mkfifo").arg(path).status().unwrap();
    assert!(status.success(), "mkfifo {}", path.display());
}

/// Runs `llarva args`, killed after 10 s: a command that blocks on a FIFO fails the test
/// instead of hanging it.
fn llarva_bounded(args: &[&str]) -> Output {
    let mut child = Command::new(env!("CARGO_BIN_EXE_llarva"))
        .args(args)
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let started = Instant::now();
    while child.try_wait().unwrap().is_none() {
        if started.elapsed() > Duration::from_secs(10) {
            child.kill().unwrap();
            panic!("llarva {args:?} still ran after 10 s (blocked on a FIFO?)");
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    child.wait_with_output().unwrap()
}

#[test]
fn a_fifo_given_as_an_input_file_is_refused_without_blocking() {
    let dir = tempfile::tempdir().unwrap();
    let fifo = dir.path().join("input.json");
    mkfifo(&fifo);
    let out = dir.path().join("out");
    for args in [
        vec!["data", "check", s(&fifo)],
        vec!["report", "merge", s(&fifo), s(&fifo)],
        vec![
            "pretrain",
            "--config",
            "micro",
            "--data",
            s(&fifo),
            "--out",
            s(&out),
            "--max-steps",
            "1",
        ],
    ] {
        let run = llarva_bounded(&args);
        assert_clear_error(&run, "not a regular file");
        assert_clear_error(&run, "input.json");
    }
    assert!(!out.join("model.safetensors").exists());
}

#[test]
fn a_history_file_that_is_a_fifo_or_past_its_cap_is_refused_before_it_is_read() {
    let dir = tempfile::tempdir().unwrap();
    let model = dir.path().join("model");
    write_micro_model(&model, 32, 5);
    llarva_model::PromptSpec::default().write(&model).unwrap();
    let image = dir.path().join("frame.png");
    image::RgbImage::new(32, 32).save(&image).unwrap();
    let predict = |file: &Path| {
        llarva_bounded(&[
            "predict",
            s(&image),
            "--task",
            "x",
            "--model",
            s(&model),
            "--history-file",
            s(file),
        ])
    };
    let fifo = dir.path().join("history-fifo.json");
    mkfifo(&fifo);
    let run = predict(&fifo);
    assert_clear_error(&run, "history-fifo.json");
    assert_clear_error(&run, "not a regular file");

    // 2 million states of 7 numbers: about 74 MB, over the 16 MiB cap; refused by its size,
    // before a byte is parsed or tokenized.
    let big = dir.path().join("history-big.json");
    let state = "[0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7]";
    let mut text_out = String::with_capacity(75_000_000);
    text_out.push('[');
    for i in 0..2_000_000 {
        if i > 0 {
            text_out.push_str(", ");
        }
        text_out.push_str(state);
    }
    text_out.push(']');
    std::fs::write(&big, &text_out).unwrap();
    let started = Instant::now();
    let run = predict(&big);
    assert_clear_error(&run, "history-big.json");
    assert_clear_error(&run, "more than the 16777216 bytes");
    assert!(started.elapsed() < Duration::from_secs(10));
}

#[test]
fn a_resume_that_finds_no_checkpoint_needs_the_config_named() {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("records.json");
    std::fs::write(&data, "[]").unwrap();
    let out = dir.path().join("run");
    let run = llarva_bounded(&[
        "pretrain",
        "--data",
        s(&data),
        "--out",
        s(&out),
        "--resume",
        "--max-steps",
        "1",
    ]);
    assert_clear_error(&run, "--resume found no checkpoint");
    assert_clear_error(&run, "--config");
    assert!(!out.join("model.safetensors").exists());
}
