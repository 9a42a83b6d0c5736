//! A training run as the `llarva` commands make one: datasets read into items, a validation
//! split by whole episodes, batches from the one seeded shuffle ([`crate::batch_indices`]),
//! images decoded batch by batch, an optional share of grounding steps, a validation loss
//! and a checkpoint every N steps, JSON Lines logs, and a resume that continues the same loss
//! curve and refuses other data.
//!
//! [`TrainingRun::run`] trains any [`RunModel`] (the LLARVA model and [`crate::ImageBc`]) in
//! llarva-nn's one loop of every run ([`llarva_nn::run_steps`], which the keyframe model's
//! run goes through too), its records and grounding steps the loop's
//! [`llarva_nn::Batches`]. [`LlarvaTraining`] is the whole of step 1 (pre-training) or step 2
//! (LoRA fine-tuning): it builds or resumes the model, runs, and saves the model or adapter
//! with its normalisation and [`crate::PromptSpec`]; [`ImageBcTraining`] is the whole of
//! `llarva image-bc`.
//!
//! It shows no progress and prints nothing: callers get [`RunEvent`]s through a callback,
//! and draw the loss curve from the logs themselves.

mod data;
mod image_bc;
mod llarva;
mod split;

use std::path::{Path, PathBuf};

use image::RgbImage;
use serde::Serialize;

use crate::config::LlarvaConfig;
use crate::error::{ModelError, Result};
use crate::stats::NormStats;
use llarva_nn::read_rgb;
use llarva_nn::{
    batch_indices, run_steps, Batches, LoopSettings, LrSchedule, NnError, TrainConfig, Trainable,
    Trainer,
};

pub use data::{
    episode_key, read_grounding_items, read_items, read_items_with, write_grounding, DataReader,
    GroundingFrame, GroundingItem, ImageSource, SeenObject, TrainingItem,
};
pub use image_bc::{grounding_items, ImageBcTraining};
pub use llarva::{LlarvaStart, LlarvaTraining};
pub use llarva_nn::{
    append_json_line, read_points, repair_log, LogPoint, RunData, RunEvent, RUN_DATA_FILE,
    TRAIN_LOG, VAL_LOG,
};
pub use split::split_by_episode;

/// The settings of one training run, as `llarva pretrain`, `fine-tune` and `image-bc` take
/// them.
#[derive(Debug, Clone, PartialEq)]
pub struct RunConfig {
    /// Dataset files (LLaVA JSON or JSON Lines); images are read relative to each file's
    /// folder.
    pub datasets: Vec<PathBuf>,
    /// The output folder.
    pub out: PathBuf,
    /// Passes over the training records.
    pub epochs: usize,
    /// Stop after this many optimizer steps in all (instead of the epochs' count).
    pub max_steps: Option<usize>,
    /// Peak learning rate (default: the model's, see [`LlarvaStart::default_lr`]).
    pub lr: Option<f64>,
    /// Records per optimizer step.
    pub batch_size: usize,
    /// Warmup steps (default: 5% of the steps).
    pub warmup: Option<usize>,
    /// Seed of the initialisation, the split, the shuffle, augmentation and dropout.
    pub seed: u64,
    /// Write a checkpoint (and compute the validation loss) every this many steps (`None`:
    /// a resumed run's own, else [`RunConfig::DEFAULT_CHECKPOINT_EVERY`]).
    pub checkpoint_every: Option<usize>,
    /// Share of the episodes held out for the validation loss, 0 turning it off (`None`: a
    /// resumed run's own, else [`RunConfig::DEFAULT_VAL_FRACTION`]).
    pub val_fraction: Option<f64>,
    /// Validation records used at each evaluation, spread over the held-out episodes.
    pub val_records: usize,
    /// Augment the images (brightness and contrast jitter).
    pub augment: bool,
    /// Stop after this many steps of this invocation, leaving a checkpoint to resume from.
    pub stop_after: Option<usize>,
    /// Continue the run whose checkpoint is in [`RunConfig::checkpoint_dir`].
    pub resume: bool,
    /// Replace what `out` holds.
    pub overwrite: bool,
    /// Clip the gradient's global norm to this before each update (`None`: no clipping).
    /// Where steps differ in kind (grounding steps beside keyframe steps with a heavy
    /// auxiliary loss), a low clip shrinks the steps of large gradient most, so the weights
    /// all steps share learn mostly from the others.
    pub max_grad_norm: Option<f64>,
}

