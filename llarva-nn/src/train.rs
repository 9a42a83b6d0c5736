//! Instruction tuning: AdamW on the trainable variables, linear warmup then cosine decay,
//! global gradient-norm clipping on the `GradStore`, gradient accumulation, padded batches,
//! image augmentation, checkpoints every N steps with `resume`, and a JSON Lines metrics log.
//!
//! What is trained is what the model holds as variables: every weight after
//! [`Llarva::random`] with `trainable` (step 1, pre-training the tiny model), or the LoRA
//! adapter and projector after [`Llarva::with_new_adapter`] (step 2, base frozen). The
//! [`Trainer`] works on anything [`Trainable`]: [`Llarva`], and [`crate::ImageBc`] (vision
//! pre-training and the image-only baseline) with the same optimizer and checkpoints.
//!
//! Reproducibility: the shuffle of epoch e, the augmentation and dropout of step s are drawn
//! from generators seeded by (seed, e) and (seed, s), and the optimizer's moments are saved with
//! each checkpoint, so a resumed run continues the same loss curve.
use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};

use candle_core::{backprop::GradStore, Tensor, TensorId, Var};
use serde::{Deserialize, Serialize};

use crate::checkpoint::{read_safetensors, write_atomic};
use crate::error::{NnError, Result};
use crate::params::SplitMix64;
use crate::preprocess::Augment;

/// What a [`Trainer`] trains: named variables, a loss over a batch of examples, and a way to
/// save the current weights. `llarva_model::Llarva` is one; `llarva_model::ImageBc` (the vision pre-training
/// and the image-only baseline) is another.
pub trait Trainable {
    /// One training example.
    type Example: Clone;

    /// The variables an optimizer should update, by name (the names key the saved moments).
    fn named_trainable_vars(&self) -> Vec<(String, Var)>;

    /// The mean loss over `batch`, differentiable with respect to the variables.
    ///
    /// # Errors
    /// As the model's loss.
    fn loss(&self, batch: &[Self::Example]) -> Result<Tensor>;

    /// `example` with its image augmented (by default, unchanged).
    ///
    /// # Errors
    /// When the augmented image cannot be preprocessed.
    fn augment(
        &self,
        example: &Self::Example,
        _augment: &Augment,
        _rng: &mut SplitMix64,
    ) -> Result<Self::Example> {
        Ok(example.clone())
    }

    /// Switches dropout on for one step, seeded by `seed`, or off again (by default, nothing).
    fn set_training(&self, _seed: u64, _training: bool) {}

    /// Tells the model which name prefixes the optimizer skips (the trainer's
    /// [`TrainConfig::frozen`], before every step), so that it can stop the backward pass
    /// where nothing beyond needs a gradient (by default, nothing).
    fn set_frozen(&self, _prefixes: &[String]) {}

    /// Saves the weights to `dir` in the model's own format.
    ///
    /// # Errors
    /// [`NnError::Io`] naming the file.
    fn save_to(&self, dir: &Path) -> Result<()>;
}

/// Linear warmup from 0 to `peak` over `warmup_steps`, then cosine decay to
/// `peak * min_ratio` at `total_steps`.
///
/// ```
/// use llarva_nn::LrSchedule;
/// let s = LrSchedule { peak: 1e-3, warmup_steps: 10, total_steps: 110, min_ratio: 0.0 };
/// assert_eq!(s.at(0), 1e-4);
/// assert_eq!(s.at(9), 1e-3);
/// assert!((s.at(60) - 5e-4).abs() < 1e-9);
/// assert!(s.at(110) < 1e-12);
/// ```
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct LrSchedule {
    /// The learning rate after warmup.
    pub peak: f64,
    /// Steps of linear warmup.
    pub warmup_steps: usize,
    /// The step at which the cosine reaches its minimum.
    pub total_steps: usize,
    /// The final learning rate as a fraction of `peak`.
    pub min_ratio: f64,
}

impl LrSchedule {
    /// The learning rate of step `step` (0-based).
    pub fn at(&self, step: usize) -> f64 {
        if step < self.warmup_steps {
            return self.peak * (step + 1) as f64 / self.warmup_steps as f64;
        }
        let span = self.total_steps.saturating_sub(self.warmup_steps).max(1) as f64;
        let progress = ((step - self.warmup_steps) as f64 / span).min(1.0);
        let cosine = 0.5 * (1.0 + (std::f64::consts::PI * progress).cos());
        self.peak * (self.min_ratio + (1.0 - self.min_ratio) * cosine)
    }
}

