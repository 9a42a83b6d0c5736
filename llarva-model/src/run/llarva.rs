//! The two training steps of the paper for the LLARVA model, built on [`TrainingRun`]:
//! step 1 pre-trains every weight of a fresh model, step 2 freezes a base and trains a LoRA
//! adapter (and the projector). Also how each model of the crate makes its training examples
//! ([`RunModel`]).
//!
//! What to train comes from the caller ([`LlarvaStart`]); where the data and output are
//! from [`RunConfig`]. Nothing is printed.

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};

use candle_core::Device;
use image::RgbImage;
use llarva_prompt::Grounding;

use super::{
    extend_stats, read_grounding_items, read_items_with, split_by_episode, DataReader,
    GroundingItem, RunConfig, RunEvent, RunModel, RunOutcome, TrainingItem, TrainingRun,
};
use crate::config::LlarvaConfig;
use crate::error::{ModelError, Result};
use crate::folder::{PromptSpec, NORMALIZATION_FILE};
use crate::tokenizer::Tokenizer;
use crate::{ImageBc, ImageBcExample};
use crate::{Llarva, TrainExample, VISION_TOWER};
use llarva_nn::Augment;
use llarva_nn::LoraConfig;
use llarva_nn::{read_safetensors, write_atomic};
use llarva_nn::{TrainConfig, Trainer};

impl RunModel for Llarva {
    /// The record's example, refused when prompt, image and answer exceed the context.
    fn example_of_record(&self, item: &TrainingItem, image: RgbImage) -> Result<TrainExample> {
        let example = self.example_from_image(image, &item.instruction, &item.response)?;
        let config = self.config();
        let positions = example.prompt.len() + example.answer.len() - 1 + config.image_tokens();
        let context = config.text_config.max_position_embeddings;
        if positions > context {
            return Err(ModelError::Data(format!(
                "the record is {positions} positions long (prompt, image and answer), more than the model's context of {context}; ask for fewer trace points (llarva demos --trace-points), a shorter history, or fewer steps"
            )));
        }
        Ok(example)
    }

    /// The question's example; with the fed-value loss, the object's 3-D position (when the
    /// file gives it) is a target of the fed-value head at its token too
    /// ([`Llarva::object_fed_values`]): a dense target for every object of every frame.
    fn example_of_grounding(&self, item: &GroundingItem, image: RgbImage) -> Result<TrainExample> {
        let mut example =
            self.grounding_example(image, &Grounding::new(item.object.clone()), item.at)?;
        if let Some(values) = item.position.and_then(|p| self.object_fed_values(p)) {
            example.fed_actions.push(crate::FedAction {
                point: 0,
                tokens: 0..0,
                values,
            });
        }
        Ok(example)
    }
}

impl RunModel for ImageBc {
    fn example_of_record(&self, item: &TrainingItem, image: RgbImage) -> Result<ImageBcExample> {
        self.example(image, &item.instruction, &item.response)
    }
}

/// How a fresh run of the LLARVA model builds its model (ignored when resuming, which
/// continues the checkpoint's).
#[derive(Debug, Clone)]
pub enum LlarvaStart {
    /// Step 1: every weight of a new model trains.
    Pretrain {
        /// The architecture (may be `None` only when resuming or with `init`).
        config: Option<Box<LlarvaConfig>>,
        /// Start every weight from this model folder, whose config is then the architecture
        /// (a model pre-trained on grounding questions, say, continuing on the mix).
        init: Option<PathBuf>,
        /// Start the vision tower from this encoder: a model folder or a `.safetensors` file
        /// with the same `vision_config`'s `vision_tower.*` weights.
        vision_init: Option<PathBuf>,
        /// Keep the vision tower fixed (the projector and decoder learn).
        freeze_vision: bool,
        /// Co-train on the grounding questions of these `grounding.json` files (frames of
        /// held-out episodes are left out).
        grounding: Vec<PathBuf>,
        /// The share of steps whose batch is grounding questions, in (0, 1).
        grounding_share: f64,
    },
    /// Step 2: a LoRA adapter trains on top of a frozen base.
    FineTune {
        /// The pre-trained model folder.
        base: PathBuf,
        /// The adapter's shape.
        lora: LoraConfig,
        /// The key layout the adapter is written in (which transformers version peft loads
        /// it onto).
        peft_layout: crate::PeftLayout,
    },
}

impl LlarvaStart {
    /// The peak learning rate when the run gives none: 1e-3 to pre-train, 5e-4 to fine-tune.
    pub fn default_lr(&self) -> f64 {
        match self {
            LlarvaStart::Pretrain { .. } => 1e-3,
            LlarvaStart::FineTune { .. } => 5e-4,
        }
    }
}

