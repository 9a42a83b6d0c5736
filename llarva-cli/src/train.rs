//! `llarva pretrain` and `llarva fine-tune`: the paper's two training steps.
//!
//! Step 1 trains every weight of a fresh model on a mix of robots, control modes and tasks;
//! step 2 freezes that base and trains a LoRA adapter (and the projector) on the downstream
//! task(s). Both read LLaVA-format datasets (as `llarva demos` writes them), hold out a few
//! whole episodes for a validation loss, checkpoint every N steps to `OUT/checkpoints/last`
//! (so `--resume` continues the same run after an interruption), log one JSON line per step
//! to `OUT/train_log.jsonl`, and draw `OUT/loss_curve.png` at the end.
//!
//! Images are decoded batch by batch rather than held in memory, so a data set of any size
//! trains in constant memory.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{bail, Context};
use candle_core::Device;
use clap::Args;
use llarva_model::{
    Augment, Config, Llarva, LoraConfig, LrSchedule, NormStats, SplitMix64, Tokenizer, TrainConfig,
    TrainExample, Trainable, Trainer, VISION_TOWER,
};
use llarva_prompt::{read_dataset, Grounding, Instruction, Response};

use crate::dataset::{read_grounding_items, GroundingItem};
use serde::{Deserialize, Serialize};

use crate::plot::{self, Curve};
use crate::spec::PromptSpec;

/// Options shared by both training steps.
#[derive(Debug, Clone, Args)]
pub struct CommonArgs {
    /// Dataset files (LLaVA JSON or JSON Lines, as `llarva demos` writes); images are read
    /// relative to each file's folder.
    #[arg(long, required = true, num_args = 1.., value_name = "DATASET")]
    pub data: Vec<PathBuf>,
    /// The output folder.
    #[arg(long)]
    pub out: PathBuf,
    /// Passes over the training records.
    #[arg(long, default_value_t = 3)]
    pub epochs: usize,
    /// Stop after this many optimizer steps in all (instead of the epochs' count).
    #[arg(long)]
    pub max_steps: Option<usize>,
    /// Peak learning rate (default: 1e-3 for pretrain, 5e-4 for fine-tune).
    #[arg(long)]
    pub lr: Option<f64>,
    /// Records per optimizer step.
    #[arg(long, default_value_t = 8)]
    pub batch_size: usize,
    /// Warmup steps (default: 5% of the steps).
    #[arg(long)]
    pub warmup: Option<usize>,
    /// Seed of the initialisation, the split, the shuffle, augmentation and dropout.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Write a checkpoint (and compute the validation loss) every this many steps.
    #[arg(long, default_value_t = 200)]
    pub checkpoint_every: usize,
    /// Share of the episodes held out for the validation loss (0 turns it off).
    #[arg(long, default_value_t = 0.05)]
    pub val_fraction: f64,
    /// Validation records used at each evaluation (the first ones of the held-out episodes).
    #[arg(long, default_value_t = 64)]
    pub val_records: usize,
    /// Train without image augmentation (by default, brightness and contrast jitter).
    #[arg(long)]
    pub no_augment: bool,
    /// Stop after this many steps of this invocation, leaving a checkpoint to `--resume` from
    /// (for job slots with a time limit).
    #[arg(long, value_name = "STEPS")]
    pub stop_after: Option<usize>,
    /// Continue the run whose checkpoint is in `OUT/checkpoints/last`.
    #[arg(long, conflicts_with = "overwrite")]
    pub resume: bool,
    /// Replace what `OUT` holds.
    #[arg(long)]
    pub overwrite: bool,
    /// Print a JSON summary instead of text.
    #[arg(long)]
    pub json: bool,
}