/// Training hyper-parameters.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrainConfig {
    /// The learning-rate schedule.
    pub schedule: LrSchedule,
    /// AdamW's decoupled weight decay.
    pub weight_decay: f64,
    /// AdamW's first-moment decay.
    pub beta1: f64,
    /// AdamW's second-moment decay.
    pub beta2: f64,
    /// AdamW's epsilon.
    pub eps: f64,
    /// Clip the global gradient norm to this, if set.
    pub max_grad_norm: Option<f64>,
    /// Examples per optimizer step.
    pub batch_size: usize,
    /// Micro-batches per step, whose gradients are summed before the update.
    pub grad_accum: usize,
    /// Seed of the shuffle, the augmentation and dropout.
    pub seed: u64,
    /// Augmentation of examples that kept their camera image (on by default; `None` turns it
    /// off).
    pub augment: Option<Augment>,
    /// Append one JSON line of metrics per step here, if set.
    pub log: Option<PathBuf>,
    /// Write a checkpoint to `checkpoint_dir` every this many steps (and at the end of
    /// [`Trainer::fit`]), if set.
    pub checkpoint_every: Option<usize>,
    /// Where checkpoints go: `<dir>/last` holds the latest.
    pub checkpoint_dir: Option<PathBuf>,
    /// Name prefixes of variables the optimizer leaves as they are, such as
    /// `"vision_tower."` to keep a pre-trained encoder fixed while the rest learns (LLaVA's
    /// recipe with its CLIP encoder). Each prefix must match at least one variable.
    #[serde(default)]
    pub frozen: Vec<String>,
}

impl Default for TrainConfig {
    fn default() -> Self {
        TrainConfig {
            schedule: LrSchedule {
                peak: 1e-3,
                warmup_steps: 20,
                total_steps: 1000,
                min_ratio: 0.1,
            },
            weight_decay: 0.0,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
            max_grad_norm: Some(1.0),
            batch_size: 8,
            grad_accum: 1,
            seed: 0,
            augment: Some(Augment::default()),
            log: None,
            checkpoint_every: None,
            checkpoint_dir: None,
            frozen: Vec::new(),
        }
    }
}

/// What one optimizer step did.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct StepReport {
    /// The step, 0-based.
    pub step: usize,
    /// Mean loss over the step's examples.
    pub loss: f32,
    /// The global gradient norm before clipping.
    pub grad_norm: f32,
    /// The learning rate used.
    pub lr: f64,
}

/// The trainer's state file next to a checkpoint.
#[derive(Debug, Clone, Serialize, Deserialize)]
struct TrainerState {
    step: usize,
    config: TrainConfig,
    /// Whether the config's paths (`log`, `checkpoint_dir`) are relative to the checkpoint's
    /// [`run_folder`]; checkpoints written before recorded them as given, relative to the
    /// working directory of the run's first invocation.
    #[serde(default)]
    paths_in_run: bool,
}

/// The run folder of the checkpoint folder `checkpoint`: the folder two levels up (`OUT` for
/// a run's `OUT/checkpoints/last`; for [`Trainer::fit`]'s `<checkpoint_dir>/last`, the folder
/// holding `checkpoint_dir`). The paths a checkpoint records (the log, the checkpoint folder)
/// are relative to it when they lie inside it, so a run folder moved or copied resumes where
/// it is now, from any working directory, and writes nothing where it was.
pub fn run_folder(checkpoint: &Path) -> PathBuf {
    match checkpoint.parent().and_then(Path::parent) {
        Some(run) => run.to_path_buf(),
        None => checkpoint.join("..").join(".."),
    }
}

/// `path` as a checkpoint in `run` records it: relative to `run` when it lies inside it,
/// else absolute (never relative to the working directory).
fn recorded(path: &Path, run: &Path) -> PathBuf {
    match path.strip_prefix(run) {
        Ok(inside)
            if inside
                .components()
                .all(|c| matches!(c, std::path::Component::Normal(_))) =>
        {
            inside.to_path_buf()
        }
        _ => std::path::absolute(path).unwrap_or_else(|_| path.to_path_buf()),
    }
}

const STATE_FILE: &str = "trainer_state.json";
const OPTIMIZER_FILE: &str = "optimizer.safetensors";