impl Default for RunConfig {
    fn default() -> Self {
        RunConfig {
            datasets: Vec::new(),
            out: PathBuf::from("run"),
            epochs: 3,
            max_steps: None,
            lr: None,
            batch_size: 8,
            warmup: None,
            seed: 0,
            checkpoint_every: None,
            val_fraction: None,
            val_records: 64,
            augment: true,
            stop_after: None,
            resume: false,
            overwrite: false,
            max_grad_norm: Some(1.0),
        }
    }
}

impl RunConfig {
    /// Steps between checkpoints when a fresh run gives none.
    pub const DEFAULT_CHECKPOINT_EVERY: usize = 200;
    /// The share of episodes held out when a fresh run gives none.
    pub const DEFAULT_VAL_FRACTION: f64 = 0.05;

    /// Steps between checkpoints: [`RunConfig::checkpoint_every`], else the default (after
    /// [`RunConfig::settled`], a resumed run's own).
    pub fn checkpoint_interval(&self) -> usize {
        self.checkpoint_every
            .unwrap_or(RunConfig::DEFAULT_CHECKPOINT_EVERY)
    }

    /// The share of episodes held out: [`RunConfig::val_fraction`], else the default (after
    /// [`RunConfig::settled`], a resumed run's own).
    pub fn held_out_fraction(&self) -> f64 {
        self.val_fraction.unwrap_or(RunConfig::DEFAULT_VAL_FRACTION)
    }

    /// These settings with the ones a resumed run keeps from its checkpoint's record
    /// ([`RunData`]) filled in: `checkpoint_every` and `val_fraction` left out are the run's
    /// own, and given, must be the run's. A fresh run, or a checkpoint written before they
    /// were recorded, keeps them as given. Call it after [`RunConfig::prepare_out`].
    ///
    /// # Errors
    /// [`ModelError::Config`] naming the flag, its value and the checkpoint's; as
    /// [`RunData::read`].
    pub fn settled(&self) -> Result<RunConfig> {
        let mut settled = self.clone();
        if !self.resumes() {
            return Ok(settled);
        }
        let saved = RunData::read(&self.checkpoint_dir())?;
        let every = (self.checkpoint_every, saved.checkpoint_every);
        settled.checkpoint_every = runs_own("--checkpoint-every", every)?;
        settled.val_fraction = runs_own("--val-fraction", (self.val_fraction, saved.val_fraction))?;
        Ok(settled)
    }

    /// Checks the values that have a range.
    ///
    /// # Errors
    /// [`ModelError::Config`] naming the value.
    pub fn validate(&self) -> Result<()> {
        if self.batch_size == 0 {
            return Err(ModelError::Config("batch_size must be at least 1".into()));
        }
        if self.checkpoint_every == Some(0) {
            return Err(ModelError::Config(
                "checkpoint_every must be at least 1".into(),
            ));
        }
        // Zero steps would still run one (the schedule's minimum), or be ignored.
        for (name, value) in [
            ("epochs", Some(self.epochs)),
            ("max_steps", self.max_steps),
            ("stop_after", self.stop_after),
        ] {
            if value == Some(0) {
                return Err(ModelError::Config(format!("{name} must be at least 1")));
            }
        }
        if let Some(lr) = self.lr.filter(|lr| !(lr.is_finite() && *lr > 0.0)) {
            return Err(ModelError::Config(format!(
                "lr {lr} must be a finite number above 0"
            )));
        }
        if let Some(n) = self.max_grad_norm.filter(|n| !(n.is_finite() && *n > 0.0)) {
            return Err(ModelError::Config(format!(
                "max_grad_norm {n} must be a finite number above 0 (or none)"
            )));
        }
        if let Some(f) = self.val_fraction.filter(|f| !(0.0..1.0).contains(f)) {
            return Err(ModelError::Config(format!(
                "val_fraction {f} must be in [0, 1)"
            )));
        }
        Ok(())
    }

    /// Where the latest checkpoint is kept: `OUT/checkpoints/last`.
    pub fn checkpoint_dir(&self) -> PathBuf {
        self.out.join("checkpoints/last")
    }

