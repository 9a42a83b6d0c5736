//! The combined model: vision encoder -> projector -> image embeddings spliced into the prompt
//! at the `<image>` token -> Llama decoder. This module builds it and holds its settings and
//! adapters; each stage of its use has a module of its own:
//! - `prompt`: the image's preprocessing and features, the prompt's ids and embeddings;
//! - `examples`: training examples ([`TrainExample`]), grounding examples included;
//! - `loss`: the training loss (answer cross-entropy, the pointing loss) and full logits;
//! - `generate`: constrained decoding ([`GenerationConfig`], [`Sampling`], [`Generation`]);
//! - `predict`: the answer's shape, a whole prediction, and grounding answers.
//!
//! Reading and writing checkpoint folders is the `checkpoint` module's; the decoder's and the
//! vision encoder's layers are `llama`'s and `vision`'s.
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;

use candle_core::{Device, Tensor, Var};

use crate::config::LlarvaConfig;
use crate::conv_tower::{is_running_statistic, ConvTower};
use crate::error::{ModelError, Result};
use crate::llama::{Llama, LoraSource};
use crate::stats::NormStats;
use crate::tokenizer::Tokenizer;
use crate::vision::{Projector, VisionTransformer};
use llarva_kernels::layer::DecodeThreads;
use llarva_nn::ParamStore;
use llarva_nn::{LoraConfig, TrainingMode};

mod examples;
mod generate;
mod loss;
mod predict;
mod prompt;

pub use examples::{FedAction, Pointing, TrainExample};
use generate::ConstrainedVocab;
pub use generate::{Generation, GenerationConfig, Sampling};
use loss::PointingHead;
pub(crate) use loss::POINTING_WIDTH;

/// A LoRA adapter: its hyper-parameters and its trainable store (A/B of every targeted
/// Linear, and the projector, which LLaVA trains fully).
#[derive(Debug, Clone)]
pub struct Adapter {
    /// The adapter's hyper-parameters.
    pub config: LoraConfig,
    /// The adapter's tensors, under their module paths.
    pub store: ParamStore,
}

/// The LLARVA model.
///
/// ```
/// use candle_core::Device;
/// use llarva_model::{LlarvaConfig, Llarva, Tokenizer};
/// use llarva_prompt::Instruction;
///
/// let tokenizer = Tokenizer::grammar()?;
/// let mut config = LlarvaConfig::llarva_tiny(tokenizer.vocab_size());
/// // Smaller still, for a fast example.
/// config.text_config.hidden_size = 32;
/// config.text_config.intermediate_size = 64;
/// config.text_config.num_hidden_layers = 1;
/// config.vision_config.hidden_size = 32;
/// config.vision_config.intermediate_size = 64;
/// config.vision_config.num_hidden_layers = 1;
/// config.vision_config.num_attention_heads = 2;
/// config.vision_config.image_size = 32;
/// let model = Llarva::random(config, tokenizer, 0, false, &Device::Cpu)?;
/// let image = image::RgbImage::new(32, 32);
/// let mut instruction = Instruction::example();
/// instruction.ask_trace = false;
/// let answer = model.predict(&image, &instruction)?;
/// assert_eq!(answer.actions.len(), 1);
/// assert_eq!(answer.actions[0].len(), 8);
/// # Ok::<(), llarva_model::ModelError>(())
/// ```
#[derive(Debug, Clone)]
pub struct Llarva {
    config: LlarvaConfig,
    tokenizer: Tokenizer,
    vision: Tower,
    projector: Projector,
    language_model: Llama,
    base: ParamStore,
    adapter: Option<Adapter>,
    stats: Option<NormStats>,
    mode: TrainingMode,
    /// Whether training leaves the vision tower as it is ([`Trainable::set_frozen`]): its
    /// output is then detached, so the backward pass stops at the projector.
    vision_frozen: Arc<AtomicBool>,
    device: Device,
    vocab: ConstrainedVocab,
    pointing_head: Option<PointingHead>,
    /// The fed-value head ([`LlarvaConfig::fed_value_weight`]), training-only.
    fed_value_head: Option<loss::FedValueHead>,
    /// Whether decoding appends grammar-forced text without logits ([`Llarva::set_jump_forward`]).
    jump_forward: bool,
}