/// AdamW (Loshchilov & Hutter, 2019) over named variables, with moments that can be saved.
#[derive(Debug)]
struct AdamW {
    vars: Vec<(String, Var)>,
    first: HashMap<String, Tensor>,
    second: HashMap<String, Tensor>,
    t: usize,
}

impl AdamW {
    /// One step over every variable with a gradient, the gradients multiplied by
    /// `grad_scale` (clipping) on the fly; in place over the raw buffers
    /// ([`llarva_kernels::fused::adamw_step`]).
    fn step(&mut self, grads: &GradStore, lr: f64, grad_scale: f64, c: &TrainConfig) -> Result<()> {
        self.t += 1;
        let hyper = llarva_kernels::fused::AdamWStep {
            lr,
            beta1: c.beta1,
            beta2: c.beta2,
            eps: c.eps,
            weight_decay: c.weight_decay,
            t: self.t,
            grad_scale,
        };
        for (name, var) in &self.vars {
            let Some(g) = grads.get(var.as_tensor()) else {
                continue;
            };
            let param = var.as_tensor();
            let m = match self.first.get(name) {
                Some(m) => m.clone(),
                None => {
                    let m = param.zeros_like()?;
                    self.first.insert(name.clone(), m.clone());
                    m
                }
            };
            let v = match self.second.get(name) {
                Some(v) => v.clone(),
                None => {
                    let v = param.zeros_like()?;
                    self.second.insert(name.clone(), v.clone());
                    v
                }
            };
            llarva_kernels::fused::adamw_step(param, &m, &v, g, &hyper)?;
        }
        Ok(())
    }
}

/// The indices of the examples of step `step` among `len`, `batch_size` at a time: every
/// epoch is a fresh seeded permutation of all `len`, cut into batches, so each example comes
/// once per epoch (the last batch of an epoch may be smaller). The one shuffle of the crate:
/// [`Trainer::fit`] and the training runs of the model crates all draw their batches from it.
///
/// ```
/// let mut seen: Vec<usize> = (0..3).flat_map(|s| llarva_nn::batch_indices(10, 4, 7, s)).collect();
/// seen.sort();
/// assert_eq!(seen, (0..10).collect::<Vec<_>>());
/// ```
pub fn batch_indices(len: usize, batch_size: usize, seed: u64, step: usize) -> Vec<usize> {
    let batch_size = batch_size.max(1);
    let per_epoch = len.div_ceil(batch_size).max(1);
    let (epoch, index) = (step / per_epoch, step % per_epoch);
    let mut order: Vec<usize> = (0..len).collect();
    let mut rng = SplitMix64::new(seed ^ (epoch as u64).wrapping_mul(0x2545_F491));
    for i in (1..order.len()).rev() {
        let j = (rng.next_u64() % (i as u64 + 1)) as usize;
        order.swap(i, j);
    }
    order
        .chunks(batch_size)
        .nth(index)
        .map(<[usize]>::to_vec)
        .unwrap_or_default()
}

/// An optimizer over a model's trainable variables.
///
/// ```no_run
/// use llarva_nn::{TrainConfig, Trainable, Trainer};
/// # fn run<M: Trainable>(model: &M, examples: &[M::Example]) -> llarva_nn::Result<()> {
/// let mut trainer = Trainer::new(model, TrainConfig::default())?;
/// let losses = trainer.fit(model, examples, 3)?;
/// println!("{} steps, last loss {:?}", losses.len(), losses.last());
/// # Ok(()) }
/// ```
#[derive(Debug)]
pub struct Trainer {
    optimizer: AdamW,
    config: TrainConfig,
    step: usize,
}