    /// Whether the output folder holds a checkpoint to resume: [`RunConfig::checkpoint_dir`],
    /// or the previous one that an interrupted commit left beside it (which
    /// [`RunConfig::prepare_out`] puts back). Unlike [`RunConfig::resumes`], true before
    /// `prepare_out` too.
    pub fn has_checkpoint(&self) -> bool {
        let dir = self.checkpoint_dir();
        dir.is_dir() || llarva_nn::sibling(&dir, "old").is_dir()
    }

    /// The architecture of the checkpoint this run would resume (its `config.json`, or that of
    /// the previous checkpoint an interrupted commit left beside it).
    ///
    /// # Errors
    /// As [`LlarvaConfig::from_file`], naming the file.
    pub fn checkpoint_config(&self) -> Result<LlarvaConfig> {
        let dir = self.checkpoint_dir();
        let dir = if dir.is_dir() {
            dir
        } else {
            llarva_nn::sibling(&dir, "old")
        };
        LlarvaConfig::from_file(dir.join("config.json"))
    }

    /// Checks the architecture given for a resumed run (`--config` and the flags that change
    /// it) against the checkpoint's: the same command again with `--resume` added continues
    /// the run, and one whose architecture differs is refused.
    ///
    /// # Errors
    /// [`ModelError::Config`] naming the first setting that differs and both values; as
    /// [`RunConfig::checkpoint_config`].
    pub fn check_resumed_architecture(&self, given: &LlarvaConfig) -> Result<()> {
        let saved = self.checkpoint_config()?;
        let json = |c: &LlarvaConfig| serde_json::to_value(c).unwrap_or_default();
        match first_difference(&json(given), &json(&saved), String::new()) {
            None => Ok(()),
            Some((field, given, kept)) => Err(ModelError::Config(format!(
                "--resume continues the checkpoint's architecture, but the given one has \
                 {field} {given} where the checkpoint's is {kept}; give the run's own --config \
                 (or leave it out), or start a new run"
            ))),
        }
    }

    /// Whether this run continues a checkpoint: [`RunConfig::resume`] is set and the output
    /// folder holds one (after [`RunConfig::prepare_out`], which puts back a checkpoint that
    /// an interrupted commit left aside).
    pub fn resumes(&self) -> bool {
        self.resume && self.checkpoint_dir().is_dir()
    }

    /// Takes over a trainer resumed from this run's checkpoint: its settings are checked
    /// ([`RunConfig::check_resumed`]) and its log is this run's, `OUT/train_log.jsonl`, wherever
    /// the run folder was when the checkpoint was written. A run folder can then be moved or
    /// copied and resumed, from any working directory, and writes only inside `out`.
    ///
    /// # Errors
    /// As [`RunConfig::check_resumed`].
    pub fn continue_in_out(&self, trainer: &mut llarva_nn::Trainer) -> Result<()> {
        self.check_resumed(trainer.config())?;
        trainer.set_log(Some(self.out.join(TRAIN_LOG)));
        Ok(())
    }

    /// Checks the settings of a resumed run against its checkpoint's trainer: a schedule or
    /// batch setting given for the resume (`max_steps`, `lr`, `warmup`, `batch_size`, `seed`)
    /// must be the checkpoint's, since the run continues the checkpoint's schedule and
    /// shuffle. None is ignored silently.
    ///
    /// # Errors
    /// [`ModelError::Config`] naming the setting, its value and the checkpoint's.
    pub fn check_resumed(&self, saved: &TrainConfig) -> Result<()> {
        let schedule = &saved.schedule;
        let differs = |name: &str, given: String, kept: String| Err(differs(name, given, kept));
        if let Some(steps) = self.max_steps.filter(|&s| s != schedule.total_steps) {
            return differs(
                "--max-steps",
                steps.to_string(),
                schedule.total_steps.to_string(),
            );
        }
        if let Some(lr) = self.lr.filter(|&lr| lr != schedule.peak) {
            return differs("--lr", lr.to_string(), schedule.peak.to_string());
        }
        if let Some(warmup) = self.warmup.filter(|&w| w != schedule.warmup_steps) {
            return differs(
                "--warmup",
                warmup.to_string(),
                schedule.warmup_steps.to_string(),
            );
        }
        if self.batch_size != saved.batch_size {
            return differs(
                "--batch-size",
                self.batch_size.to_string(),
                saved.batch_size.to_string(),
            );
        }
        if self.seed != saved.seed {
            return differs("--seed", self.seed.to_string(), saved.seed.to_string());
        }
        if self.max_grad_norm != saved.max_grad_norm {
            let norm = |n: Option<f64>| n.map_or("0 (none)".to_string(), |n| n.to_string());
            return differs(
                "--max-grad-norm",
                norm(self.max_grad_norm),
                norm(saved.max_grad_norm),
            );
        }
        Ok(())
    }

