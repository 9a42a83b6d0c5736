//! Helpers shared by the end-to-end tests: run the `llarva` binary, read its output.
#![allow(dead_code, clippy::unwrap_used)]

use std::path::Path;
use std::process::{Command, Output};

use llarva_model::{Llarva, LlarvaConfig, Tokenizer};

/// A random `llarva-micro` model (decoder width `width`, 2 layers; a 1-layer ViT on 32x32)
/// saved in `dir`.
pub fn write_micro_model(dir: &Path, width: usize, seed: u64) -> Llarva {
    let tokenizer = Tokenizer::grammar().unwrap();
    let mut c = LlarvaConfig::llarva_micro(tokenizer.vocab_size());
    c.text_config.hidden_size = width;
    c.text_config.intermediate_size = 2 * width;
    let model = Llarva::random(c, tokenizer, seed, false, &candle_core::Device::Cpu).unwrap();
    model.save(dir).unwrap();
    model
}

/// Asserts that `run` failed with one clear error containing `needle`, and no panic.
pub fn assert_clear_error(run: &Output, needle: &str) {
    assert_ne!(run.status.code(), Some(0));
    let stderr = text(&run.stderr);
    eprint!("{stderr}");
    assert!(stderr.starts_with("error: "), "{stderr}");
    assert!(stderr.contains(needle), "expected {needle:?} in {stderr}");
    assert!(!stderr.contains("panicked"), "{stderr}");
}

/// Runs `llarva` with `args` and waits for it.
pub fn llarva(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_llarva"))
        .args(args)
        .output()
        .expect("the llarva binary runs")
}

/// Runs `llarva` with `args` and the environment variables `envs` set.
pub fn llarva_env(args: &[&str], envs: &[(&str, &Path)]) -> Output {
    let mut command = Command::new(env!("CARGO_BIN_EXE_llarva"));
    command.args(args);
    for (key, value) in envs {
        command.env(key, value);
    }
    command.output().expect("the llarva binary runs")
}

/// Bytes as text, lossily.
pub fn text(bytes: &[u8]) -> String {
    String::from_utf8_lossy(bytes).into_owned()
}

/// A path as a command-line argument.
pub fn arg(path: &Path) -> &str {
    path.to_str().unwrap()
}

/// Runs `llarva` with `args`, asserts that it succeeded, and returns its standard output.
pub fn ok(args: &[&str]) -> String {
    let run = llarva(args);
    assert!(
        run.status.success(),
        "llarva {}\n{}",
        args.join(" "),
        text(&run.stderr)
    );
    text(&run.stdout)
}

/// Reads a JSON file.
pub fn json(path: &Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap()
}

/// The `loss` of every line of a JSON Lines training log.
pub fn losses(log: &Path) -> Vec<f64> {
    std::fs::read_to_string(log)
        .unwrap()
        .lines()
        .map(|l| {
            serde_json::from_str::<serde_json::Value>(l).unwrap()["loss"]
                .as_f64()
                .unwrap()
        })
        .collect()
}