/// The vision tower: the ViT of `vision_config`, or the convolutional tower.
#[derive(Debug, Clone)]
enum Tower {
    Vit(VisionTransformer),
    Conv(ConvTower),
}

impl Tower {
    /// The image tokens' features; `train` is the convolutional tower's BatchNorm mode.
    fn forward(&self, images: &Tensor, train: bool) -> candle_core::Result<Tensor> {
        match self {
            Tower::Vit(v) => v.forward(images),
            Tower::Conv(c) => c.forward(images, train),
        }
    }

    /// [`Tower::forward`] without a backward pass (the ViT's layers as one function each).
    fn forward_inference(&self, images: &Tensor) -> candle_core::Result<Tensor> {
        match self {
            Tower::Vit(v) => v.forward_inference(images),
            Tower::Conv(c) => c.forward(images, false),
        }
    }

    fn set_kernels(&mut self, kernels: llarva_kernels::fused::Kernels) {
        if let Tower::Vit(v) = self {
            v.set_kernels(kernels);
        }
    }
}

/// The projector's weight names in a checkpoint.
pub(crate) const PROJECTOR: &str = "multi_modal_projector";

/// The vision encoder's weight names in a checkpoint (the prefix, dot included).
pub const VISION_TOWER: &str = "vision_tower.";

impl Llarva {
    /// Builds the model from a base store (`vision_tower.*`, `multi_modal_projector.*`,
    /// `language_model.*`) and an optional adapter, whose store then holds the projector.
    ///
    /// # Errors
    /// [`ModelError::Config`] on inconsistent dimensions, [`ModelError::Candle`] naming a
    /// missing or misshapen weight.
    pub fn new(
        config: LlarvaConfig,
        tokenizer: Tokenizer,
        base: ParamStore,
        adapter: Option<Adapter>,
        device: &Device,
    ) -> Result<Llarva> {
        config.validate()?;
        // One token past the table is allowed when it is the image token, which is never
        // embedded (original LLaVA folders: `<image>` is added after the vocabulary).
        let vocab = config.text_config.vocab_size;
        let image_past_the_table =
            tokenizer.vocab_size() == vocab + 1 && config.image_token_index as usize == vocab;
        if tokenizer.vocab_size() > vocab && !image_past_the_table {
            return Err(ModelError::Config(format!(
                "the tokenizer has {} tokens but text_config.vocab_size is {}",
                tokenizer.vocab_size(),
                config.text_config.vocab_size
            )));
        }
        let mode = TrainingMode::new(0x5eed);
        let vb = base.var_builder(device);
        // The vision tower gets adapters only where an adapter read from a file has weights
        // for them ([`LoraConfig::modules`]); a fresh adapter's names mean the decoder's.
        let vision_lora = adapter
            .as_ref()
            .filter(|a| a.config.modules.is_some())
            .map(|a| LoraSource {
                config: &a.config,
                vb: a.store.var_builder(device).pp("vision_tower"),
            });
        let vision = match &config.conv_tower {
            Some(tower) => Tower::Conv(ConvTower::new(
                tower,
                config.vision_config.image_size,
                vb.pp("vision_tower"),
                "vision_tower",
            )?),
            None => Tower::Vit(VisionTransformer::with_lora(
                &config.vision_config,
                config.vision_layers_used(),
                vb.pp("vision_tower"),
                vision_lora.as_ref(),
                &mode,
            )?),
        };
        let projector_vb = match &adapter {
            Some(a) => a.store.var_builder(device),
            None => vb.clone(),
        };
        let projector = Projector::new(&config, projector_vb.pp(PROJECTOR), &mode)?;
        let lora = adapter.as_ref().map(|a| LoraSource {
            config: &a.config,
            vb: a.store.var_builder(device).pp("language_model"),
        });
        let language_model = Llama::new(
            &config.text_config,
            vb.pp("language_model"),
            lora.as_ref(),
            mode.clone(),
        )?;
        let vocab = ConstrainedVocab::new(&tokenizer);
        let pointing_head = if config.pointing_weight > 0.0 {
            let d = config.text_config.hidden_size;
            let init = candle_nn::Init::Randn {
                mean: 0.0,
                stdev: 1.0 / (d as f64).sqrt(),
            };
            let head = vb.pp("pointing_head");
            Some(PointingHead {
                query: head
                    .get_with_hints((POINTING_WIDTH, d), "query.weight", init)?
                    .to_dtype(candle_core::DType::F32)?,
                key: head
                    .get_with_hints((POINTING_WIDTH, d), "key.weight", init)?
                    .to_dtype(candle_core::DType::F32)?,
            })
        } else {
            None
        };
        let fed_value_head = if config.fed_value_weight > 0.0 {
            Some(loss::FedValueHead::new(&config, device)?)
        } else {
            None
        };
        Ok(Llarva {
            config,
            tokenizer,
            vision,
            projector,
            language_model,
            base,
            adapter,
            stats: None,
            mode,
            vision_frozen: Arc::new(AtomicBool::new(false)),
            device: device.clone(),
            vocab,
            pointing_head,
            fed_value_head,
            jump_forward: true,
        })
    }