    /// Prepares the output folder: refuses to clobber a previous run unless
    /// [`RunConfig::overwrite`] (then removes its checkpoints, logs and curve). A resumed run
    /// gets back a checkpoint an interrupted commit left aside and its logs lose a torn last
    /// line; a resume with no checkpoint yet (a run stopped before its first) starts from the
    /// beginning, replacing that run's logs.
    ///
    /// # Errors
    /// [`ModelError::OutputOccupied`]; [`ModelError::Io`].
    pub fn prepare_out(&self) -> Result<()> {
        let out = &self.out;
        if self.resume {
            let ckpt = self.checkpoint_dir();
            if llarva_nn::recover_checkpoint(&ckpt)? {
                tracing::warn!(
                    "{}: the last checkpoint commit was interrupted; resuming from the one before",
                    ckpt.display()
                );
            }
            if ckpt.is_dir() {
                for log in [TRAIN_LOG, VAL_LOG] {
                    repair_log(&out.join(log))?;
                }
                return Ok(());
            }
            tracing::info!(
                "{}: no checkpoint to resume yet; starting from the beginning",
                out.display()
            );
        }
        let occupied = out
            .read_dir()
            .map(|mut entries| entries.next().is_some())
            .unwrap_or(false);
        if occupied {
            if !self.overwrite && !self.resume {
                return Err(ModelError::OutputOccupied { out: out.clone() });
            }
            for name in ["checkpoints", TRAIN_LOG, VAL_LOG, "loss_curve.png"] {
                let path = out.join(name);
                if path.is_dir() {
                    std::fs::remove_dir_all(&path).map_err(|e| ModelError::io(&path, e))?;
                } else if path.exists() {
                    std::fs::remove_file(&path).map_err(|e| ModelError::io(&path, e))?;
                }
            }
        }
        std::fs::create_dir_all(out).map_err(|e| ModelError::io(out, e))
    }

    /// The steps of a fresh run on `train_records` records: `max_steps`, else the epochs'
    /// count, at least 1.
    pub fn total_steps(&self, train_records: usize) -> usize {
        self.max_steps
            .unwrap_or(self.epochs * train_records.div_ceil(self.batch_size.max(1)))
            .max(1)
    }

    /// The schedule of a fresh run of `total` steps: `lr` (else `default_peak`), warmup as
    /// given (else 5% of the steps), cosine decay to a tenth.
    pub fn schedule(&self, total: usize, default_peak: f64) -> LrSchedule {
        LrSchedule {
            peak: self.lr.unwrap_or(default_peak),
            warmup_steps: self.warmup.unwrap_or(total / 20).clamp(1, total),
            total_steps: total,
            min_ratio: 0.1,
        }
    }
}

/// A resumed run's value of `flag`: the checkpoint's (else the one given), and a given one
/// that differs from it refused.
fn runs_own<T: PartialEq + std::fmt::Display>(
    flag: &str,
    (given, kept): (Option<T>, Option<T>),
) -> Result<Option<T>> {
    match (given, kept) {
        (Some(given), Some(kept)) if given != kept => Err(differs(flag, given, kept)),
        (given, kept) => Ok(kept.or(given)),
    }
}

/// The error of a resume that gives `name` as `given` where the checkpoint's is `kept`.
fn differs(name: &str, given: impl std::fmt::Display, kept: impl std::fmt::Display) -> ModelError {
    ModelError::Config(format!(
        "--resume continues the checkpoint's settings, but {name} is {given} where the \
         checkpoint's is {kept}; resume with {kept} (or leave it out), or start a new run"
    ))
}

