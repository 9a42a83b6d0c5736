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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::train::{LrSchedule, TrainConfig};
    use candle_core::{Device, Tensor, Var};

    /// One number pulled towards the targets.
    struct Toy {
        w: Var,
    }

    impl Toy {
        fn new(w: f32) -> Toy {
            let w = Var::new(&[w], &Device::Cpu).unwrap_or_else(|e| panic!("{e}"));
            Toy { w }
        }

        fn value(&self) -> f32 {
            self.w
                .as_tensor()
                .to_vec1::<f32>()
                .unwrap_or_else(|e| panic!("{e}"))[0]
        }
    }

    impl Trainable for Toy {
        type Example = f32;

        fn named_trainable_vars(&self) -> Vec<(String, Var)> {
            vec![("w".into(), self.w.clone())]
        }

        fn loss(&self, batch: &[f32]) -> Result<Tensor> {
            let targets = Tensor::new(batch, &Device::Cpu)?;
            Ok(self
                .w
                .as_tensor()
                .broadcast_sub(&targets)?
                .sqr()?
                .mean_all()?)
        }

        fn save_to(&self, dir: &Path) -> Result<()> {
            std::fs::create_dir_all(dir).map_err(|e| NnError::io(dir, e))?;
            let path = dir.join("w.txt");
            std::fs::write(&path, self.value().to_bits().to_string())
                .map_err(|e| NnError::io(&path, e))
        }
    }

    struct Targets {
        values: Vec<f32>,
        diverge_at: Option<usize>,
    }

    impl Batches<Toy> for Targets {
        fn train_len(&self) -> usize {
            self.values.len()
        }

        fn batch(&self, _model: &Toy, step: usize) -> Result<Vec<f32>> {
            if self.diverge_at == Some(step) {
                return Ok(vec![f32::NAN]);
            }
            Ok(vec![self.values[step % self.values.len()]])
        }

        fn validation_loss(&self, model: &Toy) -> Result<Option<f32>> {
            Ok(Some(model.loss(&[0.0])?.to_scalar::<f32>()?))
        }

        fn record(&self) -> RunData {
            RunData {
                datasets: Vec::new(),
                train_records: self.values.len(),
                val_records: 1,
                grounding_records: 0,
                val_fraction: None,
                checkpoint_every: None,
                content: None,
            }
        }
    }

    fn trainer(model: &Toy) -> Trainer {
        let config = TrainConfig {
            schedule: LrSchedule {
                peak: 0.1,
                warmup_steps: 1,
                total_steps: 6,
                min_ratio: 0.1,
            },
            batch_size: 1,
            ..TrainConfig::default()
        };
        Trainer::new(model, config).unwrap_or_else(|e| panic!("{e}"))
    }

    #[test]
    fn a_run_stopped_and_resumed_is_the_run_in_one_go() -> Result<()> {
        let dir = tempfile::tempdir().map_err(|e| NnError::io("tempdir", e))?;
        let data = Targets {
            values: vec![1.0, 2.0, 3.0],
            diverge_at: None,
        };
        let settings = |name: &str, stop_after| LoopSettings {
            checkpoint_dir: dir.path().join(name).join("checkpoints/last"),
            val_log: Some(dir.path().join(format!("{name}_val_log.jsonl"))),
            checkpoint_every: 4,
            stop_after,
            validate_at_stop: false,
        };
        let whole = Toy::new(0.0);
        let mut events = Vec::new();
        let done = run_steps(
            &mut trainer(&whole),
            &whole,
            &data,
            &settings("whole", None),
            &mut |e| events.push(*e),
        )?;
        assert_eq!((done.steps, done.stopped_early), (6, false));
        // Started, six steps, and a validation at steps 4 and 6.
        assert_eq!(events.len(), 9);
        let val_log = std::fs::read_to_string(dir.path().join("whole_val_log.jsonl"))
            .map_err(|e| NnError::io("val_log", e))?;
        assert_eq!(val_log.lines().count(), 2);

        let part = Toy::new(0.0);
        let stopped = settings("part", Some(2));
        let done = run_steps(&mut trainer(&part), &part, &data, &stopped, &mut |_| {})?;
        assert_eq!((done.steps, done.stopped_early), (2, true));
        let ckpt = &stopped.checkpoint_dir;
        check_resume(&data, ckpt)?;
        let other = Targets {
            values: vec![1.0],
            diverge_at: None,
        };
        assert!(check_resume(&other, ckpt).is_err());
        let bits = std::fs::read_to_string(ckpt.join("w.txt")).map_err(|e| NnError::io(ckpt, e))?;
        let resumed = Toy::new(f32::from_bits(bits.parse().unwrap_or_default()));
        let mut again = Trainer::resume_for(&resumed, ckpt, &Device::Cpu)?;
        let rest = settings("part", None);
        let done = run_steps(&mut again, &resumed, &data, &rest, &mut |_| {})?;
        assert_eq!((done.first_step, done.steps), (2, 6));
        assert_eq!(resumed.value().to_bits(), whole.value().to_bits());
        Ok(())
    }

    /// Issue 42: a checkpoint recorded its log as given on the run's first invocation
    /// (relative to that working directory, or absolute), and a resume appended there. Now it
    /// records the paths inside its run folder relative to it: the checkpoint of a run folder
    /// moved elsewhere resumes logging into the folder where it is now. One written before
    /// gives its recorded path back as it was.
    #[test]
    fn a_checkpoint_records_its_paths_relative_to_its_run_folder() -> Result<()> {
        let dir = tempfile::tempdir().map_err(|e| NnError::io("tempdir", e))?;
        let io = |e| NnError::io("test", e);
        let (before, after) = (dir.path().join("before"), dir.path().join("after"));
        std::fs::create_dir_all(&before).map_err(io)?;
        let model = Toy::new(0.0);
        let mut first = trainer(&model);
        first.set_log(Some(before.join("train_log.jsonl")));
        let settings = LoopSettings {
            checkpoint_dir: before.join("checkpoints/last"),
            val_log: None,
            checkpoint_every: 2,
            stop_after: Some(2),
            validate_at_stop: false,
        };
        let data = Targets {
            values: vec![1.0],
            diverge_at: None,
        };
        run_steps(&mut first, &model, &data, &settings, &mut |_| {})?;
        let state_file = |run: &Path| run.join("checkpoints/last/trainer_state.json");
        let state = std::fs::read_to_string(state_file(&before)).map_err(io)?;
        let recorded: serde_json::Value =
            serde_json::from_str(&state).map_err(|e| NnError::Data(e.to_string()))?;
        assert_eq!(recorded["config"]["log"], "train_log.jsonl", "{state}");
        assert!(!state.contains(&*dir.path().to_string_lossy()), "{state}");

        std::fs::rename(&before, &after).map_err(io)?;
        let ckpt = after.join("checkpoints/last");
        let resumed = Trainer::resume_for(&model, &ckpt, &Device::Cpu)?;
        assert_eq!(resumed.config().log, Some(after.join("train_log.jsonl")));
        assert_eq!(crate::run_folder(&ckpt), after);

        // A checkpoint of before the rule: its path as it recorded it.
        let old = state
            .replace("\"train_log.jsonl\"", "\"elsewhere/train_log.jsonl\"")
            .replace("\"paths_in_run\": true", "\"paths_in_run\": false");
        std::fs::write(state_file(&after), old).map_err(io)?;
        let resumed = Trainer::resume_for(&model, &ckpt, &Device::Cpu)?;
        let elsewhere = std::path::PathBuf::from("elsewhere/train_log.jsonl");
        assert_eq!(resumed.config().log, Some(elsewhere));
        Ok(())
    }

    #[test]
    fn a_loss_that_is_not_finite_stops_the_run() {
        let dir = tempfile::tempdir().unwrap_or_else(|e| panic!("{e}"));
        let data = Targets {
            values: vec![1.0],
            diverge_at: Some(3),
        };
        let settings = LoopSettings {
            checkpoint_dir: dir.path().join("checkpoints/last"),
            val_log: None,
            checkpoint_every: 2,
            stop_after: None,
            validate_at_stop: false,
        };
        let model = Toy::new(0.0);
        let err = run_steps(&mut trainer(&model), &model, &data, &settings, &mut |_| {});
        assert!(
            matches!(err, Err(NnError::Diverged { step: 3, .. })),
            "{err:?}"
        );
    }
}