impl Trainer {
    /// An AdamW optimizer over `model`'s trainable variables.
    ///
    /// # Errors
    /// [`NnError::Config`] when the model has nothing to train or the batch settings are
    /// inconsistent.
    pub fn new(model: &impl Trainable, config: TrainConfig) -> Result<Trainer> {
        let mut vars = model.named_trainable_vars();
        if vars.is_empty() {
            return Err(NnError::Config(
                "the model has no trainable variables: load it trainable or add an adapter".into(),
            ));
        }
        for prefix in &config.frozen {
            if !vars
                .iter()
                .any(|(name, _)| name.starts_with(prefix.as_str()))
            {
                return Err(NnError::Config(format!(
                    "no trainable variable's name starts with the frozen prefix {prefix:?}"
                )));
            }
        }
        vars.retain(|(name, _)| !config.frozen.iter().any(|p| name.starts_with(p.as_str())));
        if vars.is_empty() {
            return Err(NnError::Config(format!(
                "the frozen prefixes {:?} leave nothing to train",
                config.frozen
            )));
        }
        if config.batch_size == 0 || config.grad_accum == 0 {
            return Err(NnError::Config(
                "batch_size and grad_accum must be at least 1".into(),
            ));
        }
        if config.checkpoint_every.is_some() && config.checkpoint_dir.is_none() {
            return Err(NnError::Config(
                "checkpoint_every needs a checkpoint_dir".into(),
            ));
        }
        Ok(Trainer {
            optimizer: AdamW {
                vars,
                first: HashMap::new(),
                second: HashMap::new(),
                t: 0,
            },
            config,
            step: 0,
        })
    }

    /// Steps taken so far.
    pub fn steps(&self) -> usize {
        self.step
    }

    /// How many numbers the optimizer updates (the trainable variables less the frozen ones).
    pub fn parameter_count(&self) -> usize {
        self.optimizer
            .vars
            .iter()
            .map(|(_, v)| v.as_tensor().elem_count())
            .sum()
    }

    /// The configuration.
    pub fn config(&self) -> &TrainConfig {
        &self.config
    }

    /// Where each step's line is appended from now on ([`TrainConfig::log`]; `None`: nowhere).
    /// A resumed run points it into its own folder: the path its checkpoint recorded is where
    /// the log was when the run started, which a moved or copied run folder no longer is.
    pub fn set_log(&mut self, log: Option<std::path::PathBuf>) {
        self.config.log = log;
    }

    /// One optimizer step on `batch`: augmented, split into `grad_accum` micro-batches whose
    /// gradients are summed (each loss weighted by its share of the batch), clipped, applied.
    ///
    /// # Errors
    /// [`NnError::Data`] for an empty batch; tensor errors.
    pub fn step<M: Trainable>(&mut self, model: &M, batch: &[M::Example]) -> Result<StepReport> {
        if batch.is_empty() {
            return Err(NnError::Data("empty batch".into()));
        }
        let batch = self.augment(model, batch)?;
        model.set_frozen(&self.config.frozen);
        model.set_training(
            self.config.seed ^ (self.step as u64).wrapping_mul(0x9E37_79B9),
            true,
        );
        let result = self.accumulate(model, &batch);
        model.set_training(0, false);
        let (grads, loss) = result?;
        let (grad_norm, grad_scale) = self.clip(&grads)?;
        let lr = self.config.schedule.at(self.step);
        self.optimizer.step(&grads, lr, grad_scale, &self.config)?;
        let report = StepReport {
            step: self.step,
            loss,
            grad_norm,
            lr,
        };
        self.step += 1;
        if let Some(path) = &self.config.log {
            crate::logs::append_json_line(path, &report)?;
        }
        Ok(report)
    }

    fn augment<M: Trainable>(&self, model: &M, batch: &[M::Example]) -> Result<Vec<M::Example>> {
        let Some(augment) = self.config.augment else {
            return Ok(batch.to_vec());
        };
        let mut rng = SplitMix64::new(self.config.seed ^ 0xA5A5 ^ ((self.step as u64) << 20));
        batch
            .iter()
            .map(|example| model.augment(example, &augment, &mut rng))
            .collect()
    }

    fn accumulate<M: Trainable>(
        &self,
        model: &M,
        batch: &[M::Example],
    ) -> Result<(GradStore, f32)> {
        let micro = batch
            .len()
            .div_ceil(self.config.grad_accum.min(batch.len()));
        let mut store: Option<GradStore> = None;
        let mut sums: HashMap<TensorId, Tensor> = HashMap::new();
        let mut loss_sum = 0f32;
        for chunk in batch.chunks(micro) {
            let weight = chunk.len() as f64 / batch.len() as f64;
            let loss = (model.loss(chunk)? * weight)?;
            loss_sum += loss.to_scalar::<f32>()?;
            let grads = loss.backward()?;
            for (_, var) in &self.optimizer.vars {
                if let Some(g) = grads.get(var.as_tensor()) {
                    let id = var.as_tensor().id();
                    let total = match sums.remove(&id) {
                        Some(prev) => (prev + g)?,
                        None => g.clone(),
                    };
                    sums.insert(id, total);
                }
            }
            store = Some(grads);
        }
        let mut grads = store.ok_or_else(|| NnError::Data("the batch gave no gradients".into()))?;
        for (_, var) in &self.optimizer.vars {
            if let Some(sum) = sums.remove(&var.as_tensor().id()) {
                grads.insert(var.as_tensor(), sum);
            }
        }
        Ok((grads, loss_sum))
    }