/// The first setting (a dotted path) whose value differs between `a` and `b`, with both
/// values as JSON; `None` when they are the same.
fn first_difference(
    a: &serde_json::Value,
    b: &serde_json::Value,
    at: String,
) -> Option<(String, String, String)> {
    use serde_json::Value;
    match (a, b) {
        (Value::Object(x), Value::Object(y)) => {
            let mut keys: Vec<&String> = x.keys().chain(y.keys()).collect();
            keys.sort();
            keys.dedup();
            keys.into_iter().find_map(|k| {
                let path = if at.is_empty() {
                    k.clone()
                } else {
                    format!("{at}.{k}")
                };
                let none = Value::Null;
                first_difference(x.get(k).unwrap_or(&none), y.get(k).unwrap_or(&none), path)
            })
        }
        // serde_json may parse a number one unit in the last place off.
        (Value::Number(x), Value::Number(y))
            if x.as_f64()
                .zip(y.as_f64())
                .is_some_and(|(x, y)| (x - y).abs() <= 1e-12 * x.abs().max(1.0)) =>
        {
            None
        }
        _ if a == b => None,
        _ => Some((at, a.to_string(), b.to_string())),
    }
}

/// The configuration a name gives: `tiny` (llarva-tiny, the default model), `micro`
/// (seconds to train, for smoke tests), a preset name, or a `config.json` file.
///
/// # Errors
/// [`ModelError::Context`] naming the file or name.
pub fn named_config(name: &str) -> Result<LlarvaConfig> {
    let preset = match name {
        "tiny" => "llarva-tiny",
        "micro" => "llarva-micro",
        other => other,
    };
    if Path::new(preset).is_file() {
        return LlarvaConfig::from_file(preset).map_err(|e| e.context(preset.to_string()));
    }
    LlarvaConfig::preset(preset).map_err(|e| e.context(format!("{name:?}: not a preset or a file")))
}

/// `known` statistics, with those of the pairs of robot and control mode in `items` that it
/// lacks (fine-tuning on a robot the base never saw), their actions normalised as `scale` says;
/// a warning for each dimension whose data leave a known unit-range map
/// ([`NormStats::extended`]).
pub fn extend_stats(
    known: Option<&NormStats>,
    items: &[TrainingItem],
    scale: crate::ActionScale,
) -> NormStats {
    let fresh =
        NormStats::from_samples_scaled(items.iter().map(|i| (&i.instruction, &i.response)), scale);
    let (stats, gaps) = NormStats::extended(known, fresh);
    gaps.iter().for_each(|gap| tracing::warn!("{gap}"));
    stats
}

/// A model that a [`TrainingRun`] trains: it makes its examples from dataset items, with the
/// item's image decoded.
pub trait RunModel: Trainable {
    /// The example of a dataset record.
    ///
    /// # Errors
    /// When the record does not fit the model.
    fn example_of_record(&self, item: &TrainingItem, image: RgbImage) -> Result<Self::Example>;

    /// The example of a grounding question (by default, the model cannot learn one).
    ///
    /// # Errors
    /// [`ModelError::Data`] by default.
    fn example_of_grounding(
        &self,
        _item: &GroundingItem,
        _image: RgbImage,
    ) -> Result<Self::Example> {
        Err(ModelError::Data(
            "this model does not train on grounding questions".into(),
        ))
    }
}

fn record_examples<M: RunModel>(model: &M, items: &[&TrainingItem]) -> Result<Vec<M::Example>> {
    items
        .iter()
        .map(|item| {
            let image = item.image.read_rgb()?;
            model
                .example_of_record(item, image)
                .map_err(|e| e.context(format!("cannot make a training example of {}", item.image)))
        })
        .collect()
}

fn grounding_examples<M: RunModel>(model: &M, items: &[&GroundingItem]) -> Result<Vec<M::Example>> {
    items
        .iter()
        .map(|item| {
            let image = read_rgb(&item.image)?;
            model.example_of_grounding(item, image).map_err(|e| {
                e.context(format!(
                    "cannot make a grounding example of {}",
                    item.image.display()
                ))
            })
        })
        .collect()
}