    /// A randomly initialised model, reproducible from `seed`; `trainable` makes every weight
    /// a variable (full training), otherwise the weights are frozen tensors.
    ///
    /// # Errors
    /// As [`Llarva::new`].
    pub fn random(
        config: LlarvaConfig,
        tokenizer: Tokenizer,
        seed: u64,
        trainable: bool,
        device: &Device,
    ) -> Result<Llarva> {
        let scale = config.ordinal_number_scale;
        let model = Llarva::new(
            config,
            tokenizer,
            ParamStore::random(seed, trainable),
            None,
            device,
        )?;
        if scale <= 0.0 {
            return Ok(model);
        }
        // Ordered number rows (`LlarvaConfig::ordinal_number_scale`) in the random head.
        let Some(digits) = model.vocab.three_digit_tokens().map(<[u32]>::to_vec) else {
            return Ok(model);
        };
        let mut tensors = model.base_tensors()?;
        let key = "language_model.lm_head.weight";
        let head = tensors
            .get(key)
            .ok_or_else(|| ModelError::Config(format!("the model has no {key}")))?;
        let (vocab, hidden) = head.dims2()?;
        let mut rows: Vec<f32> = head.flatten_all()?.to_vec1()?;
        let [d0, d1] = orthonormal_pair(hidden, seed);
        for (value, id) in digits.iter().enumerate() {
            let u = value as f64 / 1000.0 - 0.5;
            let row = &mut rows[*id as usize * hidden..(*id as usize + 1) * hidden];
            for (k, w) in row.iter_mut().enumerate() {
                *w = (scale * (u * d0[k] - u * u * d1[k])) as f32;
            }
        }
        let head = Tensor::from_vec(rows, (vocab, hidden), head.device())?;
        tensors.insert(key.to_string(), head);
        let mut ordered = Llarva::new(
            model.config.clone(),
            model.tokenizer.clone(),
            ParamStore::from_tensors(tensors, trainable),
            None,
            device,
        )?;
        ordered.set_kernels(model.kernels());
        Ok(ordered)
    }