/// Step 1: pre-train every weight of a new model.
#[derive(Debug, Args)]
pub struct PretrainArgs {
    #[command(flatten)]
    common: CommonArgs,
    /// The architecture: `tiny` (llarva-tiny, the default model), `micro` (seconds to train,
    /// for smoke tests), a preset name, or a `config.json` file.
    #[arg(long, default_value = "tiny")]
    config: String,
    /// Which part of the answer the model writes first, overriding the config's: the trace
    /// (plans before acting, the paper's order) or the actions (inference can stop after them).
    #[arg(long, value_enum)]
    answer_order: Option<OrderArg>,
    /// Start the vision tower from a pre-trained encoder: a folder written by
    /// `llarva image-bc --trace-only` (or any model folder, or `.safetensors` file, with the
    /// same `vision_config`'s `vision_tower.*` weights).
    #[arg(long, value_name = "DIR|FILE")]
    vision_init: Option<PathBuf>,
    /// Keep the `--vision-init` encoder fixed: only the projector and the decoder learn, as
    /// LLaVA trains on top of its CLIP encoder.
    #[arg(long, requires = "vision_init")]
    freeze_vision: bool,
    /// Weight of the decoder's pointing loss, overriding the config's: the first answer
    /// state scores the image tokens and learns the patch where the record's trace ends (the
    /// object the task names). Without it a decoder trained from scratch does not learn which
    /// object a colour word names (docs/training.md).
    #[arg(long, value_name = "WEIGHT", allow_negative_numbers = true)]
    pointing_weight: Option<f64>,
    /// Co-train on grounding questions ("where is the purple sphere in the image?", answered
    /// with its point) made from these `grounding.json` files of `llarva demos`: every named
    /// object seen by 4 pixels or more in each frame. Frames of held-out episodes are left out.
    #[arg(long, value_name = "FILE", num_args = 1..)]
    grounding: Vec<PathBuf>,
    /// With `--grounding`: the share of steps whose batch is grounding questions (the others
    /// are records).
    #[arg(long, default_value_t = 0.5, value_name = "SHARE")]
    grounding_share: f64,
}

/// The order of the answer's parts, as `--answer-order` spells it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum OrderArg {
    /// The trajectory, then the actions.
    TraceFirst,
    /// The actions, then the trajectory.
    ActionsFirst,
}

impl From<OrderArg> for llarva_prompt::AnswerOrder {
    fn from(order: OrderArg) -> Self {
        match order {
            OrderArg::TraceFirst => llarva_prompt::AnswerOrder::TraceFirst,
            OrderArg::ActionsFirst => llarva_prompt::AnswerOrder::ActionsFirst,
        }
    }
}

/// Step 2: fine-tune a LoRA adapter on top of a pre-trained base.
#[derive(Debug, Args)]
pub struct FineTuneArgs {
    #[command(flatten)]
    common: CommonArgs,
    /// The pre-trained model folder (from `llarva pretrain`).
    #[arg(long)]
    base: PathBuf,
    /// The adapter's rank.
    #[arg(long, default_value_t = 16)]
    lora_r: usize,
    /// The adapter's scale numerator (the update is scaled by alpha / r).
    #[arg(long, default_value_t = 32.0)]
    lora_alpha: f64,
}

/// One training record, its image decoded when its batch comes.
#[derive(Debug, Clone)]
pub(crate) struct Item {
    pub(crate) image: PathBuf,
    pub(crate) episode: String,
    pub(crate) instruction: Instruction,
    pub(crate) response: Response,
}

/// The key that groups a dataset's records by episode for the validation split: records of one
/// episode share their image's grandparent folder (`episodes/<task>/<seed>/front_rgb/<frame>.png`).
pub(crate) fn episode_key(dataset: &Path, image: &str) -> String {
    Path::new(image)
        .parent()
        .and_then(Path::parent)
        .map(|p| format!("{}:{}", dataset.display(), p.display()))
        .unwrap_or_else(|| format!("{}:{image}", dataset.display()))
}

/// Reads every dataset; the first bad record or missing image is an error naming it.
pub(crate) fn read_items(paths: &[PathBuf]) -> anyhow::Result<Vec<Item>> {
    let mut items = Vec::new();
    for path in paths {
        let records = read_dataset(path)
            .with_context(|| format!("cannot read the dataset {}", path.display()))?;
        let root = path.parent().unwrap_or(Path::new("."));
        let mut failures = 0usize;
        let mut first_failure = None;
        for record in records {
            match record {
                Ok(sample) => {
                    let Some(response) = sample.response else {
                        continue;
                    };
                    let Some(relative) = sample.image else {
                        bail!(
                            "{}: record {} has no image; training needs one per record",
                            path.display(),
                            sample.id
                        );
                    };
                    let image = root.join(&relative);
                    if !image.is_file() {
                        bail!(
                            "{}: record {} names the image {}, which does not exist",
                            path.display(),
                            sample.id,
                            image.display()
                        );
                    }
                    let episode = episode_key(path, &relative);
                    items.push(Item {
                        image,
                        episode,
                        instruction: sample.instruction,
                        response,
                    });
                }
                Err(err) => {
                    failures += 1;
                    first_failure.get_or_insert(err);
                }
            }
        }
        if let Some(err) = first_failure {
            bail!(
                "{}: {failures} record(s) do not parse, the first: {err} (run `llarva data check {}`)",
                path.display(),
                path.display()
            );
        }
    }
    if items.is_empty() {
        bail!("the datasets hold no record with an answer to train on");
    }
    Ok(items)
}