/// Mean loss over at most `limit` validation records, spread over the held-out episodes
/// rather than the first episode's, in batches of `batch`; `None` with no records.
///
/// # Errors
/// As the model's examples and loss.
pub fn validation_loss<M: RunModel>(
    model: &M,
    val: &[TrainingItem],
    limit: usize,
    batch: usize,
) -> Result<Option<f32>> {
    if val.is_empty() || limit == 0 {
        return Ok(None);
    }
    let stride = (val.len() / limit).max(1);
    let chosen: Vec<&TrainingItem> = val.iter().step_by(stride).take(limit).collect();
    let (mut sum, mut count) = (0f64, 0usize);
    for chunk in chosen.chunks(batch.max(1)) {
        let examples = record_examples(model, chunk)?;
        let loss = Trainable::loss(model, &examples)?.to_scalar::<f32>()?;
        sum += f64::from(loss) * chunk.len() as f64;
        count += chunk.len();
    }
    Ok(Some((sum / count as f64) as f32))
}

/// Mixed into the seed of the grounding batches' shuffle.
const GROUNDING_SEED: u64 = 0x6772_6f75_6e64;

/// How many of the steps before `step` were grounding steps, with `share` of them spread
/// evenly.
pub fn grounding_steps(step: usize, share: f64) -> usize {
    (step as f64 * share).floor() as usize
}

/// `Some(k)` when step `step` is the `k`-th grounding step (the share of them spread evenly),
/// `None` when it trains on records.
pub fn grounding_step(step: usize, share: f64) -> Option<usize> {
    let k = grounding_steps(step, share);
    (share > 0.0 && grounding_steps(step + 1, share) > k).then_some(k)
}

/// What a run did (serialised, it is the record a run summary holds).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct RunOutcome {
    /// Records trained on.
    pub train_records: usize,
    /// Grounding questions co-trained on.
    #[serde(skip_serializing_if = "is_zero")]
    pub grounding_records: usize,
    /// Records held out.
    pub val_records: usize,
    /// Numbers the optimizer updates.
    pub trainable_parameters: usize,
    /// Steps done at the end.
    pub steps: usize,
    /// Records per step.
    pub batch_size: usize,
    /// The schedule's peak learning rate.
    pub peak_lr: f64,
    /// The loss of the last step taken.
    pub final_train_loss: Option<f32>,
    /// The last validation loss.
    pub final_val_loss: Option<f32>,
    /// Seconds this invocation trained.
    pub wall_time_s: f64,
    /// Training records per second of this invocation.
    pub samples_per_s: f64,
    /// The step a resumed run continued from.
    pub resumed_from_step: Option<usize>,
    /// The step this invocation started from.
    #[serde(skip)]
    pub first_step: usize,
    /// The run's total steps.
    #[serde(skip)]
    pub total_steps: usize,
    /// Whether it stopped at [`RunConfig::stop_after`], leaving a checkpoint and nothing
    /// else.
    #[serde(skip)]
    pub stopped_early: bool,
}

fn is_zero(count: &usize) -> bool {
    *count == 0
}

/// One run's data and settings; [`TrainingRun::run`] trains on them.
#[derive(Debug, Clone)]
pub struct TrainingRun<'a> {
    /// The settings.
    pub config: &'a RunConfig,
    /// The records trained on.
    pub train: &'a [TrainingItem],
    /// The held-out records.
    pub val: &'a [TrainingItem],
    /// Grounding questions co-trained on (none for most runs).
    pub grounding: &'a [GroundingItem],
    /// The share of steps whose batch is grounding questions, in (0, 1) when there are any.
    pub grounding_share: f64,
    /// Compute the validation loss also when stopping at [`RunConfig::stop_after`].
    pub validate_at_stop: bool,
}

