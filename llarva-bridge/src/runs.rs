//! What a finished training run leaves beside its model, as `llarva pretrain`, `fine-tune`
//! and `image-bc` write it: `OUT/loss_curve.png` ([`crate::plot::draw_run_loss_curve`]) and
//! `OUT/training.json`, the [`TrainingSummary`] (the run's [`RunOutcome`] with what it read);
//! and the [`command_line`] that a report names.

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

    /// Writes the summary as the training commands print it: steps, records and speed, the
    /// final losses, and where the model (or adapter) and the loss curve are.
    ///
    /// # Errors
    /// When `out` fails.
    pub fn write_text(&self, w: &mut dyn std::io::Write) -> std::io::Result<()> {
        let o = self.outcome;
        writeln!(
            w,
            "{}: {} steps of {} on {} records ({} held out) in {:.1} s, {:.1} samples/s",
            self.command,
            o.steps,
            o.batch_size,
            o.train_records,
            o.val_records,
            o.wall_time_s,
            o.samples_per_s
        )?;
        if let Some(loss) = o.final_train_loss {
            write!(w, "final train loss {loss:.4}")?;
            if let Some(val) = o.final_val_loss {
                write!(w, ", validation loss {val:.4}")?;
            }
            writeln!(w)?;
        }
        let what = match self.base {
            Some(_) => "the adapter",
            None => "the model",
        };
        let curve = self.loss_curve.display();
        writeln!(
            w,
            "saved {what} in {}; loss curve {curve}",
            self.out.display()
        )
    }
}

/// The command line of this process, shell-quoted where needed, the program as `llarva` (the
/// line `llarva eval --report` writes above its table).
pub fn command_line() -> String {
    let quote = |arg: String| {
        let plain = !arg.is_empty()
            && arg
                .chars()
                .all(|c| c.is_ascii_alphanumeric() || "-_./=:,+@%".contains(c));
        if plain {
            arg
        } else {
            format!("'{}'", arg.replace('\'', r"'\''"))
        }
    };
    std::iter::once("llarva".to_string())
        .chain(std::env::args().skip(1).map(quote))
        .collect::<Vec<_>>()
        .join(" ")
}