/// Splits by episode: a seeded choice of whole episodes is held out.
pub(crate) fn split(items: Vec<Item>, fraction: f64, seed: u64) -> (Vec<Item>, Vec<Item>) {
    let mut episodes: Vec<String> = items.iter().map(|i| i.episode.clone()).collect();
    episodes.sort();
    episodes.dedup();
    let held = if fraction <= 0.0 || episodes.len() < 2 {
        0
    } else {
        ((episodes.len() as f64 * fraction).round() as usize).clamp(1, episodes.len() - 1)
    };
    let mut rng = SplitMix64::new(seed ^ 0x5EED_5A17);
    for i in (1..episodes.len()).rev() {
        let j = (rng.next_u64() % (i as u64 + 1)) as usize;
        episodes.swap(i, j);
    }
    let val: std::collections::HashSet<&String> = episodes[..held].iter().collect();
    let (val_items, train_items): (Vec<Item>, Vec<Item>) =
        items.into_iter().partition(|i| val.contains(&i.episode));
    (train_items, val_items)
}

/// The records of step `step`: a seeded shuffle per epoch, in batches.
pub(crate) fn batch_indices(len: usize, batch: usize, seed: u64, step: usize) -> Vec<usize> {
    let per_epoch = len.div_ceil(batch).max(1);
    let (epoch, index) = (step / per_epoch, step % per_epoch);
    let mut order: Vec<usize> = (0..len).collect();
    let mut rng = SplitMix64::new(seed ^ (epoch as u64 + 1).wrapping_mul(0x9E37_79B9_7F4A_7C15));
    for i in (1..order.len()).rev() {
        let j = (rng.next_u64() % (i as u64 + 1)) as usize;
        order.swap(i, j);
    }
    order
        .chunks(batch)
        .nth(index)
        .map(<[usize]>::to_vec)
        .unwrap_or_default()
}

fn examples(model: &Llarva, items: &[&Item]) -> anyhow::Result<Vec<TrainExample>> {
    items
        .iter()
        .map(|item| {
            let image = crate::image_input::load_rgb(&item.image)
                .with_context(|| format!("cannot read {}", item.image.display()))?;
            let example = model
                .example_from_image(image, &item.instruction, &item.response)
                .with_context(|| {
                    format!("cannot make a training example of {}", item.image.display())
                })?;
            let config = model.config();
            let positions = example.prompt.len() + example.answer.len() - 1
                + config.vision_config.num_patches();
            let context = config.text_config.max_position_embeddings;
            if positions > context {
                bail!(
                    "the record of {} is {positions} positions long (prompt, image and answer), more than the model's context of {context}; ask for fewer trace points (llarva demos --trace-points), a shorter history, or fewer steps",
                    item.image.display()
                );
            }
            Ok(example)
        })
        .collect()
}

/// Mean loss over the validation records, in batches, each made into examples by `make`.
pub(crate) fn validation_loss<M: Trainable>(
    model: &M,
    val: &[Item],
    limit: usize,
    batch: usize,
    make: impl Fn(&M, &[&Item]) -> anyhow::Result<Vec<M::Example>>,
) -> anyhow::Result<Option<f32>> {
    if val.is_empty() || limit == 0 {
        return Ok(None);
    }
    // Spread the records over the held-out episodes rather than taking the first episode's.
    let stride = (val.len() / limit).max(1);
    let chosen: Vec<&Item> = val.iter().step_by(stride).take(limit).collect();
    let (mut sum, mut count) = (0f64, 0usize);
    for chunk in chosen.chunks(batch.max(1)) {
        let batch = make(model, chunk)?;
        let loss = Trainable::loss(model, &batch)?.to_scalar::<f32>()?;
        sum += f64::from(loss) * chunk.len() as f64;
        count += chunk.len();
    }
    Ok(Some((sum / count as f64) as f32))
}

/// Mixed into the seed of the grounding batches' shuffle.
const GROUNDING_SEED: u64 = 0x6772_6f75_6e64;

/// How many of the steps before `step` were grounding steps, with `share` of them spread
/// evenly.
fn grounding_steps(step: usize, share: f64) -> usize {
    (step as f64 * share).floor() as usize
}

/// `Some(k)` when step `step` is the `k`-th grounding step (the share of them spread evenly),
/// `None` when it trains on records.
fn grounding_step(step: usize, share: f64) -> Option<usize> {
    let k = grounding_steps(step, share);
    (share > 0.0 && grounding_steps(step + 1, share) > k).then_some(k)
}