    /// The same model with its base frozen and a fresh LoRA adapter (B = 0, so the outputs do
    /// not change) on the decoder Linears that `lora` targets; the projector moves into the
    /// adapter, trainable, starting from the base's values. An existing adapter is merged into
    /// the base first.
    ///
    /// # Errors
    /// [`ModelError::Config`] for a `lora` that [`LoraConfig::check`] refuses or whose rank is
    /// above the decoder's hidden size; as [`Llarva::new`].
    pub fn with_new_adapter(&self, lora: LoraConfig, seed: u64) -> Result<Llarva> {
        lora.check().map_err(ModelError::Config)?;
        // A rank past the decoder's width adds no freedom, only memory (issue 42: a rank of
        // 2^32 aborted on allocation).
        let width = self.config.text_config.hidden_size;
        if lora.r > width {
            return Err(ModelError::Config(format!(
                "LoRA rank r {} is above the decoder's hidden size {width}, the most a rank can use",
                lora.r
            )));
        }
        // An adapter already there is folded in first, so step 2 can follow a LoRA step 1.
        let tensors = match &self.adapter {
            Some(_) => self.merge_adapter()?.base_tensors()?,
            None => self.base_tensors()?,
        };
        let projector: std::collections::BTreeMap<_, _> = tensors
            .iter()
            .filter(|(k, _)| k.starts_with(PROJECTOR))
            .map(|(k, v)| (k.clone(), v.clone()))
            .collect();
        let adapter = Adapter {
            config: lora,
            store: ParamStore::from_tensors_or_random(projector, seed, true),
        };
        let base = ParamStore::from_tensors(tensors, false);
        let mut model = Llarva::new(
            self.config.clone(),
            self.tokenizer.clone(),
            base,
            Some(adapter),
            &self.device,
        )?;
        model.stats = self.stats.clone();
        model.set_kernels(self.kernels());
        model.share_decode_threads(self);
        Ok(model)
    }

    /// The model's configuration.
    pub fn config(&self) -> &LlarvaConfig {
        &self.config
    }

    /// The tokenizer.
    pub fn tokenizer(&self) -> &Tokenizer {
        &self.tokenizer
    }

    /// The device the weights live on.
    pub fn device(&self) -> &Device {
        &self.device
    }

    /// The kernels of the differentiable forward pass (training and [`Llarva::loss`]).
    pub fn kernels(&self) -> llarva_kernels::fused::Kernels {
        self.language_model.kernels()
    }

    /// Switches the kernels of the vision encoder's attention and the decoder's differentiable
    /// pass: [`Kernels::Fused`](crate::Kernels::Fused) (the default) or the plain-op
    /// reference.
    pub fn set_kernels(&mut self, kernels: llarva_kernels::fused::Kernels) {
        self.vision.set_kernels(kernels);
        self.language_model.set_kernels(kernels);
    }

    /// Whether decoding appends the text the grammar forces without asking the model (on by
    /// default; see [`Llarva::generate`]).
    pub fn jump_forward(&self) -> bool {
        self.jump_forward
    }

    /// Switches jump-forward decoding. Off, every answer token costs one forward, the
    /// reference path that `llarva bench` compares with; the answer text is the same
    /// wherever the model writes forced text as the tokenizer segments it.
    pub fn set_jump_forward(&mut self, on: bool) {
        self.jump_forward = on;
    }

    /// How many threads a decoding step uses ([`DecodeThreads::One`] unless set).
    pub fn decode_threads(&self) -> DecodeThreads {
        self.language_model.decode_threads()
    }

    /// Sets how many threads a decoding step uses ([`DecodeThreads`]: what the helper thread
    /// does, what it costs, when it helps). [`DecodeThreads::Two`] starts a helper thread owned
    /// by this model and shared with its clones; it is stopped and joined when the last of them
    /// lets go of it (drops, or sets [`DecodeThreads::One`]). Answers are bit-identical either
    /// way. When the operating system refuses the thread, decoding stays on one thread (a
    /// warning is logged); [`Llarva::decode_threads`] says which is in effect.
    ///
    /// ```
    /// use llarva_model::{LlarvaConfig, DecodeThreads, Llarva, Tokenizer};
    /// let tokenizer = Tokenizer::grammar()?;
    /// let config = LlarvaConfig::llarva_micro(tokenizer.vocab_size());
    /// let mut model = Llarva::random(config, tokenizer, 0, false, &candle_core::Device::Cpu)?;
    /// assert_eq!(model.decode_threads(), DecodeThreads::One);
    /// model.set_decode_threads(DecodeThreads::for_machine());
    /// # Ok::<(), llarva_model::ModelError>(())
    /// ```
    pub fn set_decode_threads(&mut self, threads: DecodeThreads) {
        self.language_model.set_decode_threads(threads);
    }