/// A whole pre-training or fine-tuning run of the LLARVA model: read and split the data,
/// build (or resume) the model, train, and save the model (pre-training) or the adapter with
/// its `normalization.json` (fine-tuning), each with its `llarva_prompt.json`.
#[derive(Debug, Clone)]
pub struct LlarvaTraining {
    /// Data, output and settings.
    pub config: RunConfig,
    /// What is trained.
    pub start: LlarvaStart,
}

impl LlarvaTraining {
    /// Runs it on `device`, telling `observe` of each step and validation.
    ///
    /// # Errors
    /// As [`RunConfig::prepare_out`], [`super::read_items`], [`read_grounding_items`] and
    /// [`TrainingRun::run`]; [`ModelError::Config`] for a grounding share outside (0, 1) or a
    /// base that holds an adapter already; [`ModelError::VisionInit`] for a vision encoder that
    /// does not load or fit; [`ModelError::Context`] naming the base or checkpoint that does not
    /// load.
    pub fn run(&self, device: &Device, observe: &mut dyn FnMut(&RunEvent)) -> Result<RunOutcome> {
        self.run_with(device, &|_| None, observe)
    }

    /// [`LlarvaTraining::run`], the [`RunConfig::datasets`] that `other` claims read by it
    /// ([`read_items_with`]): how llarva-bridge trains on LeRobot datasets
    /// (`llarva_bridge::lerobot::read`). The datasets' names, whoever reads them, are
    /// what the checkpoints record, and a resume on other data is refused as ever.
    ///
    /// # Errors
    /// As [`LlarvaTraining::run`], and what `other` returns.
    pub fn run_with(
        &self,
        device: &Device,
        other: DataReader,
        observe: &mut dyn FnMut(&RunEvent),
    ) -> Result<RunOutcome> {
        let config = &self.config;
        config.validate()?;
        if let LlarvaStart::FineTune { lora, .. } = &self.start {
            lora.check().map_err(ModelError::Config)?;
        }
        if let LlarvaStart::Pretrain {
            grounding,
            grounding_share: share,
            ..
        } = &self.start
        {
            let in_range = *share > 0.0 && *share < 1.0;
            if !grounding.is_empty() && !in_range {
                return Err(ModelError::Config(format!(
                    "grounding share {share} must be between 0 and 1 (exclusive)"
                )));
            }
        }
        // One writer per output folder, for the whole run (issue 42).
        let _lock = llarva_nn::OutLock::acquire(&config.out)?;
        config.prepare_out()?;
        // A resumed run's own checkpoint cadence and validation split.
        let config = &config.settled()?;
        let items = read_items_with(&config.datasets, other)?;
        let (train, val) = split_by_episode(items, config.held_out_fraction(), config.seed);
        if train.is_empty() {
            return Err(ModelError::Data(
                "no training records are left after the validation split".into(),
            ));
        }
        let (grounding, share) = self.grounding(&val)?;
        let run = TrainingRun {
            config,
            train: &train,
            val: &val,
            grounding: &grounding,
            grounding_share: share,
            validate_at_stop: false,
        };
        let ckpt = config.checkpoint_dir();
        let (model, mut trainer) = if config.resumes() {
            run.run_data().check_resume(&ckpt)?;
            let (model, mut trainer) = crate::resume_training(&ckpt, device)
                .map_err(|e| e.context(format!("cannot resume from {}", ckpt.display())))?;
            config.continue_in_out(&mut trainer)?;
            (model, trainer)
        } else {
            self.fresh(&train, device)?
        };
        let outcome = run.run(&mut trainer, &model, observe)?;
        if outcome.stopped_early {
            return Ok(outcome);
        }
        let out = &config.out;
        match &self.start {
            LlarvaStart::Pretrain { .. } => model
                .save(out)
                .map_err(|e| e.context(format!("cannot save the model in {}", out.display())))?,
            LlarvaStart::FineTune { peft_layout, .. } => {
                model.save_adapter_as(out, *peft_layout).map_err(|e| {
                    e.context(format!("cannot save the adapter in {}", out.display()))
                })?;
                // The statistics the adapter was trained with, which may add robots and
                // control modes to the base's.
                if let Some(stats) = model.stats() {
                    let path = out.join(NORMALIZATION_FILE);
                    let text =
                        serde_json::to_string_pretty(stats).map_err(|source| ModelError::Json {
                            path: path.clone(),
                            source,
                        })?;
                    write_atomic(&path, text.as_bytes())?;
                }
            }
        }
        PromptSpec::from_instructions(train.iter().map(|i| &i.instruction)).write(out)?;
        Ok(outcome)
    }