/// The folder of the episode a frame belongs to (`.../<task>/<seed>` above `front_rgb/`).
fn episode_dir(image: &Path) -> Option<&Path> {
    image.parent()?.parent()
}

/// Training examples of grounding questions.
fn grounding_examples(
    model: &Llarva,
    items: &[&GroundingItem],
) -> anyhow::Result<Vec<TrainExample>> {
    items
        .iter()
        .map(|item| {
            let image = crate::image_input::load_rgb(&item.image)
                .with_context(|| format!("cannot read {}", item.image.display()))?;
            model
                .grounding_example(image, &Grounding::new(item.object.clone()), item.at)
                .with_context(|| {
                    format!(
                        "cannot make a grounding example of {}",
                        item.image.display()
                    )
                })
        })
        .collect()
}

/// What the data file of a checkpoint records, to refuse resuming on other data.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub(crate) struct RunData {
    pub(crate) datasets: Vec<PathBuf>,
    pub(crate) train_records: usize,
    pub(crate) val_records: usize,
    /// Grounding questions co-trained on (`pretrain --grounding`).
    #[serde(default)]
    pub(crate) grounding_records: usize,
}

impl RunData {
    /// Refuses to resume the checkpoint `ckpt` on other data than it was trained on.
    pub(crate) fn check_resume(&self, ckpt: &Path) -> anyhow::Result<()> {
        let path = ckpt.join("run_data.json");
        let saved: RunData = serde_json::from_str(
            &std::fs::read_to_string(&path)
                .with_context(|| format!("cannot read {}", path.display()))?,
        )
        .with_context(|| format!("{} is not valid", path.display()))?;
        if (
            saved.train_records,
            saved.val_records,
            saved.grounding_records,
        ) != (self.train_records, self.val_records, self.grounding_records)
        {
            bail!(
                "the checkpoint in {} was trained on {} + {} records ({}), but --data gives {} + {}; resume with the same data",
                ckpt.display(),
                saved.train_records,
                saved.val_records,
                saved
                    .datasets
                    .iter()
                    .map(|p| p.display().to_string())
                    .collect::<Vec<_>>()
                    .join(", "),
                self.train_records,
                self.val_records
            );
        }
        Ok(())
    }

    /// Writes the checkpoint of `model` and `trainer` to `ckpt`, with this file beside it.
    pub(crate) fn save_checkpoint(
        &self,
        trainer: &Trainer,
        model: &impl Trainable,
        ckpt: &Path,
    ) -> anyhow::Result<()> {
        trainer
            .save_checkpoint(model, ckpt)
            .with_context(|| format!("cannot write the checkpoint {}", ckpt.display()))?;
        llarva_model::write_atomic(
            &ckpt.join("run_data.json"),
            serde_json::to_string_pretty(self)?.as_bytes(),
        )?;
        Ok(())
    }
}

/// One line of `val_log.jsonl` (and the fields of a `train_log.jsonl` line that a curve needs).
#[derive(Debug, Clone, Copy, Serialize, Deserialize)]
pub(crate) struct ValPoint {
    pub(crate) step: usize,
    pub(crate) loss: f32,
}

/// What a training run did (`OUT/training.json`, and `--json`).
#[derive(Debug, Clone, Serialize)]
pub(crate) struct Summary {
    pub(crate) command: &'static str,
    pub(crate) out: PathBuf,
    pub(crate) base: Option<PathBuf>,
    pub(crate) datasets: Vec<PathBuf>,
    /// `image-bc` only: whether the run regressed the trace alone (vision pre-training).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub(crate) trace_only: Option<bool>,
    pub(crate) train_records: usize,
    /// Grounding questions co-trained on (`pretrain --grounding`).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub(crate) grounding_records: Option<usize>,
    pub(crate) val_records: usize,
    pub(crate) trainable_parameters: usize,
    pub(crate) steps: usize,
    pub(crate) batch_size: usize,
    pub(crate) peak_lr: f64,
    pub(crate) final_train_loss: Option<f32>,
    pub(crate) final_val_loss: Option<f32>,
    pub(crate) wall_time_s: f64,
    pub(crate) samples_per_s: f64,
    pub(crate) resumed_from_step: Option<usize>,
    pub(crate) loss_curve: PathBuf,
}

