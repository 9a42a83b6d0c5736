//! The run of `llarva image-bc` ([`ImageBcTraining`]): a vision transformer with a regression
//! head ([`ImageBc`]) trained on the records of LLaVA datasets, or on the objects of
//! `grounding.json` files, through [`TrainingRun`] like the LLARVA model's runs.

use std::path::PathBuf;

use candle_core::Device;
use llarva_prompt::{ControlPhrase, Instruction, Response};

use super::{
    read_grounding_items, read_items_with, split_by_episode, DataReader, RunConfig, RunEvent,
    RunOutcome, TrainingItem, TrainingRun, TRAIN_LOG,
};
use crate::config::LlarvaConfig;
use crate::error::{ModelError, Result};
use crate::stats::NormStats;
use crate::{ImageBc, ImageBcConfig};
use llarva_nn::{Augment, TrainConfig, Trainer};

/// A whole `llarva image-bc` run: read and split the data, build (or resume) the model, train
/// and save it in [`RunConfig::out`].
#[derive(Debug, Clone)]
pub struct ImageBcTraining {
    /// Data, output and settings.
    pub config: RunConfig,
    /// The architecture whose vision encoder is trained (only its `vision_config` and image
    /// normalisation are used).
    pub architecture: Box<LlarvaConfig>,
    /// Trace points regressed, evenly spaced in time from now to the end of the episode.
    pub trace_points: usize,
    /// Regress the trace from the image alone (vision pre-training); otherwise the current
    /// state is an input and the action an output.
    pub trace_only: bool,
    /// The head reads the mean of the patch features instead of every patch in its place.
    pub pooled: bool,
    /// Attention readouts of the head (0 reads the patches in place, or pooled).
    pub attention_heads: usize,
    /// Weight of the pointing loss of the first attention readout.
    pub pointing_weight: f64,
    /// The head also reads the task, as a bag of the training tasks' words.
    pub task_words: bool,
    /// [`RunConfig::datasets`] are `grounding.json` files, whose objects seen by at least this
    /// many pixels are the examples (implies a trace-only model with task words and one trace
    /// point).
    pub grounding: Option<u32>,
}

impl ImageBcTraining {
    /// Runs it, telling `observe` of each step and validation; the model is saved in the
    /// output folder unless the run stopped early.
    ///
    /// # Errors
    /// As [`RunConfig::prepare_out`], [`read_items_with`], [`read_grounding_items`] and
    /// [`TrainingRun::run`]; [`ModelError::Config`] for a trace-only model without trace
    /// points; [`ModelError::Data`] for records with no action to learn;
    /// [`ModelError::Context`] naming a checkpoint that does not load.
    pub fn run(&self, observe: &mut dyn FnMut(&RunEvent)) -> Result<(ImageBc, RunOutcome)> {
        self.run_with(&|_| None, observe)
    }