    /// The grounding questions co-trained on, less those about frames of held-out episodes,
    /// and their share of the steps.
    fn grounding(&self, val: &[TrainingItem]) -> Result<(Vec<GroundingItem>, f64)> {
        let LlarvaStart::Pretrain {
            grounding: files,
            grounding_share: share,
            ..
        } = &self.start
        else {
            return Ok((Vec::new(), 0.0));
        };
        if files.is_empty() {
            return Ok((Vec::new(), 0.0));
        }
        let held_out: BTreeSet<&Path> = val
            .iter()
            .filter_map(|i| super::data::episode_dir(i.image.path()?))
            .collect();
        let items: Vec<GroundingItem> = read_grounding_items(files, 4)?
            .into_iter()
            .filter(|g| super::data::episode_dir(&g.image).is_none_or(|d| !held_out.contains(d)))
            .collect();
        if items.is_empty() {
            return Err(ModelError::Data(
                "every grounding question is about a held-out episode".into(),
            ));
        }
        Ok((items, *share))
    }

    /// The model and trainer of a fresh run.
    fn fresh(&self, train: &[TrainingItem], device: &Device) -> Result<(Llarva, Trainer)> {
        let config = &self.config;
        let mut model = match &self.start {
            LlarvaStart::Pretrain {
                config: architecture,
                vision_init,
                init,
                ..
            } => {
                let model =
                    match (init, architecture.as_deref()) {
                        (Some(dir), None) => Llarva::load_trainable(dir, device).map_err(|e| {
                            e.context(format!(
                                "cannot load the model to start from in {}",
                                dir.display()
                            ))
                        })?,
                        (None, Some(architecture)) => Llarva::random(
                            architecture.clone(),
                            Tokenizer::grammar()?,
                            config.seed,
                            true,
                            device,
                        )?,
                        (Some(_), Some(_)) => return Err(ModelError::Config(
                            "a run that starts from a model takes its architecture: give no config"
                                .into(),
                        )),
                        (None, None) => {
                            return Err(ModelError::Config(
                                "a fresh pre-training run needs a model config".into(),
                            ))
                        }
                    };
                if let Some(path) = vision_init {
                    let file = if path.is_dir() {
                        path.join("model.safetensors")
                    } else {
                        path.clone()
                    };
                    let context = |e: ModelError| ModelError::VisionInit {
                        path: file.clone(),
                        source: Box::new(e),
                    };
                    let tensors = read_safetensors(&file, device).map_err(|e| context(e.into()))?;
                    let copied = model.init_vision_tower(&tensors).map_err(context)?;
                    tracing::info!(copied, from = %file.display(), "vision tower initialised");
                }
                model
            }
            LlarvaStart::FineTune { base, lora, .. } => {
                let base_model = Llarva::load(base, device).map_err(|e| {
                    e.context(format!("cannot load the base model in {}", base.display()))
                })?;
                if base_model.adapter().is_some() {
                    return Err(ModelError::Config(format!(
                        "{} holds an adapter already; fine-tune a base model (its adapter would be merged)",
                        base.display()
                    )));
                }
                base_model.with_new_adapter(lora.clone(), config.seed)?
            }
        };
        // Through JSON and back, as a resumed run reads them from the checkpoint: serde_json
        // may parse a number one unit in the last place off, which can change a rounded digit
        // of a normalised value in the text, and a resumed run would then train on other tokens.
        let stats = extend_stats(model.stats(), train, model.config().action_scale);
        let text = serde_json::to_string(&stats).map_err(|e| ModelError::Data(e.to_string()))?;
        let stats = serde_json::from_str(&text).map_err(|e| ModelError::Data(e.to_string()))?;
        model.set_stats(Some(stats));
        let total = config.total_steps(train.len());
        let trainer_config = TrainConfig {
            schedule: config.schedule(total, self.start.default_lr()),
            batch_size: config.batch_size,
            seed: config.seed,
            // `Llarva` examples take colour jitter only (their trace is tokens by now).
            augment: config.augment.then(Augment::default),
            log: Some(config.out.join(super::TRAIN_LOG)),
            frozen: match &self.start {
                LlarvaStart::Pretrain {
                    freeze_vision: true,
                    ..
                } => vec![VISION_TOWER.to_string()],
                _ => Vec::new(),
            },
            max_grad_norm: config.max_grad_norm,
            ..TrainConfig::default()
        };
        let trainer = Trainer::new(&model, trainer_config)?;
        Ok((model, trainer))
    }
}