/// How a fresh run builds its model.
enum Start<'a> {
    Pretrain {
        config: &'a str,
        order: Option<OrderArg>,
        vision_init: Option<&'a Path>,
        freeze_vision: bool,
        pointing_weight: Option<f64>,
        grounding: &'a [PathBuf],
        grounding_share: f64,
    },
    FineTune {
        base: &'a Path,
        lora: LoraConfig,
    },
}

/// Prepares `OUT`: refuses to clobber a previous run unless asked.
pub(crate) fn prepare_out(common: &CommonArgs) -> anyhow::Result<()> {
    let out = &common.out;
    if common.resume {
        if !out.join("checkpoints/last").is_dir() {
            bail!(
                "--resume: {} holds no checkpoint (checkpoints/last)",
                out.display()
            );
        }
        return Ok(());
    }
    let occupied = out
        .read_dir()
        .map(|mut entries| entries.next().is_some())
        .unwrap_or(false);
    if occupied {
        if !common.overwrite {
            bail!(
                "the output folder {} is not empty; pass --resume to continue its run, --overwrite to replace it, or choose another --out",
                out.display()
            );
        }
        for name in [
            "checkpoints",
            "train_log.jsonl",
            "val_log.jsonl",
            "loss_curve.png",
        ] {
            let path = out.join(name);
            if path.is_dir() {
                std::fs::remove_dir_all(&path)
                    .with_context(|| format!("cannot remove {}", path.display()))?;
            } else if path.exists() {
                std::fs::remove_file(&path)
                    .with_context(|| format!("cannot remove {}", path.display()))?;
            }
        }
    }
    std::fs::create_dir_all(out)
        .with_context(|| format!("cannot create the output folder {}", out.display()))
}

fn config_for(name: &str, order: Option<OrderArg>) -> anyhow::Result<Config> {
    let mut config = named_config(name)?;
    if let Some(order) = order {
        config.answer_format.order = order.into();
    }
    Ok(config)
}

pub(crate) fn named_config(name: &str) -> anyhow::Result<Config> {
    let preset = match name {
        "tiny" => "llarva-tiny",
        "micro" => "llarva-micro",
        other => other,
    };
    if Path::new(preset).is_file() {
        return Config::from_file(preset).with_context(|| format!("--config {preset}"));
    }
    Config::preset(preset).with_context(|| format!("--config {name:?}: not a preset or a file"))
}

/// Statistics for the pairs of robot and control mode in `items` that `known` lacks.
fn extend_stats(known: Option<&NormStats>, items: &[Item]) -> NormStats {
    let fresh = NormStats::from_samples(items.iter().map(|i| (&i.instruction, &i.response)));
    let mut stats = known.cloned().unwrap_or_default();
    for (key, value) in fresh.robots {
        stats.robots.entry(key).or_insert(value);
    }
    stats
}