    /// The global gradient norm, and the factor that brings it to at most `max_grad_norm`
    /// (applied by the optimizer as it reads the gradients).
    fn clip(&self, grads: &GradStore) -> Result<(f32, f64)> {
        let mut total = 0f64;
        for (_, var) in &self.optimizer.vars {
            if let Some(g) = grads.get(var.as_tensor()) {
                total += f64::from(g.sqr()?.sum_all()?.to_scalar::<f32>()?);
            }
        }
        let norm = total.sqrt();
        let scale = match self.config.max_grad_norm {
            Some(max) if norm > max && norm.is_finite() => max / norm,
            _ => 1.0,
        };
        Ok((norm as f32, scale))
    }

    /// The examples of step `step` under the seeded per-epoch shuffle ([`batch_indices`]
    /// with the config's batch size and seed).
    pub fn batch_indices(&self, len: usize, step: usize) -> Vec<usize> {
        batch_indices(len, self.config.batch_size, self.config.seed, step)
    }

    /// Trains until `epochs` passes over `examples` are done (continuing from the trainer's
    /// step after [`Trainer::resume_for`]), shuffled with the config's seed, in batches of
    /// `batch_size`. Writes checkpoints as configured. Returns the loss of each step taken.
    ///
    /// # Errors
    /// As [`Trainer::step`] and [`Trainer::save_checkpoint`].
    pub fn fit<M: Trainable>(
        &mut self,
        model: &M,
        examples: &[M::Example],
        epochs: usize,
    ) -> Result<Vec<f32>> {
        if examples.is_empty() {
            return Err(NnError::Data("no training examples".into()));
        }
        let total = epochs * examples.len().div_ceil(self.config.batch_size);
        let mut losses = Vec::new();
        while self.step < total {
            let batch: Vec<M::Example> = self
                .batch_indices(examples.len(), self.step)
                .into_iter()
                .map(|i| examples[i].clone())
                .collect();
            losses.push(self.step(model, &batch)?.loss);
            if let (Some(every), Some(dir)) =
                (self.config.checkpoint_every, &self.config.checkpoint_dir)
            {
                if self.step.is_multiple_of(every) || self.step == total {
                    self.save_checkpoint(model, &dir.join("last"))?;
                }
            }
        }
        Ok(losses)
    }

    /// Saves the model and the trainer's state (step, config, AdamW moments) to `dir`,
    /// replacing what was there only once the new checkpoint is complete.
    ///
    /// # Errors
    /// [`NnError::Io`] naming the file.
    pub fn save_checkpoint(&self, model: &impl Trainable, dir: &Path) -> Result<()> {
        self.save_checkpoint_with(model, dir, &[])
    }

    /// [`Trainer::save_checkpoint`] with more files in the checkpoint (`(name, bytes)`),
    /// committed with it in the same step: a reader (and a resume after a kill) sees all of
    /// them from the same checkpoint or none.
    ///
    /// # Errors
    /// [`NnError::Io`] naming the file or folder.
    pub fn save_checkpoint_with(
        &self,
        model: &impl Trainable,
        dir: &Path,
        extra: &[(&str, &[u8])],
    ) -> Result<()> {
        let staging = crate::checkpoint::sibling(dir, "partial");
        if staging.exists() {
            std::fs::remove_dir_all(&staging).map_err(|e| NnError::io(&staging, e))?;
        }
        // A write that fails (a full disk, a file-size limit) takes the staging folder with
        // it: the previous checkpoint stays the run's, and nothing half-written is left.
        self.stage_checkpoint(model, dir, &staging, extra)
            .inspect_err(|_| {
                let _ = std::fs::remove_dir_all(&staging);
            })?;
        crate::checkpoint::commit_dir(&staging, dir)
    }

