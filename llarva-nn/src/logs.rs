//! What a training run leaves in its output folder besides the weights: the JSON Lines logs
//! (`train_log.jsonl`, one line per step, and `val_log.jsonl`, one per validation), and
//! `run_data.json` beside each checkpoint, which records the data so that a resume on other
//! data is refused.
//!
//! Drawing the loss curve from these logs is the caller's business (the `llarva` binary
//! draws a PNG).

use std::collections::BTreeMap;
use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::error::{NnError, Result};

/// The per-step log in a run's output folder (written by the [`Trainer`](crate::Trainer)).
pub const TRAIN_LOG: &str = "train_log.jsonl";
/// The validation log in a run's output folder.
pub const VAL_LOG: &str = "val_log.jsonl";

/// One line of `val_log.jsonl` (and the fields of a `train_log.jsonl` line that a curve needs).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct LogPoint {
    /// The step: steps done in `val_log.jsonl`, the 0-based step in `train_log.jsonl`.
    pub step: usize,
    /// The loss.
    pub loss: f32,
}

/// Appends `value` as one JSON line to `path`, creating the file. The line and its newline
/// go out in one write, so a kill leaves the line whole or, at worst, a last line without its
/// end, which [`read_points`] skips and [`repair_log`] cuts.
///
/// # Errors
/// [`NnError::Io`] naming the file.
pub fn append_json_line<T: Serialize>(path: &Path, value: &T) -> Result<()> {
    use std::io::Write;
    let mut line = serde_json::to_vec(value).map_err(|source| NnError::Json {
        path: path.to_path_buf(),
        source,
    })?;
    line.push(b'\n');
    let mut file = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(path)
        .map_err(|e| NnError::io(path, e))?;
    file.write_all(&line).map_err(|e| NnError::io(path, e))
}

/// Cuts a torn last line (one without its newline, left by a kill) off a JSON Lines log, so
/// that the next line appended starts a line of its own. Returns whether it cut anything; a
/// missing file is left alone.
///
/// # Errors
/// [`NnError::Io`] naming the file.
pub fn repair_log(path: &Path) -> Result<bool> {
    let bytes = match std::fs::read(path) {
        Ok(bytes) => bytes,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(false),
        Err(e) => return Err(NnError::io(path, e)),
    };
    if bytes.is_empty() || bytes.ends_with(b"\n") {
        return Ok(false);
    }
    let keep = bytes.iter().rposition(|&b| b == b'\n').map_or(0, |i| i + 1);
    let file = std::fs::OpenOptions::new()
        .write(true)
        .open(path)
        .map_err(|e| NnError::io(path, e))?;
    file.set_len(keep as u64)
        .and_then(|()| file.sync_all())
        .map_err(|e| NnError::io(path, e))?;
    Ok(true)
}

/// The (step, loss) points of a JSON Lines log (`train_log.jsonl`, whose steps count from 0
/// and are shifted by `step_offset` to count steps done, or `val_log.jsonl`); a step logged
/// twice (a run resumed from an earlier checkpoint) keeps its last value. A missing file has
/// no points; a torn last line (no newline after it: a kill while it was written) is skipped.
///
/// # Errors
/// [`NnError::Json`] naming the file with a bad line.
pub fn read_points(path: &Path, step_offset: usize) -> Result<Vec<(f64, f64)>> {
    let text = std::fs::read_to_string(path).unwrap_or_default();
    let complete = text.rfind('\n').map_or("", |i| &text[..=i]);
    let mut by_step = BTreeMap::new();
    for line in complete.lines().filter(|l| !l.trim().is_empty()) {
        let point: LogPoint = serde_json::from_str(line).map_err(|source| NnError::Json {
            path: path.to_path_buf(),
            source,
        })?;
        by_step.insert(point.step + step_offset, f64::from(point.loss));
    }
    Ok(by_step.into_iter().map(|(s, l)| (s as f64, l)).collect())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn logs_read_back_the_last_value_of_each_step() {
        let dir = tempfile::tempdir().unwrap_or_else(|e| panic!("{e}"));
        let log = dir.path().join(VAL_LOG);
        for (step, loss) in [(2, 1.0), (4, 0.5), (4, 0.25)] {
            append_json_line(&log, &LogPoint { step, loss }).unwrap_or_else(|e| panic!("{e}"));
        }
        // A torn last line (a kill mid-write) is skipped, then cut.
        std::fs::OpenOptions::new()
            .append(true)
            .open(&log)
            .and_then(|mut f| std::io::Write::write_all(&mut f, b"{\"step\": 9, \"lo"))
            .unwrap_or_else(|e| panic!("{e}"));
        let points = read_points(&log, 1).unwrap_or_else(|e| panic!("{e}"));
        assert!(repair_log(&log).unwrap_or_else(|e| panic!("{e}")));
        assert!(!repair_log(&log).unwrap_or_else(|e| panic!("{e}")));
        assert_eq!(
            read_points(&log, 1).unwrap_or_else(|e| panic!("{e}")),
            points
        );
        assert_eq!(points, vec![(3.0, 1.0), (5.0, 0.25)]);
        let none = read_points(&dir.path().join("missing.jsonl"), 0);
        assert!(none.is_ok_and(|p| p.is_empty()));
    }
}