    /// Shares `other`'s decoding helper (or its lack of one): a model rebuilt from another
    /// (an adapter added, applied or merged) decodes as it did, without a second thread.
    pub(crate) fn share_decode_threads(&mut self, other: &Llarva) {
        self.language_model
            .share_decode_threads(&other.language_model);
    }

    /// The decoder.
    pub fn language_model(&self) -> &Llama {
        &self.language_model
    }

    /// The base weights' store.
    pub fn base_store(&self) -> &ParamStore {
        &self.base
    }

    /// The adapter, if any.
    pub fn adapter(&self) -> Option<&Adapter> {
        self.adapter.as_ref()
    }

    /// The normalisation statistics, if any.
    pub fn stats(&self) -> Option<&NormStats> {
        self.stats.as_ref()
    }

    /// Sets the normalisation statistics.
    pub fn set_stats(&mut self, stats: Option<NormStats>) {
        self.stats = stats;
    }

    /// The training-mode switch shared by the model's layers (dropout).
    pub fn mode(&self) -> &TrainingMode {
        &self.mode
    }

    /// Detaches the vision tower's output from the graph (`true`), so a training step whose
    /// optimizer skips the tower does not run its backward pass; the [`crate::Trainer`] sets
    /// it from [`crate::TrainConfig::frozen`] before each step. Values are unchanged.
    pub fn set_vision_frozen(&self, frozen: bool) {
        self.vision_frozen.store(frozen, Ordering::Relaxed);
    }

    /// The variables an optimizer should update: every weight of a trainable base, plus the
    /// adapter's.
    pub fn trainable_vars(&self) -> Vec<Var> {
        let mut vars = self.base.vars();
        if let Some(a) = &self.adapter {
            vars.extend(a.store.vars());
        }
        vars
    }

    /// The trainable variables by name (adapter names as in the model, not PEFT's).
    pub fn named_trainable_vars(&self) -> Vec<(String, Var)> {
        // BatchNorms' running statistics are variables of a trainable store, never trained.
        let mut vars: Vec<(String, Var)> = self
            .base
            .named_vars()
            .into_iter()
            .filter(|(name, _)| !is_running_statistic(name))
            .collect();
        if let Some(a) = &self.adapter {
            vars.extend(a.store.named_vars());
        }
        vars
    }

    /// Sets this model's vision tower from the `vision_tower.*` tensors of `tensors` (a
    /// pre-trained encoder to start step 1 from, as [`crate::ImageBc`] trains one); the
    /// other tensors are ignored. Returns how many weights were copied.
    ///
    /// # Errors
    /// [`ModelError::Config`] when the model's vision weights are not trainable variables,
    /// when `tensors` lacks one of them, or when a shape differs.
    pub fn init_vision_tower(
        &self,
        tensors: &std::collections::BTreeMap<String, Tensor>,
    ) -> Result<usize> {
        let vars: Vec<(String, Var)> = self
            .base
            .named_vars()
            .into_iter()
            .filter(|(name, _)| name.starts_with(VISION_TOWER))
            .collect();
        if vars.is_empty() {
            return Err(ModelError::Config(
                "the model's vision tower is frozen; build it trainable to initialise it".into(),
            ));
        }
        for (name, var) in &vars {
            let Some(tensor) = tensors.get(name) else {
                return Err(ModelError::Config(format!(
                    "the vision weights lack {name} (they hold {} vision_tower tensors, the model needs {})",
                    tensors.keys().filter(|k| k.starts_with(VISION_TOWER)).count(),
                    vars.len()
                )));
            };
            if tensor.dims() != var.dims() {
                return Err(ModelError::Config(format!(
                    "{name} is {:?} in the vision weights but {:?} in the model (another vision_config?)",
                    tensor.dims(),
                    var.dims()
                )));
            }
            var.set(&tensor.to_dtype(var.dtype())?)?;
        }
        if let Tower::Conv(tower) = &self.vision {
            tower.load_running(tensors)?;
        }
        Ok(vars.len())
    }