    /// Writes every file of a checkpoint of `dir` into `staging` (see
    /// [`Trainer::save_checkpoint_with`]).
    fn stage_checkpoint(
        &self,
        model: &impl Trainable,
        dir: &Path,
        staging: &Path,
        extra: &[(&str, &[u8])],
    ) -> Result<()> {
        model.save_to(staging)?;
        let mut moments = BTreeMap::new();
        for (k, v) in &self.optimizer.first {
            moments.insert(format!("first.{k}"), v.detach());
        }
        for (k, v) in &self.optimizer.second {
            moments.insert(format!("second.{k}"), v.detach());
        }
        let path = staging.join(OPTIMIZER_FILE);
        let map: HashMap<String, Tensor> = moments.into_iter().collect();
        let bytes = safetensors::serialize(map.iter().map(|(k, v)| (k.as_str(), v)), None)
            .map_err(|e| {
                NnError::io(
                    &path,
                    std::io::Error::new(std::io::ErrorKind::InvalidData, e.to_string()),
                )
            })?;
        write_atomic(&path, &bytes)?;
        let run = run_folder(dir);
        let mut config = self.config.clone();
        config.log = config.log.map(|p| recorded(&p, &run));
        config.checkpoint_dir = config.checkpoint_dir.map(|p| recorded(&p, &run));
        let state = TrainerState {
            step: self.step,
            config,
            paths_in_run: true,
        };
        let state_path = staging.join(STATE_FILE);
        let text = serde_json::to_string_pretty(&state).map_err(|source| NnError::Json {
            path: state_path.clone(),
            source,
        })?;
        write_atomic(&state_path, text.as_bytes())?;
        for (name, bytes) in extra {
            write_atomic(&staging.join(name), bytes)?;
        }
        Ok(())
    }

    /// The trainer state saved in `dir` by [`Trainer::save_checkpoint`] (step, config, AdamW
    /// moments), for `model` loaded from the same checkpoint by its own loader. The log and
    /// checkpoint folder it recorded inside its [`run_folder`] are resolved against the run
    /// folder `dir` is in now; a checkpoint written before that rule gives them back as it
    /// recorded them, which a caller that knows its run folder replaces ([`Trainer::set_log`]).
    ///
    /// # Errors
    /// [`NnError::Io`] or [`NnError::Json`] naming the trainer's files.
    pub fn resume_for(
        model: &impl Trainable,
        dir: &Path,
        device: &candle_core::Device,
    ) -> Result<Trainer> {
        let state_path = dir.join(STATE_FILE);
        // A run folder may be copied from anywhere: a regular file under the JSON cap only.
        let text = crate::read_text_capped(&state_path, crate::MAX_JSON_BYTES)?;
        let mut state: TrainerState =
            serde_json::from_str(&text).map_err(|source| NnError::Json {
                path: state_path.clone(),
                source,
            })?;
        if state.paths_in_run {
            let run = run_folder(dir);
            let config = &mut state.config;
            config.log = config.log.take().map(|p| run.join(p));
            config.checkpoint_dir = config.checkpoint_dir.take().map(|p| run.join(p));
        }
        let mut trainer = Trainer::new(model, state.config)?;
        trainer.step = state.step;
        trainer.optimizer.t = state.step;
        for (k, v) in read_safetensors(&dir.join(OPTIMIZER_FILE), device)? {
            if let Some(name) = k.strip_prefix("first.") {
                trainer.optimizer.first.insert(name.to_string(), v.copy()?);
            } else if let Some(name) = k.strip_prefix("second.") {
                trainer.optimizer.second.insert(name.to_string(), v.copy()?);
            }
        }
        Ok(trainer)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn batches_cover_each_epoch_once() {
        for (len, batch) in [(10usize, 4usize), (12, 3), (1, 8), (7, 7)] {
            let per_epoch = len.div_ceil(batch);
            for epoch in 0..3 {
                let mut seen: Vec<usize> = (epoch * per_epoch..(epoch + 1) * per_epoch)
                    .flat_map(|s| batch_indices(len, batch, 7, s))
                    .collect();
                seen.sort();
                assert_eq!(seen, (0..len).collect::<Vec<_>>(), "{len} by {batch}");
            }
        }
        assert_ne!(batch_indices(10, 4, 7, 0), batch_indices(10, 4, 7, 3));
        assert_eq!(batch_indices(10, 4, 7, 5), batch_indices(10, 4, 7, 5));
        assert_ne!(batch_indices(40, 4, 7, 0), batch_indices(40, 4, 8, 0));
    }
}