impl TrainingRun<'_> {
    /// What the checkpoints record of the data, to refuse a resume on other data.
    pub fn run_data(&self) -> RunData {
        RunData {
            datasets: self.config.datasets.clone(),
            train_records: self.train.len(),
            val_records: self.val.len(),
            grounding_records: self.grounding.len(),
            val_fraction: Some(self.config.held_out_fraction()),
            checkpoint_every: Some(self.config.checkpoint_interval()),
            content: Some(data::content_digest(self.train, self.val, self.grounding)),
        }
    }

    /// Trains `model` with `trainer` from its step to the schedule's end (or
    /// [`RunConfig::stop_after`] steps), telling `observe` of each step and validation, in
    /// the one loop of every run ([`llarva_nn::run_steps`]). Every
    /// [`RunConfig::checkpoint_every`] steps and at the end: the validation loss (appended to
    /// `val_log.jsonl`) and a checkpoint with its [`RunData`].
    ///
    /// # Errors
    /// [`ModelError::Diverged`] when the loss is not finite; [`ModelError::Context`] naming
    /// the step or image at fault; as the checkpoint.
    pub fn run<M: RunModel>(
        &self,
        trainer: &mut Trainer,
        model: &M,
        observe: &mut dyn FnMut(&RunEvent),
    ) -> Result<RunOutcome> {
        let config = self.config;
        let settings = LoopSettings {
            checkpoint_dir: config.checkpoint_dir(),
            val_log: Some(config.out.join(VAL_LOG)),
            checkpoint_every: config.checkpoint_interval(),
            stop_after: config.stop_after,
            validate_at_stop: self.validate_at_stop,
        };
        let batches = RecordBatches {
            run: self,
            batch_size: trainer.config().batch_size,
            seed: trainer.config().seed,
        };
        // Whether it resumes, before the loop writes a checkpoint.
        let resumed = config.resumes();
        let done = run_steps(trainer, model, &batches, &settings, observe).map_err(from_loop)?;
        Ok(RunOutcome {
            train_records: self.train.len(),
            val_records: self.val.len(),
            grounding_records: self.grounding.len(),
            trainable_parameters: trainer.parameter_count(),
            first_step: done.first_step,
            steps: done.steps,
            total_steps: done.total_steps,
            batch_size: trainer.config().batch_size,
            peak_lr: trainer.config().schedule.peak,
            final_train_loss: done.final_train_loss,
            final_val_loss: done.final_val_loss,
            wall_time_s: done.wall_time_s,
            samples_per_s: done.samples_per_s,
            resumed_from_step: resumed.then_some(done.first_step),
            stopped_early: done.stopped_early,
        })
    }
}

/// The loop's error as the crate's: a divergence is [`ModelError::Diverged`], and a
/// [`ModelError`] the batches passed through the loop is itself again.
fn from_loop(e: NnError) -> ModelError {
    match e {
        NnError::Diverged {
            step,
            loss,
            peak_lr,
        } => ModelError::Diverged {
            step,
            loss,
            peak_lr,
        },
        NnError::Model(inner) => match inner.downcast::<ModelError>() {
            Ok(model) => *model,
            Err(other) => ModelError::Nn(NnError::Model(other)),
        },
        other => other.into(),
    }
}

/// A [`TrainingRun`]'s data as the loop draws it: record batches from the one seeded shuffle,
/// with the grounding steps interleaved at their share.
struct RecordBatches<'r, 'a> {
    run: &'r TrainingRun<'a>,
    batch_size: usize,
    seed: u64,
}

impl<M: RunModel> Batches<M> for RecordBatches<'_, '_> {
    fn train_len(&self) -> usize {
        self.run.train.len()
    }

    fn batch(&self, model: &M, step: usize) -> llarva_nn::Result<Vec<M::Example>> {
        let run = self.run;
        let share = if run.grounding.is_empty() {
            0.0
        } else {
            run.grounding_share
        };
        let made = match grounding_step(step, share) {
            Some(index) => {
                let chosen: Vec<&GroundingItem> = batch_indices(
                    run.grounding.len(),
                    self.batch_size,
                    self.seed ^ GROUNDING_SEED,
                    index,
                )
                .into_iter()
                .map(|i| &run.grounding[i])
                .collect();
                grounding_examples(model, &chosen)
            }
            None => {
                let record_step = step - grounding_steps(step, share);
                let chosen: Vec<&TrainingItem> =
                    batch_indices(run.train.len(), self.batch_size, self.seed, record_step)
                        .into_iter()
                        .map(|i| &run.train[i])
                        .collect();
                record_examples(model, &chosen)
            }
        };
        made.map_err(NnError::model)
    }

    fn validation_loss(&self, model: &M) -> llarva_nn::Result<Option<f32>> {
        validation_loss(
            model,
            self.run.val,
            self.run.config.val_records,
            self.batch_size,
        )
        .map_err(NnError::model)
    }

