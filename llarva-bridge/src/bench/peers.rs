//! The PyTorch peers of `llarva bench --train`: finding a peer script, running it with a
//! Python, and reading its figures from what it prints. Nothing here needs torch itself; a
//! peer is any program that prints the lines [`PeerFormat`] describes.
use std::path::{Path, PathBuf};
use std::process::Command;

use anyhow::{anyhow, bail, Context};
use serde::{Deserialize, Serialize};

/// The peer of the keyframe U-Net's training step.
pub const KEYFRAME_PEER: &str = "torch_keyframe_train.py";
/// The peer of llarva-tiny's training step, whole model and decoder alone.
pub const LLARVA_PEER: &str = "torch_llarva_train.py";
/// The peer of the LLARVA keyframe model that points (llarva-tiny-conv).
pub const CONV_PEER: &str = "torch_llarva_conv_train.py";

/// The repository this library was built from (where `models/` and `scripts/` are).
pub fn repository() -> PathBuf {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    std::fs::canonicalize(&root).unwrap_or(root)
}

/// `path` without `..` and `.` where it exists (as given otherwise), for messages.
fn tidy(path: PathBuf) -> PathBuf {
    std::fs::canonicalize(&path).unwrap_or(path)
}

/// Where the peers are looked for when no folder is given: the shared peers beside the
/// repository (`../shared/bench`), then the repository's own (`scripts/bench`).
pub fn default_peer_dirs() -> Vec<PathBuf> {
    let root = repository();
    vec![
        tidy(root.join("../shared/bench")),
        root.join("scripts/bench"),
    ]
}

/// The first of `dirs` that holds `script`, or an error naming every folder looked in.
///
/// # Errors
/// When no folder holds it.
pub fn find_peer(script: &str, dirs: &[PathBuf]) -> anyhow::Result<PathBuf> {
    dirs.iter()
        .map(|d| d.join(script))
        .find(|p| p.is_file())
        .ok_or_else(|| {
            let looked: Vec<String> = dirs.iter().map(|d| d.display().to_string()).collect();
            anyhow!(
                "the PyTorch peer {script} is missing: it is in none of {} (give the folder \
                 that holds it with --peers)",
                looked.join(", ")
            )
        })
}

/// Checks that `python` runs and imports torch; returns what it says of itself ("torch
/// 2.x, N threads").
///
/// # Errors
/// When `python` cannot be run or has no torch.
pub fn check_python(python: &Path) -> anyhow::Result<String> {
    let out = Command::new(python)
        .args([
            "-c",
            "import torch; print(f'torch {torch.__version__}, {torch.get_num_threads()} threads')",
        ])
        .output()
        .with_context(|| format!("cannot run the Python {} (--torch)", python.display()))?;
    if !out.status.success() {
        bail!(
            "{} cannot import torch ({}): {}; a PyTorch peer needs `pip install torch` in that \
             Python's environment",
            python.display(),
            out.status,
            tail(&String::from_utf8_lossy(&out.stderr))
        );
    }
    Ok(String::from_utf8_lossy(&out.stdout).trim().to_string())
}

/// Runs `python script args...` and returns what it printed on stdout.
///
/// # Errors
/// When it cannot be run or fails, naming the script with the end of what it printed.
pub fn run_peer(python: &Path, script: &Path, args: &[String]) -> anyhow::Result<String> {
    let out = Command::new(python)
        .arg(script)
        .args(args)
        .output()
        .with_context(|| format!("cannot run {} {}", python.display(), script.display()))?;
    let stdout = String::from_utf8_lossy(&out.stdout).into_owned();
    if !out.status.success() {
        bail!(
            "{} {} failed ({}): {}{}",
            python.display(),
            script.display(),
            out.status,
            tail(&stdout),
            tail(&String::from_utf8_lossy(&out.stderr))
        );
    }
    Ok(stdout)
}

/// The last lines of `text` (at most 1 000 characters), trimmed, for an error message.
fn tail(text: &str) -> String {
    let text = text.trim();
    let start = text.char_indices().rev().nth(999).map_or(0, |(i, _)| i);
    text[start..].to_string()
}

/// How a peer prints one figure.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PeerFormat<'a> {
    /// `torch_llarva_train.py`'s form: a line starting with this label, then
    /// `N parameters, ..., median M ms/step (X samples/s), ...`.
    Labelled(&'a str),
    /// `torch_keyframe_train.py`'s form: `parameters: N (...)`, and `... M ms median ...`
    /// on the line of the timed window; samples/s is this batch over the median step.
    KeyframeMedian {
        /// Examples per step.
        batch: usize,
    },
}

/// One figure read from a peer's output.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PeerReading {
    /// Examples per second at the median step.
    pub samples_per_s: f64,
    /// The median step, in ms.
    pub step_ms: f64,
    /// The peer's trainable parameters, where it prints them.
    pub parameters: Option<usize>,
    /// The line the figure was read from.
    pub line: String,
}

/// The number just before the first `marker` in `line` (its last word, without brackets
/// and commas).
fn number_before(line: &str, marker: &str) -> Option<f64> {
    let before = &line[..line.find(marker)?];
    before
        .split_whitespace()
        .last()?
        .trim_matches(|c| c == '(' || c == ',')
        .parse()
        .ok()
        .filter(|v: &f64| v.is_finite())
}