fn run_training(common: &CommonArgs, start: Start) -> anyhow::Result<()> {
    let command = match start {
        Start::Pretrain { .. } => "pretrain",
        Start::FineTune { .. } => "fine-tune",
    };
    if common.batch_size == 0 {
        bail!("--batch-size must be at least 1");
    }
    if !(0.0..1.0).contains(&common.val_fraction) {
        bail!("--val-fraction {} must be in [0, 1)", common.val_fraction);
    }
    if common.checkpoint_every == 0 {
        bail!("--checkpoint-every must be at least 1");
    }
    let fresh_config = match start {
        Start::Pretrain {
            config,
            order,
            pointing_weight,
            ..
        } if !common.resume => {
            let mut config = config_for(config, order)?;
            if let Some(weight) = pointing_weight {
                config.pointing_weight = weight;
                config
                    .validate()
                    .with_context(|| format!("--pointing-weight {weight}"))?;
            }
            Some(config)
        }
        _ => None,
    };
    prepare_out(common)?;
    let out = &common.out;
    let items = read_items(&common.data)?;
    let (train, val) = split(items, common.val_fraction, common.seed);
    if train.is_empty() {
        bail!("no training records are left after the validation split");
    }
    let (grounding, share) = match start {
        Start::Pretrain {
            grounding: files,
            grounding_share: share,
            ..
        } if !files.is_empty() => {
            if !(share > 0.0 && share < 1.0) {
                bail!("--grounding-share {share} must be between 0 and 1 (exclusive)");
            }
            // The questions about frames of held-out episodes stay out of training.
            let held_out: std::collections::BTreeSet<&Path> =
                val.iter().filter_map(|i| episode_dir(&i.image)).collect();
            let items: Vec<GroundingItem> = read_grounding_items(files, 4)?
                .into_iter()
                .filter(|g| episode_dir(&g.image).is_none_or(|d| !held_out.contains(d)))
                .collect();
            if items.is_empty() {
                bail!("every grounding question is about a held-out episode");
            }
            (items, share)
        }
        _ => (Vec::new(), 0.0),
    };
    let run_data = RunData {
        datasets: common.data.clone(),
        train_records: train.len(),
        val_records: val.len(),
        grounding_records: grounding.len(),
    };
    let ckpt = out.join("checkpoints/last");
    let device = Device::Cpu;
    let log = out.join("train_log.jsonl");
    let (model, mut trainer, resumed) = if common.resume {
        run_data.check_resume(&ckpt)?;
        let (model, trainer) = Trainer::resume(&ckpt, &device)
            .with_context(|| format!("cannot resume from {}", ckpt.display()))?;
        let step = trainer.steps();
        (model, trainer, Some(step))
    } else {
        let mut model = match &start {
            Start::Pretrain {
                config: name,
                order,
                vision_init,
                ..
            } => {
                let config = match fresh_config {
                    Some(config) => config,
                    None => config_for(name, *order)?,
                };
                let tokenizer = Tokenizer::grammar()?;
                let model = Llarva::random(config, tokenizer, common.seed, true, &device)?;
                if let Some(path) = vision_init {
                    let file = if path.is_dir() {
                        path.join("model.safetensors")
                    } else {
                        path.to_path_buf()
                    };
                    let tensors = llarva_model::read_safetensors(&file, &device)
                        .with_context(|| format!("--vision-init {}", path.display()))?;
                    let copied = model
                        .init_vision_tower(&tensors)
                        .with_context(|| format!("--vision-init {}", file.display()))?;
                    tracing::info!(copied, from = %file.display(), "vision tower initialised");
                }
                model
            }
            Start::FineTune { base, lora } => {
                let base_model = Llarva::load(base, &device)
                    .with_context(|| format!("cannot load the base model in {}", base.display()))?;
                if base_model.adapter().is_some() {
                    bail!(
                        "{} holds an adapter already; fine-tune a base model (its adapter would be merged)",
                        base.display()
                    );
                }
                base_model.with_new_adapter(lora.clone(), common.seed)?
            }
        };
        let stats = extend_stats(model.stats(), &train);
        model.set_stats(Some(stats));
        let steps_per_epoch = train.len().div_ceil(common.batch_size);
        let total = common
            .max_steps
            .unwrap_or(common.epochs * steps_per_epoch)
            .max(1);
        let peak = common.lr.unwrap_or(match start {
            Start::Pretrain { .. } => 1e-3,
            Start::FineTune { .. } => 5e-4,
        });
        let config = TrainConfig {
            schedule: LrSchedule {
                peak,
                warmup_steps: common.warmup.unwrap_or(total / 20).clamp(1, total),
                total_steps: total,
                min_ratio: 0.1,
            },
            batch_size: common.batch_size,
            seed: common.seed,
            // `Llarva` examples take colour jitter only (their trace is tokens by now).
            augment: (!common.no_augment).then(Augment::default),
            log: Some(log.clone()),
            frozen: match start {
                Start::Pretrain {
                    freeze_vision: true,
                    ..
                } => vec![VISION_TOWER.to_string()],
                _ => Vec::new(),
            },
            ..TrainConfig::default()
        };
        let trainer = Trainer::new(&model, config)?;
        (model, trainer, None)
    };
    let total = trainer.config().schedule.total_steps;
    let batch_size = trainer.config().batch_size;
    let seed = trainer.config().seed;
    let peak_lr = trainer.config().schedule.peak;
    let trainable = trainer.parameter_count();
    tracing::info!(
        train = train.len(),
        val = val.len(),
        total,
        trainable,
        "training"
    );
    let val_log = out.join("val_log.jsonl");
    let bar = crate::sim_args::progress(total as u64, command, common.json);
    bar.set_position(trainer.steps() as u64);
    let started = Instant::now();
    let first_step = trainer.steps();
    let mut last_loss = None;
    let mut last_val = None;
    let save = |trainer: &Trainer, model: &Llarva| run_data.save_checkpoint(trainer, model, &ckpt);
    while trainer.steps() < total {
        let step = trainer.steps();
        let batch = match grounding_step(step, share) {
            Some(index) => {
                let chosen: Vec<&GroundingItem> =
                    batch_indices(grounding.len(), batch_size, seed ^ GROUNDING_SEED, index)
                        .into_iter()
                        .map(|i| &grounding[i])
                        .collect();
                grounding_examples(&model, &chosen)?
            }
            None => {
                let chosen: Vec<&Item> = batch_indices(
                    train.len(),
                    batch_size,
                    seed,
                    step - grounding_steps(step, share),
                )
                .into_iter()
                .map(|i| &train[i])
                .collect();
                examples(&model, &chosen)?
            }
        };
        let report = trainer
            .step(&model, &batch)
            .with_context(|| format!("training step {step}"))?;
        if !report.loss.is_finite() {
            bail!(
                "the loss became {} at step {step}; lower --lr (now {peak_lr}) and --resume from the last checkpoint",
                report.loss
            );
        }
        last_loss = Some(report.loss);
        bar.inc(1);
        let done = trainer.steps();
        bar.set_message(format!("loss {:.4} lr {:.2e}", report.loss, report.lr));
        if done % common.checkpoint_every == 0 || done == total {
            if let Some(loss) =
                validation_loss(&model, &val, common.val_records, batch_size, examples)?
            {
                append_json_line(&val_log, &ValPoint { step: done, loss })?;
                last_val = Some(loss);
                bar.println(format!("step {done}: validation loss {loss:.4}"));
            }
            save(&trainer, &model)?;
        }
        if common.stop_after == Some(done - first_step) && done < total {
            save(&trainer, &model)?;
            bar.finish_and_clear();
            crate::output::print(|w| {
                writeln!(
                    w,
                    "stopped at step {done} of {total} as asked; the checkpoint is in {}, continue with --resume",
                    ckpt.display()
                )
            })?;
            return Ok(());
        }
    }
    bar.finish_and_clear();
    let wall = started.elapsed().as_secs_f64();
    let steps_run = trainer.steps() - first_step;

    // The trained model (pretrain) or adapter (fine-tune), with its prompt spec.
    let spec = PromptSpec::from_samples(
        &train
            .iter()
            .map(|i| llarva_prompt::Sample {
                id: llarva_prompt::RecordId::Number(0),
                image: None,
                instruction: i.instruction.clone(),
                response: None,
            })
            .collect::<Vec<_>>(),
    );
    let base = match start {
        Start::Pretrain { .. } => {
            model
                .save(out)
                .with_context(|| format!("cannot save the model in {}", out.display()))?;
            None
        }
        Start::FineTune { base, .. } => {
            model
                .save_adapter(out)
                .with_context(|| format!("cannot save the adapter in {}", out.display()))?;
            // The statistics the adapter was trained with, which may add robots and control
            // modes to the base's.
            if let Some(stats) = model.stats() {
                llarva_model::write_atomic(
                    &out.join("normalization.json"),
                    serde_json::to_string_pretty(stats)?.as_bytes(),
                )?;
            }
            Some(base.to_path_buf())
        }
    };
    spec.write(out)?;
    let curve_path = draw_loss_curve(out, command, "cross-entropy (nats per answer token)")?;
    let summary = Summary {
        command,
        out: out.clone(),
        base,
        datasets: common.data.clone(),
        trace_only: None,
        train_records: train.len(),
        grounding_records: (!grounding.is_empty()).then_some(grounding.len()),
        val_records: val.len(),
        trainable_parameters: trainable,
        steps: trainer.steps(),
        batch_size,
        peak_lr,
        final_train_loss: last_loss,
        final_val_loss: last_val,
        wall_time_s: wall,
        samples_per_s: (steps_run * batch_size) as f64 / wall.max(1e-9),
        resumed_from_step: resumed,
        loss_curve: curve_path,
    };
    llarva_model::write_atomic(
        &out.join("training.json"),
        serde_json::to_string_pretty(&summary)?.as_bytes(),
    )?;
    crate::output::print(|w| {
        if common.json {
            serde_json::to_writer_pretty(&mut *w, &summary)?;
            writeln!(w)
        } else {
            writeln!(
                w,
                "{command}: {} steps of {} on {} records ({} held out) in {:.1} s, {:.1} samples/s",
                summary.steps,
                batch_size,
                summary.train_records,
                summary.val_records,
                wall,
                summary.samples_per_s
            )?;
            if let Some(loss) = summary.final_train_loss {
                write!(w, "final train loss {loss:.4}")?;
                if let Some(val) = summary.final_val_loss {
                    write!(w, ", validation loss {val:.4}")?;
                }
                writeln!(w)?;
            }
            writeln!(
                w,
                "saved {} in {}; loss curve {}",
                if summary.base.is_some() {
                    "the adapter"
                } else {
                    "the model"
                },
                out.display(),
                summary.loss_curve.display()
            )
        }
    })?;
    Ok(())
}

