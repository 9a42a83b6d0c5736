//! What a training run leaves in its output folder besides the weights: the JSON Lines logs
//! (`train_log.jsonl`, one line per step, and `val_log.jsonl`, one per validation), and
//! `run_data.json` beside each checkpoint, which records the data so that a resume on other
//! data is refused.
//!
//! Drawing the loss curve from these logs is the caller's business (the `llarva` binary
//! draws a PNG).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::error::{ModelError, Result};
use crate::train::{Trainable, Trainer};

/// The per-step log in a run's output folder (written by the [`Trainer`]).
pub const TRAIN_LOG: &str = "train_log.jsonl";
/// The validation log in a run's output folder.
pub const VAL_LOG: &str = "val_log.jsonl";
/// The data record beside a checkpoint.
pub const RUN_DATA_FILE: &str = "run_data.json";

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
/// [`ModelError::Io`] naming the file.
pub fn append_json_line<T: Serialize>(path: &Path, value: &T) -> Result<()> {
    use std::io::Write;
    let mut line = serde_json::to_vec(value).map_err(|source| ModelError::Json {
        path: path.to_path_buf(),
        source,
    })?;
    line.push(b'\n');
    let mut file = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(path)
        .map_err(|e| ModelError::io(path, e))?;
    file.write_all(&line).map_err(|e| ModelError::io(path, e))
}

/// Cuts a torn last line (one without its newline, left by a kill) off a JSON Lines log, so
/// that the next line appended starts a line of its own. Returns whether it cut anything; a
/// missing file is left alone.
///
/// # Errors
/// [`ModelError::Io`] naming the file.
pub fn repair_log(path: &Path) -> Result<bool> {
    let bytes = match std::fs::read(path) {
        Ok(bytes) => bytes,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(false),
        Err(e) => return Err(ModelError::io(path, e)),
    };
    if bytes.is_empty() || bytes.ends_with(b"\n") {
        return Ok(false);
    }
    let keep = bytes.iter().rposition(|&b| b == b'\n').map_or(0, |i| i + 1);
    let file = std::fs::OpenOptions::new()
        .write(true)
        .open(path)
        .map_err(|e| ModelError::io(path, e))?;
    file.set_len(keep as u64)
        .and_then(|()| file.sync_all())
        .map_err(|e| ModelError::io(path, e))?;
    Ok(true)
}

/// The (step, loss) points of a JSON Lines log (`train_log.jsonl`, whose steps count from 0
/// and are shifted by `step_offset` to count steps done, or `val_log.jsonl`); a step logged
/// twice (a run resumed from an earlier checkpoint) keeps its last value. A missing file has
/// no points; a torn last line (no newline after it: a kill while it was written) is skipped.
///
/// # Errors
/// [`ModelError::Json`] naming the file with a bad line.
pub fn read_points(path: &Path, step_offset: usize) -> Result<Vec<(f64, f64)>> {
    let text = std::fs::read_to_string(path).unwrap_or_default();
    let complete = text.rfind('\n').map_or("", |i| &text[..=i]);
    let mut by_step = BTreeMap::new();
    for line in complete.lines().filter(|l| !l.trim().is_empty()) {
        let point: LogPoint = serde_json::from_str(line).map_err(|source| ModelError::Json {
            path: path.to_path_buf(),
            source,
        })?;
        by_step.insert(point.step + step_offset, f64::from(point.loss));
    }
    Ok(by_step.into_iter().map(|(s, l)| (s as f64, l)).collect())
}

/// What the data file of a checkpoint records, to refuse resuming on other data.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RunData {
    /// The dataset files given.
    pub datasets: Vec<PathBuf>,
    /// Records trained on.
    pub train_records: usize,
    /// Records held out for validation.
    pub val_records: usize,
    /// Grounding questions co-trained on.
    #[serde(default)]
    pub grounding_records: usize,
}

impl RunData {
    /// Refuses to resume the checkpoint `ckpt` on other data than it was trained on.
    ///
    /// # Errors
    /// [`ModelError::OtherData`] naming the checkpoint and both counts; [`ModelError::Io`] or
    /// [`ModelError::Json`] when the checkpoint's record cannot be read.
    pub fn check_resume(&self, ckpt: &Path) -> Result<()> {
        let path = ckpt.join(RUN_DATA_FILE);
        let text = std::fs::read_to_string(&path).map_err(|e| ModelError::io(&path, e))?;
        let saved: RunData = serde_json::from_str(&text).map_err(|source| ModelError::Json {
            path: path.clone(),
            source,
        })?;
        let counts = |d: &RunData| (d.train_records, d.val_records, d.grounding_records);
        if counts(&saved) != counts(self) {
            let names: Vec<String> = saved
                .datasets
                .iter()
                .map(|p| p.display().to_string())
                .collect();
            return Err(ModelError::OtherData {
                checkpoint: ckpt.to_path_buf(),
                message: format!(
                    "the checkpoint in {} was trained on {} + {} records ({}), but the data given holds {} + {}; resume with the same data",
                    ckpt.display(),
                    saved.train_records,
                    saved.val_records,
                    names.join(", "),
                    self.train_records,
                    self.val_records
                ),
            });
        }
        Ok(())
    }

    /// Writes the checkpoint of `model` and `trainer` to `ckpt`, with this record inside it,
    /// committed in one step ([`Trainer::save_checkpoint_with`]).
    ///
    /// # Errors
    /// [`ModelError::Context`] naming the checkpoint; [`ModelError::Io`].
    pub fn save_checkpoint(
        &self,
        trainer: &Trainer,
        model: &impl Trainable,
        ckpt: &Path,
    ) -> Result<()> {
        let path = ckpt.join(RUN_DATA_FILE);
        let text = serde_json::to_string_pretty(self).map_err(|source| ModelError::Json {
            path: path.clone(),
            source,
        })?;
        trainer
            .save_checkpoint_with(model, ckpt, &[(RUN_DATA_FILE, text.as_bytes())])
            .map_err(|e| e.context(format!("cannot write the checkpoint {}", ckpt.display())))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn data(train: usize) -> RunData {
        RunData {
            datasets: vec![PathBuf::from("records.json")],
            train_records: train,
            val_records: 2,
            grounding_records: 0,
        }
    }

    #[test]
    fn resuming_on_other_data_is_refused() {
        let dir = tempfile::tempdir().unwrap_or_else(|e| panic!("{e}"));
        let text = serde_json::to_string(&data(10)).unwrap_or_else(|e| panic!("{e}"));
        std::fs::write(dir.path().join(RUN_DATA_FILE), text).unwrap_or_else(|e| panic!("{e}"));
        assert!(data(10).check_resume(dir.path()).is_ok());
        let refused = data(11)
            .check_resume(dir.path())
            .err()
            .map(|e| e.to_string());
        assert!(
            refused.as_deref().is_some_and(|m| m.contains("same data")
                && m.contains("10 + 2")
                && m.contains("11 + 2")),
            "{refused:?}"
        );
        let grounded = RunData {
            grounding_records: 3,
            ..data(10)
        };
        assert!(grounded.check_resume(dir.path()).is_err());
    }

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