/// Reads the figure `format` describes from `stdout`, what `script` printed.
///
/// # Errors
/// When the lines are not there or hold no number, naming the script and what it printed.
pub fn read_figure(script: &Path, stdout: &str, format: PeerFormat) -> anyhow::Result<PeerReading> {
    let unreadable = |what: &str| {
        anyhow!(
            "{} printed no {what}; it printed: {}",
            script.display(),
            if stdout.trim().is_empty() {
                "nothing".to_string()
            } else {
                tail(stdout)
            }
        )
    };
    match format {
        PeerFormat::Labelled(label) => {
            let line = stdout
                .lines()
                .find(|l| l.trim_start().starts_with(label))
                .ok_or_else(|| unreadable(&format!("line starting {label:?}")))?;
            let step_ms = number_before(line, "ms/step")
                .ok_or_else(|| unreadable(&format!("\"M ms/step\" on its {label:?} line")))?;
            let samples_per_s = number_before(line, "samples/s)")
                .ok_or_else(|| unreadable(&format!("\"(X samples/s)\" on its {label:?} line")))?;
            Ok(PeerReading {
                samples_per_s,
                step_ms,
                parameters: number_before(line, "parameters").map(|v| v as usize),
                line: line.trim().to_string(),
            })
        }
        PeerFormat::KeyframeMedian { batch } => {
            let line = stdout
                .lines()
                .find(|l| l.contains("ms median"))
                .ok_or_else(|| unreadable("\"M ms median\" line"))?;
            let step_ms = number_before(line, "ms median")
                .filter(|&ms| ms > 0.0)
                .ok_or_else(|| unreadable("number before \"ms median\""))?;
            let parameters = stdout
                .lines()
                .find_map(|l| l.trim().strip_prefix("parameters:"))
                .and_then(|rest| rest.split_whitespace().next()?.parse().ok());
            Ok(PeerReading {
                samples_per_s: batch as f64 / (step_ms * 1e-3),
                step_ms,
                parameters,
                line: line.trim().to_string(),
            })
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const LLARVA: &str = "torch 2.16.0, 2 threads, OMP_WAIT_POLICY=PASSIVE\n\
        whole model: 5716736 parameters, 40 steps in 30.2 s, median 510 ms/step (15.69 samples/s), mean 520 ms (15.38 samples/s), loss 7.1\n\
        decoder alone: 3661568 parameters, 50 steps in 30.0 s, median 386 ms/step (20.73 samples/s), mean 390 ms (20.5 samples/s), loss 7.2\n";

    const KEYFRAME: &str =
        "torch 2.16.0, 2 threads\nparameters: 338650 (matches llarva's 338650)\n\
        191 steps in 30.0 s: 6.366 steps/s, 157 ms/step mean, 160 ms median (loss 3.1)\n\
        101.86 keyframe training samples/s (batch 16, 338650 parameters)\n";

    #[test]
    fn the_shared_peers_figures_are_read() -> anyhow::Result<()> {
        let script = Path::new("peer.py");
        let whole = read_figure(script, LLARVA, PeerFormat::Labelled("whole model:"))?;
        assert_eq!(
            (whole.samples_per_s, whole.step_ms, whole.parameters),
            (15.69, 510.0, Some(5716736))
        );
        let decoder = read_figure(script, LLARVA, PeerFormat::Labelled("decoder alone:"))?;
        assert_eq!(decoder.samples_per_s, 20.73);
        let keyframe = read_figure(script, KEYFRAME, PeerFormat::KeyframeMedian { batch: 16 })?;
        assert_eq!(keyframe.step_ms, 160.0);
        assert_eq!(keyframe.samples_per_s, 100.0);
        assert_eq!(keyframe.parameters, Some(338650));
        Ok(())
    }

    #[test]
    fn output_without_the_figure_is_an_error_naming_the_script_and_what_it_printed() {
        let script = Path::new("/peers/torch_x.py");
        let err = read_figure(script, "hello\n", PeerFormat::Labelled("whole model:"))
            .unwrap_err()
            .to_string();
        assert!(err.contains("torch_x.py") && err.contains("hello"), "{err}");
        let err = read_figure(script, "", PeerFormat::KeyframeMedian { batch: 16 })
            .unwrap_err()
            .to_string();
        assert!(err.contains("printed: nothing"), "{err}");
        let err = read_figure(
            script,
            "whole model: many parameters, median fast ms/step (x samples/s)",
            PeerFormat::Labelled("whole model:"),
        )
        .unwrap_err()
        .to_string();
        assert!(err.contains("ms/step"), "{err}");
    }

    #[test]
    fn a_missing_script_names_the_folders_and_a_missing_python_is_an_error() {
        let dir = tempfile::tempdir().unwrap();
        let err = find_peer(CONV_PEER, &[dir.path().to_path_buf()])
            .unwrap_err()
            .to_string();
        assert!(err.contains(CONV_PEER) && err.contains("--peers"), "{err}");
        std::fs::write(dir.path().join(CONV_PEER), "").unwrap();
        assert_eq!(
            find_peer(
                CONV_PEER,
                &[PathBuf::from("/nowhere"), dir.path().to_path_buf()]
            )
            .unwrap(),
            dir.path().join(CONV_PEER)
        );
        let err = check_python(Path::new("/nowhere/python3")).unwrap_err();
        assert!(format!("{err:#}").contains("/nowhere/python3"), "{err:#}");
    }

    #[test]
    fn a_failing_peer_names_itself_and_what_it_printed() {
        let dir = tempfile::tempdir().unwrap();
        let script = dir.path().join("peer.sh");
        std::fs::write(&script, "echo partial; echo broken >&2; exit 3\n").unwrap();
        let err = run_peer(Path::new("/bin/sh"), &script, &[])
            .unwrap_err()
            .to_string();
        assert!(err.contains("peer.sh") && err.contains("broken"), "{err}");
        std::fs::write(&script, "echo \"got $1 $2\"\n").unwrap();
        let out = run_peer(Path::new("/bin/sh"), &script, &["--a".into(), "1".into()]).unwrap();
        assert_eq!(out.trim(), "got --a 1");
    }
}