/// Draws `OUT/loss_curve.png` from `OUT/train_log.jsonl` and `OUT/val_log.jsonl`.
pub(crate) fn draw_loss_curve(out: &Path, command: &str, y_desc: &str) -> anyhow::Result<PathBuf> {
    let curve_path = out.join("loss_curve.png");
    let train_curve = read_points(&out.join("train_log.jsonl"), 1)?;
    let val_curve = read_points(&out.join("val_log.jsonl"), 0)?;
    plot::loss_curve(
        &curve_path,
        &format!("llarva {command}: {}", out.display()),
        y_desc,
        &[
            Curve {
                name: "train",
                points: train_curve,
                smooth: true,
            },
            Curve {
                name: "validation",
                points: val_curve,
                smooth: false,
            },
        ],
    )
    .with_context(|| format!("cannot draw {}", curve_path.display()))?;
    Ok(curve_path)
}

pub(crate) fn append_json_line<T: Serialize>(path: &Path, value: &T) -> anyhow::Result<()> {
    use std::io::Write;
    let mut file = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(path)
        .with_context(|| format!("cannot open {}", path.display()))?;
    writeln!(file, "{}", serde_json::to_string(value)?)
        .with_context(|| format!("cannot write {}", path.display()))
}

/// The (step, loss) points of a JSON Lines log (`train_log.jsonl`, whose steps count from 0
/// and are shifted by `step_offset` to count steps done, or `val_log.jsonl`); a step logged
/// twice (a run resumed from an earlier checkpoint) keeps its last value.
pub(crate) fn read_points(path: &Path, step_offset: usize) -> anyhow::Result<Vec<(f64, f64)>> {
    let text = std::fs::read_to_string(path).unwrap_or_default();
    let mut by_step = BTreeMap::new();
    for line in text.lines().filter(|l| !l.trim().is_empty()) {
        let point: ValPoint = serde_json::from_str(line)
            .with_context(|| format!("{} has a bad line: {line}", path.display()))?;
        by_step.insert(point.step + step_offset, f64::from(point.loss));
    }
    Ok(by_step.into_iter().map(|(s, l)| (s as f64, l)).collect())
}

