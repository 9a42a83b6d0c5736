//! What a checkpoint records of the data it was trained on ([`RunData`]), so that a resume on
//! other data is refused, and the checkpoint that carries it.
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::error::{NnError, Result};
use crate::train::{Trainable, Trainer};

/// The file, in a checkpoint, that records the data it was trained on.
pub const RUN_DATA_FILE: &str = "run_data.json";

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
    /// The share of episodes held out for validation, where the run chose one (`None` in
    /// checkpoints written before it was recorded): a resume splits the data as the run did.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub val_fraction: Option<f64>,
    /// Steps between checkpoints, where the run chose it (`None` as for `val_fraction`): a
    /// resume keeps the run's cadence.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub checkpoint_every: Option<usize>,
    /// A digest of the records' content ([`ContentDigest`]: their texts and their images'
    /// names), where the run computed one (`None` in older checkpoints): a resume on other
    /// records of the same counts is refused too.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub content: Option<String>,
}

/// A digest of a run's records, in the order given: 64-bit FNV-1a over each part's length and
/// bytes, written as 16 hex digits. It tells records apart, not adversaries: it is what
/// [`RunData::check_resume`] compares beside the counts.
///
/// ```
/// let mut a = llarva_nn::ContentDigest::default();
/// a.add(b"reach the red target");
/// let mut b = llarva_nn::ContentDigest::default();
/// b.add(b"reach the blue target");
/// assert_ne!(a.finish(), b.finish());
/// assert_eq!(a.finish().len(), 16);
/// ```
#[derive(Default)]
pub struct ContentDigest(fnv::FnvHasher);

impl std::fmt::Debug for ContentDigest {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_tuple("ContentDigest")
            .field(&self.finish())
            .finish()
    }
}

impl ContentDigest {
    /// Adds one part (its length first, so that parts do not run into each other).
    pub fn add(&mut self, part: &[u8]) {
        use std::hash::Hasher;
        self.0.write(&(part.len() as u64).to_le_bytes());
        self.0.write(part);
    }

    /// The digest so far, as 16 hex digits.
    pub fn finish(&self) -> String {
        use std::hash::Hasher;
        format!("{:016x}", self.0.finish())
    }
}

impl RunData {
    /// Refuses to resume the checkpoint `ckpt` on other data than it was trained on.
    ///
    /// # Errors
    /// [`NnError::OtherData`] naming the checkpoint and both counts, or both content digests
    /// where the counts match and both are recorded; [`NnError::Io`] or
    /// [`NnError::Json`] when the checkpoint's record cannot be read.
    pub fn check_resume(&self, ckpt: &Path) -> Result<()> {
        let saved = RunData::read(ckpt)?;
        let counts = |d: &RunData| (d.train_records, d.val_records, d.grounding_records);
        if counts(&saved) != counts(self) {
            let names: Vec<String> = saved
                .datasets
                .iter()
                .map(|p| p.display().to_string())
                .collect();
            return Err(NnError::OtherData {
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
        if let (Some(saved_content), Some(content)) = (&saved.content, &self.content) {
            if saved_content != content {
                return Err(NnError::OtherData {
                    checkpoint: ckpt.to_path_buf(),
                    message: format!(
                        "the checkpoint in {} was trained on records of another content (digest {saved_content}; the data given: {content}), though their counts match; resume with the same data",
                        ckpt.display()
                    ),
                });
            }
        }
        Ok(())
    }

    /// The record in the checkpoint `ckpt`.
    ///
    /// # Errors
    /// [`NnError::Io`] or [`NnError::Json`] naming the file.
    pub fn read(ckpt: &Path) -> Result<RunData> {
        let path = ckpt.join(RUN_DATA_FILE);
        // A regular file under the JSON cap only (a run folder may be copied from anywhere).
        let text = crate::read_text_capped(&path, crate::MAX_JSON_BYTES)?;
        serde_json::from_str(&text).map_err(|source| NnError::Json { path, source })
    }

    /// Writes the checkpoint of `model` and `trainer` to `ckpt`, with this record inside it,
    /// committed in one step ([`Trainer::save_checkpoint_with`]).
    ///
    /// # Errors
    /// [`NnError::Context`] naming the checkpoint; [`NnError::Io`].
    pub fn save_checkpoint(
        &self,
        trainer: &Trainer,
        model: &impl Trainable,
        ckpt: &Path,
    ) -> Result<()> {
        let path = ckpt.join(RUN_DATA_FILE);
        let text = serde_json::to_string_pretty(self).map_err(|source| NnError::Json {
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

    /// Issue 42: a run folder may be copied from anywhere; its record is read only as a
    /// regular file (a FIFO there blocked the resume's open before).
    #[cfg(unix)]
    #[test]
    fn a_checkpoints_record_that_is_a_fifo_is_refused_without_blocking() {
        let dir = tempfile::tempdir().unwrap();
        let status = std::process::Command::new("mkfifo")
            .arg(dir.path().join(RUN_DATA_FILE))
            .status()
            .unwrap();
        assert!(status.success());
        let (send, receive) = std::sync::mpsc::channel();
        let ckpt = dir.path().to_path_buf();
        std::thread::spawn(move || {
            let _ = send.send(RunData::read(&ckpt).map(|_| ()));
        });
        let err = receive
            .recv_timeout(std::time::Duration::from_secs(5))
            .expect("still blocked after 5 s")
            .unwrap_err();
        assert!(err.to_string().contains("not a regular file"), "{err}");
        assert!(err.to_string().contains(RUN_DATA_FILE), "{err}");
    }

    fn data(train: usize) -> RunData {
        RunData {
            datasets: vec![PathBuf::from("records.json")],
            train_records: train,
            val_records: 2,
            grounding_records: 0,
            val_fraction: None,
            checkpoint_every: None,
            content: Some("00000000000000aa".into()),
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
        // Issue 42: the same counts of other records were accepted.
        let other = RunData {
            content: Some("00000000000000bb".into()),
            ..data(10)
        };
        let refused = other.check_resume(dir.path()).err().map(|e| e.to_string());
        assert!(
            refused
                .as_deref()
                .is_some_and(|m| m.contains("another content")
                    && m.contains("00000000000000aa")
                    && m.contains("00000000000000bb")),
            "{refused:?}"
        );
        // A checkpoint from before the digest resumes on its counts.
        let older = RunData {
            content: None,
            ..data(10)
        };
        assert!(other.check_resume(dir.path()).is_err());
        let text = serde_json::to_string(&older).unwrap_or_else(|e| panic!("{e}"));
        std::fs::write(dir.path().join(RUN_DATA_FILE), text).unwrap_or_else(|e| panic!("{e}"));
        assert!(other.check_resume(dir.path()).is_ok());
    }
}