    fn record(&self) -> RunData {
        self.run.run_data()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn grounding_steps_are_spread_evenly_and_numbered() {
        let steps: Vec<Option<usize>> = (0..8).map(|s| grounding_step(s, 0.5)).collect();
        assert_eq!(
            steps,
            [None, Some(0), None, Some(1), None, Some(2), None, Some(3)]
        );
        let quarter: Vec<usize> = (0..12)
            .filter(|s| grounding_step(*s, 0.25).is_some())
            .collect();
        assert_eq!(quarter, [3, 7, 11]);
        // Record steps are numbered without gaps between the grounding ones.
        let records: Vec<usize> = (0..12)
            .filter(|s| grounding_step(*s, 0.25).is_none())
            .map(|s| s - grounding_steps(s, 0.25))
            .collect();
        assert_eq!(records, (0..9).collect::<Vec<_>>());
        assert!((0..10).all(|s| grounding_step(s, 0.0).is_none()));
    }

    #[test]
    fn the_output_folder_is_not_clobbered_unless_asked() {
        let dir = tempfile::tempdir().unwrap_or_else(|e| panic!("{e}"));
        let out = dir.path().join("out");
        let config = RunConfig {
            out: out.clone(),
            ..RunConfig::default()
        };
        assert!(config.prepare_out().is_ok());
        std::fs::write(out.join(TRAIN_LOG), "{}").unwrap_or_else(|e| panic!("{e}"));
        let refused = config.prepare_out().err().map(|e| e.to_string());
        assert!(refused.is_some_and(|m| m.contains("not empty")));
        let overwrite = RunConfig {
            overwrite: true,
            ..config.clone()
        };
        assert!(overwrite.prepare_out().is_ok());
        assert!(!out.join(TRAIN_LOG).exists());
        let resume = RunConfig {
            resume: true,
            ..config
        };
        // No checkpoint yet: the resume starts from the beginning.
        assert!(resume.prepare_out().is_ok());
        assert!(!resume.resumes());
        // A commit killed between its renames left the previous checkpoint aside: it is put
        // back, and the run resumes from it.
        let aside = out.join("checkpoints/.last.old");
        std::fs::create_dir_all(&aside).unwrap_or_else(|e| panic!("{e}"));
        assert!(resume.prepare_out().is_ok());
        assert!(resume.resumes() && !aside.exists());
    }

    #[test]
    fn the_schedule_defaults_follow_the_run() {
        let config = RunConfig {
            batch_size: 4,
            epochs: 2,
            ..RunConfig::default()
        };
        assert_eq!(config.total_steps(10), 6);
        assert_eq!(config.total_steps(0), 1);
        let schedule = config.schedule(100, 1e-3);
        assert_eq!((schedule.peak, schedule.warmup_steps), (1e-3, 5));
        assert!(RunConfig {
            val_fraction: Some(1.0),
            ..RunConfig::default()
        }
        .validate()
        .is_err());
    }

    /// Zero steps and learning rates that are not a positive number are refused by name
    /// (issue 42): `max_steps` 0 ran one step, `stop_after` 0 was ignored, a negative `lr`
    /// trained.
    #[test]
    fn zero_steps_and_bad_learning_rates_are_refused_by_name() {
        let refused = |config: RunConfig, name: &str| {
            let err = config.validate().unwrap_err().to_string();
            assert!(err.contains(name), "{err}");
        };
        let run = RunConfig::default;
        refused(RunConfig { epochs: 0, ..run() }, "epochs");
        refused(
            RunConfig {
                max_steps: Some(0),
                ..run()
            },
            "max_steps",
        );
        refused(
            RunConfig {
                stop_after: Some(0),
                ..run()
            },
            "stop_after",
        );
        for lr in [-1.0, 0.0, f64::NAN, f64::INFINITY] {
            refused(
                RunConfig {
                    lr: Some(lr),
                    ..run()
                },
                "lr",
            );
            refused(
                RunConfig {
                    max_grad_norm: Some(lr),
                    ..run()
                },
                "max_grad_norm",
            );
        }
        assert!(RunConfig {
            max_steps: Some(1),
            stop_after: Some(1),
            lr: Some(1e-4),
            ..run()
        }
        .validate()
        .is_ok());
    }
}
