//! The one training loop every model's run goes through ([`run_steps`]): batches from a
//! [`Batches`] source, a validation loss and a checkpoint (with the source's [`RunData`]) every
//! N steps and at the end, a stop after N steps of one invocation, a divergence check, and the
//! progress as [`RunEvent`]s. What to train on and how a run starts or ends are the callers';
//! the step loop, its cadence, the checkpoint protocol and the resume check
//! ([`check_resume`]) are here.
use std::path::{Path, PathBuf};
use std::time::Instant;

use crate::error::{NnError, Result};
use crate::logs::{append_json_line, LogPoint};
use crate::run_data::RunData;
use crate::train::{StepReport, Trainable, Trainer};

/// Where a run's batches come from: the examples of each step, the validation loss, and what a
/// checkpoint records of the data so that a resume on other data is refused.
pub trait Batches<M: Trainable> {
    /// Training examples (or records) the run draws from.
    fn train_len(&self) -> usize;

    /// The examples of step `step` (0-based), the same for the same step in a resumed run.
    ///
    /// # Errors
    /// When an example cannot be made (an image that does not read, a record that does not
    /// fit the model).
    fn batch(&self, model: &M, step: usize) -> Result<Vec<M::Example>>;

    /// The validation loss of `model` now, `None` when the run holds nothing out (the
    /// default).
    ///
    /// # Errors
    /// As the model's examples and loss.
    fn validation_loss(&self, _model: &M) -> Result<Option<f32>> {
        Ok(None)
    }

    /// What the checkpoints record of the data, which a resume must match.
    fn record(&self) -> RunData;
}

/// Where and how often [`run_steps`] checkpoints and validates.
#[derive(Debug, Clone, PartialEq)]
pub struct LoopSettings {
    /// The checkpoint folder (`OUT/checkpoints/last`).
    pub checkpoint_dir: PathBuf,
    /// The validation log (`OUT/val_log.jsonl`); `None` writes none.
    pub val_log: Option<PathBuf>,
    /// A checkpoint (and the validation loss) every this many steps, and at the end.
    pub checkpoint_every: usize,
    /// Stop after this many steps of this invocation, leaving a checkpoint to resume from.
    pub stop_after: Option<usize>,
    /// Compute the validation loss also when stopping at [`LoopSettings::stop_after`].
    pub validate_at_stop: bool,
}

/// What a run reports as it goes, for a progress display.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum RunEvent {
    /// Before the first step of this invocation.
    Started {
        /// The step it starts from (above 0 when resumed).
        first_step: usize,
        /// The step it ends at.
        total_steps: usize,
    },
    /// An optimizer step is done.
    Step(StepReport),
    /// A validation loss after `step` steps.
    Validation {
        /// Steps done.
        step: usize,
        /// The mean loss over the validation records.
        loss: f32,
    },
}

/// What [`run_steps`] did.
#[derive(Debug, Clone, PartialEq)]
pub struct LoopOutcome {
    /// The step this invocation started from.
    pub first_step: usize,
    /// Steps done at the end.
    pub steps: usize,
    /// The run's total steps.
    pub total_steps: usize,
    /// The loss of the last step taken.
    pub final_train_loss: Option<f32>,
    /// The last validation loss.
    pub final_val_loss: Option<f32>,
    /// Seconds this invocation trained.
    pub wall_time_s: f64,
    /// Training examples per second of this invocation.
    pub samples_per_s: f64,
    /// Whether it stopped at [`LoopSettings::stop_after`], leaving a checkpoint and nothing
    /// else.
    pub stopped_early: bool,
}

/// Refuses to resume the checkpoint `ckpt` on other data than `batches` holds (its
/// [`Batches::record`] against the checkpoint's [`crate::RUN_DATA_FILE`]).
///
/// # Errors
/// As [`RunData::check_resume`].
pub fn check_resume<M: Trainable>(batches: &impl Batches<M>, ckpt: &Path) -> Result<()> {
    batches.record().check_resume(ckpt)
}

/// Trains `model` with `trainer` from its step to the schedule's end (or
/// [`LoopSettings::stop_after`] steps), telling `observe` of each step and validation. Every
/// [`LoopSettings::checkpoint_every`] steps and at the end: the validation loss (appended to
/// the validation log) and a checkpoint with the source's [`RunData`].
///
/// # Errors
/// [`NnError::Diverged`] when the loss is not finite; [`NnError::Context`] naming the step at
/// fault; as the batches and the checkpoint.
pub fn run_steps<M: Trainable>(
    trainer: &mut Trainer,
    model: &M,
    batches: &impl Batches<M>,
    settings: &LoopSettings,
    observe: &mut dyn FnMut(&RunEvent),
) -> Result<LoopOutcome> {
    let total = trainer.config().schedule.total_steps;
    let batch_size = trainer.config().batch_size;
    let peak_lr = trainer.config().schedule.peak;
    let every = settings.checkpoint_every.max(1);
    let data = batches.record();
    let first_step = trainer.steps();
    tracing::info!(
        train = batches.train_len(),
        total,
        trainable = trainer.parameter_count(),
        "training"
    );
    observe(&RunEvent::Started {
        first_step,
        total_steps: total,
    });
    let started = Instant::now();
    let mut outcome = LoopOutcome {
        first_step,
        steps: first_step,
        total_steps: total,
        final_train_loss: None,
        final_val_loss: None,
        wall_time_s: 0.0,
        samples_per_s: 0.0,
        stopped_early: false,
    };
    while trainer.steps() < total {
        let step = trainer.steps();
        let batch = batches.batch(model, step)?;
        let report = trainer
            .step(model, &batch)
            .map_err(|e| e.context(format!("training step {step}")))?;
        if !report.loss.is_finite() {
            return Err(NnError::Diverged {
                step,
                loss: report.loss,
                peak_lr,
            });
        }
        outcome.final_train_loss = Some(report.loss);
        observe(&RunEvent::Step(report));
        let done = trainer.steps();
        let stop = settings.stop_after == Some(done - first_step) && done < total;
        if done.is_multiple_of(every) || done == total || (stop && settings.validate_at_stop) {
            if let Some(loss) = batches.validation_loss(model)? {
                if let Some(log) = &settings.val_log {
                    append_json_line(log, &LogPoint { step: done, loss })?;
                }
                outcome.final_val_loss = Some(loss);
                observe(&RunEvent::Validation { step: done, loss });
            }
            data.save_checkpoint(trainer, model, &settings.checkpoint_dir)?;
        } else if stop {
            data.save_checkpoint(trainer, model, &settings.checkpoint_dir)?;
        }
        if stop {
            outcome.stopped_early = true;
            break;
        }
    }
    outcome.steps = trainer.steps();
    outcome.wall_time_s = started.elapsed().as_secs_f64();
    outcome.samples_per_s =
        ((outcome.steps - first_step) * batch_size) as f64 / outcome.wall_time_s.max(1e-9);
    Ok(outcome)
}