    /// [`ImageBcTraining::run`], each `--data` argument first offered to `reader` (the
    /// LeRobot reader `llarva image-bc` passes, `llarva_bridge::lerobot::read`), as
    /// [`read_items_with`] does.
    ///
    /// # Errors
    /// As [`ImageBcTraining::run`], and what `reader` returns.
    pub fn run_with(
        &self,
        reader: DataReader,
        observe: &mut dyn FnMut(&RunEvent),
    ) -> Result<(ImageBc, RunOutcome)> {
        let config = &self.config;
        config.validate()?;
        // One writer per output folder, for the whole run (issue 42).
        let _lock = llarva_nn::OutLock::acquire(&config.out)?;
        config.prepare_out()?;
        // A resumed run's own checkpoint cadence and validation split.
        let config = &config.settled()?;
        let items = match self.grounding {
            Some(min_pixels) => grounding_items(&config.datasets, min_pixels)?,
            None => read_items_with(&config.datasets, reader)?,
        };
        let (train, val) = split_by_episode(items, config.held_out_fraction(), config.seed);
        if train.is_empty() {
            return Err(ModelError::Data(
                "no training records are left after the validation split".into(),
            ));
        }
        let run = TrainingRun {
            config,
            train: &train,
            val: &val,
            grounding: &[],
            grounding_share: 0.0,
            validate_at_stop: true,
        };
        let ckpt = config.checkpoint_dir();
        let (model, mut trainer) = if config.resumes() {
            run.run_data().check_resume(&ckpt)?;
            let resumed = ImageBc::load(&ckpt, true).and_then(|model| {
                let trainer = Trainer::resume_for(&model, &ckpt, &Device::Cpu)?;
                Ok((model, trainer))
            });
            let (model, mut trainer) =
                resumed.map_err(|e| e.context(format!("cannot resume from {}", ckpt.display())))?;
            config.continue_in_out(&mut trainer)?;
            (model, trainer)
        } else {
            let model = self.fresh_model(&train)?;
            let total = config.total_steps(train.len());
            let trainer_config = TrainConfig {
                schedule: config.schedule(total, 5e-4),
                batch_size: config.batch_size,
                seed: config.seed,
                // Colour jitter only. Shifts would move the trace targets with the image
                // (`ImageBc` does), but on grounding they did no better at 600 steps
                // (docs/training.md).
                augment: config.augment.then_some(Augment {
                    max_shift_px: 0,
                    ..Augment::default()
                }),
                log: Some(config.out.join(TRAIN_LOG)),
                max_grad_norm: config.max_grad_norm,
                ..TrainConfig::default()
            };
            let trainer = Trainer::new(&model, trainer_config)?;
            (model, trainer)
        };
        let outcome = run.run(&mut trainer, &model, observe)?;
        if !outcome.stopped_early {
            let out = &config.out;
            model
                .save(out)
                .map_err(|e| e.context(format!("cannot save the model in {}", out.display())))?;
        }
        Ok((model, outcome))
    }

    /// The model of a fresh run, its sizes read off the first training record.
    fn fresh_model(&self, train: &[TrainingItem]) -> Result<ImageBc> {
        let architecture = &self.architecture;
        let config = if self.grounding.is_some() {
            ImageBcConfig::trace_only(architecture, 1)
        } else if self.trace_only {
            if self.trace_points == 0 {
                return Err(ModelError::Config(
                    "--trace-only needs --trace-points above 0".into(),
                ));
            }
            ImageBcConfig::trace_only(architecture, self.trace_points)
        } else {
            let first = &train[0];
            let action_dim = first.response.actions.first().map_or(0, Vec::len);
            let state_dim = first.instruction.history.last().map_or(0, Vec::len);
            if action_dim == 0 {
                return Err(ModelError::Data(format!(
                    "the record of {} has no action to learn",
                    first.image
                )));
            }
            ImageBcConfig::baseline(architecture, self.trace_points, action_dim, state_dim)
        };
        let task_words = if self.task_words || self.grounding.is_some() {
            ImageBcConfig::task_vocabulary(train.iter().map(|i| i.instruction.task.as_str()))
        } else {
            Vec::new()
        };
        let config = ImageBcConfig {
            pooled: self.pooled,
            attention_heads: self.attention_heads,
            pointing_weight: self.pointing_weight,
            task_words,
            ..config
        };
        let mut model = ImageBc::random(config, self.config.seed, true)?;
        if !self.trace_only && self.grounding.is_none() {
            model.set_stats(Some(NormStats::from_samples(
                train.iter().map(|i| (&i.instruction, &i.response)),
            )));
        }
        Ok(model)
    }
}

/// The items of `grounding.json` files: one per frame and object seen by at least
/// `min_pixels` pixels and named once in its frame, whose task is the object's name and whose trace is the one point where
/// it is seen (the rest of the instruction is not read by a trace-only model).
///
/// # Errors
/// As [`read_grounding_items`].
pub fn grounding_items(paths: &[PathBuf], min_pixels: u32) -> Result<Vec<TrainingItem>> {
    Ok(read_grounding_items(paths, min_pixels)?
        .into_iter()
        .map(|g| TrainingItem {
            image: g.image.into(),
            episode: g.episode,
            instruction: Instruction {
                robot: String::new(),
                control: ControlPhrase::JointVelocity,
                task: g.object,
                history: Vec::new(),
                horizon: None,
                ask_trace: true,
            },
            response: Response {
                trace: Some(vec![g.at]),
                actions: Vec::new(),
            },
        })
        .collect())
}
