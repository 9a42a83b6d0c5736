//! Helpers shared by the end-to-end tests: run the `llarva` binary, read its output.
#![allow(dead_code, clippy::unwrap_used)]

use std::path::Path;
use std::process::{Command, Output};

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