    /// Every base weight: a snapshot of the current values.
    ///
    /// # Errors
    /// Only on backend failure while copying trainable weights.
    pub fn base_tensors(&self) -> Result<std::collections::BTreeMap<String, Tensor>> {
        let mut tensors = self.base.tensors()?;
        if let Tower::Conv(tower) = &self.vision {
            // The running statistics move outside the store: their current values.
            tensors.extend(tower.running_tensors()?);
        }
        Ok(tensors)
    }

    /// The bytes the base weights take in memory ([`crate::Precision`]: 2 a value for f16
    /// matrices, 4 for f32), without the adapter.
    pub fn weight_bytes(&self) -> usize {
        self.base.bytes()
    }

    /// The same model with the adapter folded into the base weights (`W + (alpha/r) B A`,
    /// the adapter's projector replacing the base's), frozen, without adapter.
    ///
    /// # Errors
    /// On a shape mismatch between an adapter and its weight.
    pub fn merge_adapter(&self) -> Result<Llarva> {
        let mut tensors = self.base_tensors()?;
        if let Some(adapter) = &self.adapter {
            let scale = adapter.config.scale();
            let lora = adapter.store.tensors()?;
            for (name, a) in &lora {
                if let Some(module) = name.strip_suffix(".lora_A.weight") {
                    let b = lora
                        .get(&format!("{module}.lora_B.weight"))
                        .ok_or_else(|| {
                            ModelError::Config(format!("adapter has {name} but no lora_B"))
                        })?;
                    let key = format!("{module}.weight");
                    let w = tensors.get(&key).ok_or_else(|| {
                        ModelError::Config(format!("adapter targets {module}, not in the base"))
                    })?;
                    // In f32, then back to the base's precision (f16 matrices stay f16).
                    let update = (b.matmul(a)? * scale)?;
                    let merged = (w.to_dtype(update.dtype())? + update)?.to_dtype(w.dtype())?;
                    tensors.insert(key, merged);
                } else if !name.contains(".lora_") {
                    tensors.insert(name.clone(), a.clone());
                }
            }
        }
        let mut model = Llarva::new(
            self.config.clone(),
            self.tokenizer.clone(),
            ParamStore::from_tensors(tensors, false),
            None,
            &self.device,
        )?;
        model.stats = self.stats.clone();
        model.set_kernels(self.kernels());
        model.share_decode_threads(self);
        Ok(model)
    }

    pub(crate) fn from_parts(
        config: LlarvaConfig,
        tokenizer: Tokenizer,
        base: ParamStore,
        adapter: Option<Adapter>,
        stats: Option<NormStats>,
        device: &Device,
    ) -> Result<Llarva> {
        let mut model = Llarva::new(config, tokenizer, base, adapter, device)?;
        model.stats = stats;
        Ok(model)
    }
}

/// Two orthonormal directions of `dim` values drawn from `seed`: the axes of the ordered
/// number rows ([`orthonormal`]'s first two).
fn orthonormal_pair(dim: usize, seed: u64) -> [Vec<f64>; 2] {
    let mut axes = orthonormal(dim, 2, seed).into_iter();
    let d0 = axes.next().unwrap_or_default();
    let d1 = axes.next().unwrap_or_default();
    [d0, d1]
}

/// `count` orthonormal directions of `dim` values drawn from `seed` (Gram-Schmidt on normal
/// draws, each against those before it).
pub(crate) fn orthonormal(dim: usize, count: usize, seed: u64) -> Vec<Vec<f64>> {
    let mut rng = llarva_nn::SplitMix64::new(seed ^ 0x6f72_6469_6e61_6c00);
    let mut axes: Vec<Vec<f64>> = Vec::with_capacity(count);
    for _ in 0..count {
        let mut v: Vec<f64> = (0..dim).map(|_| rng.next_normal()).collect();
        for a in &axes {
            let along: f64 = v.iter().zip(a).map(|(x, y)| x * y).sum();
            v.iter_mut().zip(a).for_each(|(x, y)| *x -= along * y);
        }
        let n = v.iter().map(|x| x * x).sum::<f64>().sqrt().max(1e-12);
        v.iter_mut().for_each(|x| *x /= n);
        axes.push(v);
    }
    axes
}