/// Runs `llarva pretrain`.
pub fn pretrain(args: PretrainArgs) -> anyhow::Result<()> {
    run_training(
        &args.common,
        Start::Pretrain {
            config: &args.config,
            order: args.answer_order,
            vision_init: args.vision_init.as_deref(),
            freeze_vision: args.freeze_vision,
            pointing_weight: args.pointing_weight,
            grounding: &args.grounding,
            grounding_share: args.grounding_share,
        },
    )
}

/// Runs `llarva fine-tune`.
pub fn fine_tune(args: FineTuneArgs) -> anyhow::Result<()> {
    if args.lora_r == 0 {
        bail!("--lora-r must be at least 1");
    }
    if !args.common.resume && !args.base.join("config.json").is_file() {
        bail!(
            "--base {}: no model there (config.json is missing)",
            args.base.display()
        );
    }
    run_training(
        &args.common,
        Start::FineTune {
            base: &args.base,
            lora: LoraConfig::new(args.lora_r, args.lora_alpha),
        },
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    fn item(episode: &str) -> Item {
        Item {
            image: PathBuf::from("x.png"),
            episode: episode.into(),
            instruction: Instruction::example(),
            response: Response::example(),
        }
    }

    #[test]
    fn the_split_holds_out_whole_episodes() {
        let items: Vec<Item> = (0..40).map(|i| item(&format!("ep{}", i / 4))).collect();
        let (train, val) = split(items, 0.2, 3);
        assert_eq!(val.len(), 8);
        assert_eq!(train.len(), 32);
        for v in &val {
            assert!(train.iter().all(|t| t.episode != v.episode));
        }
        let (train, val) = split(vec![item("a"), item("a")], 0.5, 0);
        assert_eq!(
            (train.len(), val.len()),
            (2, 0),
            "one episode cannot be split"
        );
    }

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
    fn batches_cover_each_epoch_once() {
        let mut seen: Vec<usize> = (0..3).flat_map(|s| batch_indices(10, 4, 7, s)).collect();
        seen.sort();
        assert_eq!(seen, (0..10).collect::<Vec<_>>());
        assert_ne!(batch_indices(10, 4, 7, 0), batch_indices(10, 4, 7, 3));
        assert_eq!(batch_indices(10, 4, 7, 5), batch_indices(10, 4, 7, 5));
    }
}
