//! What a finished training run leaves beside its model, as `llarva pretrain`, `fine-tune`
//! and `image-bc` write it: `OUT/loss_curve.png` ([`crate::plot::draw_run_loss_curve`]) and
//! `OUT/training.json`, the [`TrainingSummary`] (the run's [`RunOutcome`] with what it read).

use std::path::{Path, PathBuf};

use llarva_model::run::RunOutcome;
use serde::Serialize;

/// What a training run did (`OUT/training.json`, and `llarva ... --json`).
#[derive(Debug, Clone, Serialize)]
pub struct TrainingSummary<'a> {
    /// The command that ran it (`pretrain`, `fine-tune`, `image-bc`).
    pub command: &'a str,
    /// The output folder.
    pub out: &'a Path,
    /// The base model a fine-tuning started from.
    pub base: Option<PathBuf>,
    /// The datasets read.
    pub datasets: &'a [PathBuf],
    /// `image-bc` only: whether the run regressed the trace alone (vision pre-training).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub trace_only: Option<bool>,
    /// The run's figures.
    #[serde(flatten)]
    pub outcome: &'a RunOutcome,
    /// The loss curve drawn.
    pub loss_curve: PathBuf,
}

impl TrainingSummary<'_> {
    /// Draws the loss curve of the run in `self.out` (its title names `self.command`, its loss
    /// axis `y_desc`), sets [`Self::loss_curve`], and writes the summary to
    /// `OUT/training.json`, atomically. Returns the JSON written.
    ///
    /// # Errors
    /// When the logs cannot be read or a file cannot be written.
    pub fn write(&mut self, y_desc: &str) -> anyhow::Result<String> {
        let title = format!("llarva {}: {}", self.command, self.out.display());
        self.loss_curve = crate::plot::draw_run_loss_curve(self.out, &title, y_desc)?;
        let text = serde_json::to_string_pretty(self)?;
        llarva_model::write_atomic(&self.out.join("training.json"), text.as_bytes())?;
        Ok(text)
    }
}
