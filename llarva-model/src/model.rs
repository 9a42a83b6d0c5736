//! The combined model: vision encoder -> projector -> image embeddings spliced into the prompt
//! at the `<image>` token -> Llama decoder, with the training loss and constrained generation.
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;

use candle_core::{DType, Device, Tensor, Var};
use image::RgbImage;
use llarva_prompt::{
    AnswerShape, Grounding, ImageSize, Instruction, Point, Response, ResponsePrefix,
};

use crate::config::Config;
use crate::error::{ModelError, Result};
use crate::llama::{KvCache, Llama, LoraSource};
use crate::lora::{LoraConfig, Mode};
use crate::stats::NormStats;
use crate::store::{ParamStore, SplitMix64};
use crate::tokenizer::{Tokenizer, IMAGE_TOKEN};
use crate::vision::{Projector, VisionTransformer};

/// A LoRA adapter: its hyper-parameters and its trainable store (A/B of every targeted
/// Linear, and the projector, which LLaVA trains fully).
#[derive(Debug, Clone)]
pub struct Adapter {
    /// The adapter's hyper-parameters.
    pub config: LoraConfig,
    /// The adapter's tensors, under their module paths.
    pub store: ParamStore,
}

/// One training example, tokenised: the preprocessed image, the prompt ids (with one image
/// token) and the answer ids (end-of-sequence included), which alone are supervised.
#[derive(Debug, Clone)]
pub struct TrainExample {
    /// `3 x size x size`, normalised.
    pub image: Tensor,
    /// The prompt, beginning-of-sequence and one image token included.
    pub prompt: Vec<u32>,
    /// The answer, end-of-sequence included.
    pub answer: Vec<u32>,
    /// The camera image before preprocessing, kept for augmentation (`None`: never augmented).
    pub source: Option<std::sync::Arc<RgbImage>>,
    /// Where the answer points, for the decoder's pointing loss ([`Config::pointing_weight`];
    /// `None`: no pointing target).
    pub pointing: Option<Pointing>,
}

/// Where an example's answer points: the target of the decoder's pointing loss
/// ([`Config::pointing_weight`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Pointing {
    /// The answer token (index into [`TrainExample::answer`]) whose predicting state points:
    /// the state one position before it (for token 0, the prompt's last), which must know
    /// where the answer goes.
    pub answer_token: usize,
    /// The image token the answer is about (patch index, row-major).
    pub patch: u32,
}

/// The pointing head: query and key maps of the decoder's last states, whose scaled dot
/// products score the image tokens for one answer state.
#[derive(Debug, Clone)]
struct PointingHead {
    query: Tensor,
    key: Tensor,
}

/// Width of the pointing head's queries and keys.
const POINTING_WIDTH: usize = 64;

/// How to choose each token.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Sampling {
    /// The most likely allowed token.
    Greedy,
    /// Sampling from the smallest set of allowed tokens whose probability reaches `top_p`,
    /// after dividing logits by `temperature`.
    TopP {
        /// Softmax temperature (positive).
        temperature: f64,
        /// Nucleus mass in `(0, 1]`.
        top_p: f64,
    },
}

/// Generation settings.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GenerationConfig {
    /// How tokens are chosen.
    pub sampling: Sampling,
    /// Seed of the sampler.
    pub seed: u64,
    /// The most tokens to generate before giving up.
    pub max_new_tokens: usize,
    /// With an actions-first answer, stop once the actions are written (the answer then has
    /// no trace): the trace trains as an auxiliary target but costs no inference time.
    pub stop_after_actions: bool,
}

impl Default for GenerationConfig {
    fn default() -> Self {
        GenerationConfig {
            sampling: Sampling::Greedy,
            seed: 0,
            max_new_tokens: 2048,
            stop_after_actions: false,
        }
    }
}

/// What generation produced.
#[derive(Debug, Clone, PartialEq)]
pub struct Generation {
    /// The answer text.
    pub text: String,
    /// The answer's token ids.
    pub tokens: Vec<u32>,
    /// Tokens in the prompt (image embeddings included).
    pub prompt_positions: usize,
    /// Passes through the decoder, the prompt's prefill included: one per answer token
    /// without jump-forward decoding ([`Llarva::set_jump_forward`]), one per choice with it.
    pub forwards: usize,
}

/// Tokens grouped by their first character, for fast masking.
#[derive(Debug, Clone)]
struct ConstrainedVocab {
    by_first: Vec<Vec<(u32, String)>>,
}

impl ConstrainedVocab {
    fn new(tokenizer: &Tokenizer) -> ConstrainedVocab {
        let mut by_first = vec![Vec::new(); 128];
        for (id, surface) in tokenizer.surfaces().iter().enumerate() {
            // Special tokens never belong to an answer.
            if surface.is_empty()
                || (surface.starts_with('<') && surface.len() > 1 && surface.ends_with('>'))
            {
                continue;
            }
            if let Some(first) = surface.chars().next().filter(char::is_ascii) {
                by_first[first as usize].push((id as u32, surface.clone()));
            }
        }
        ConstrainedVocab { by_first }
    }

    /// Every token that keeps `prefix` a valid prefix, with the state after it. At the start
    /// of the answer a token may also bring one leading space (SentencePiece's `▁The` after
    /// `ASSISTANT:`), which is not part of the answer.
    fn allowed(&self, prefix: &ResponsePrefix) -> Vec<(u32, ResponsePrefix)> {
        let mut out = Vec::new();
        for c in prefix.allowed().iter() {
            for (id, surface) in &self.by_first[c as usize] {
                let mut next = *prefix;
                if next.push_str(surface).is_ok() {
                    out.push((*id, next));
                }
            }
        }
        if prefix.consumed() == 0 {
            for (id, surface) in &self.by_first[usize::from(b' ')] {
                let rest = &surface[1..];
                let mut next = *prefix;
                if !rest.is_empty() && next.push_str(rest).is_ok() {
                    out.push((*id, next));
                }
            }
        }
        out
    }
}

/// The LLARVA model.
///
/// ```
/// use candle_core::Device;
/// use llarva_model::{Config, Llarva, Tokenizer};
/// use llarva_prompt::Instruction;
///
/// let tokenizer = Tokenizer::grammar()?;
/// let mut config = Config::llarva_tiny(tokenizer.vocab_size());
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
    config: Config,
    tokenizer: Tokenizer,
    vision: VisionTransformer,
    projector: Projector,
    language_model: Llama,
    base: ParamStore,
    adapter: Option<Adapter>,
    stats: Option<NormStats>,
    mode: Mode,
    /// Whether training leaves the vision tower as it is ([`Trainable::set_frozen`]): its
    /// output is then detached, so the backward pass stops at the projector.
    vision_frozen: Arc<AtomicBool>,
    device: Device,
    vocab: ConstrainedVocab,
    pointing_head: Option<PointingHead>,
    /// Whether decoding appends grammar-forced text without logits ([`Llarva::set_jump_forward`]).
    jump_forward: bool,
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
        config: Config,
        tokenizer: Tokenizer,
        base: ParamStore,
        adapter: Option<Adapter>,
        device: &Device,
    ) -> Result<Llarva> {
        config.validate()?;
        if tokenizer.vocab_size() > config.text_config.vocab_size {
            return Err(ModelError::Config(format!(
                "the tokenizer has {} tokens but text_config.vocab_size is {}",
                tokenizer.vocab_size(),
                config.text_config.vocab_size
            )));
        }
        let mode = Mode::new(0x5eed);
        let vb = base.var_builder(device);
        let vision = VisionTransformer::new(
            &config.vision_config,
            config.vision_layers_used(),
            vb.pp("vision_tower"),
            &mode,
        )?;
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
                query: head.get_with_hints((POINTING_WIDTH, d), "query.weight", init)?,
                key: head.get_with_hints((POINTING_WIDTH, d), "key.weight", init)?,
            })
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
            jump_forward: true,
        })
    }

    /// A randomly initialised model, reproducible from `seed`; `trainable` makes every weight
    /// a variable (full training), otherwise the weights are frozen tensors.
    ///
    /// # Errors
    /// As [`Llarva::new`].
    pub fn random(
        config: Config,
        tokenizer: Tokenizer,
        seed: u64,
        trainable: bool,
        device: &Device,
    ) -> Result<Llarva> {
        Llarva::new(
            config,
            tokenizer,
            ParamStore::random(seed, trainable),
            None,
            device,
        )
    }

    /// The same model with its base frozen and a fresh LoRA adapter (B = 0, so the outputs do
    /// not change) on the decoder Linears that `lora` targets; the projector moves into the
    /// adapter, trainable, starting from the base's values. An existing adapter is merged into
    /// the base first.
    ///
    /// # Errors
    /// As [`Llarva::new`].
    pub fn with_new_adapter(&self, lora: LoraConfig, seed: u64) -> Result<Llarva> {
        if lora.r == 0 {
            return Err(ModelError::Config("LoRA rank r must be at least 1".into()));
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
        Ok(model)
    }

    /// The model's configuration.
    pub fn config(&self) -> &Config {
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
    pub fn kernels(&self) -> crate::fused::Kernels {
        self.language_model.kernels()
    }

    /// Switches the kernels of the vision encoder's attention and the decoder's differentiable
    /// pass: [`Kernels::Fused`](crate::fused::Kernels::Fused) (the default) or the plain-op
    /// reference.
    pub fn set_kernels(&mut self, kernels: crate::fused::Kernels) {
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

    /// The tokens constrained decoding allows after `prefix`, with the state after each.
    pub(crate) fn allowed_tokens(&self, prefix: &ResponsePrefix) -> Vec<(u32, ResponsePrefix)> {
        self.vocab.allowed(prefix)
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
    pub fn mode(&self) -> &Mode {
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
        let mut vars: Vec<(String, Var)> = self.base.named_vars().into_iter().collect();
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
        Ok(vars.len())
    }

    /// Every base weight: a snapshot of the current values.
    ///
    /// # Errors
    /// Only on backend failure while copying trainable weights.
    pub fn base_tensors(&self) -> Result<std::collections::BTreeMap<String, Tensor>> {
        Ok(self.base.tensors()?)
    }

    /// Preprocesses an image for this model (pad to square, resize, normalise).
    ///
    /// # Errors
    /// Only on backend failure.
    pub fn preprocess(&self, image: &RgbImage) -> Result<Tensor> {
        crate::preprocess::preprocess(
            image,
            self.config.vision_config.image_size as u32,
            self.config.image_mean,
            self.config.image_std,
            &self.device,
        )
    }

    /// Image embeddings at the decoder's width: `batch x patches x hidden` for `images`
    /// (`batch x 3 x size x size`).
    ///
    /// # Errors
    /// When the images have the wrong size.
    pub fn image_features(&self, images: &Tensor) -> Result<Tensor> {
        let mut features = self.vision.forward(images)?;
        if self.vision_frozen.load(Ordering::Relaxed) {
            // No gradient flows into a tower the optimizer skips: its backward pass is saved.
            features = features.detach();
        }
        Ok(self.projector.forward(&features)?)
    }

    /// [`Llarva::image_features`] without a backward pass: the vision encoder's layers each
    /// run as one function over their weights in place (what prediction uses).
    pub(crate) fn image_features_inference(&self, images: &Tensor) -> Result<Tensor> {
        Ok(self
            .projector
            .forward(&self.vision.forward_inference(images)?)?)
    }

    /// The prompt ids for an instruction as the model reads it (already normalised): the
    /// beginning-of-sequence token, then the template with one image token.
    ///
    /// # Errors
    /// [`ModelError::Tokenizer`].
    pub fn prompt_ids(&self, instruction: &Instruction) -> Result<Vec<u32>> {
        self.question_ids(&instruction.to_text(&self.config.answer_format))
    }

    /// The prompt ids for any question text: beginning of sequence, then the template around
    /// the text with one image token.
    fn question_ids(&self, text: &str) -> Result<Vec<u32>> {
        let prompt = self.config.prompt_template.prompt(IMAGE_TOKEN, text);
        let mut ids: Vec<u32> = self.config.text_config.bos_token_id.into_iter().collect();
        ids.extend(self.tokenizer.encode(&prompt)?);
        Ok(ids)
    }

    /// A training example of a grounding question ([`Grounding`]): where in `image` the named
    /// object is, answered with the point `at` (pixels of `image`). Co-trained with the robot
    /// records, it teaches the decoder to find what a task names in its image tokens, with a
    /// short sequence and a dense target.
    ///
    /// ```
    /// use llarva_model::{Config, Llarva, Tokenizer};
    /// use llarva_prompt::{Grounding, Point};
    /// let tokenizer = Tokenizer::grammar()?;
    /// let model = Llarva::random(Config::llarva_micro(tokenizer.vocab_size()), tokenizer, 0, true, &candle_core::Device::Cpu)?;
    /// let image = image::RgbImage::new(32, 32);
    /// let example = model.grounding_example(image, &Grounding::new("red sphere"), Point { x: 3, y: 20 })?;
    /// assert_eq!(model.tokenizer().decode(&example.answer)?, "[3, 20]</s>");
    /// # Ok::<(), llarva_model::ModelError>(())
    /// ```
    ///
    /// # Errors
    /// [`ModelError::Tokenizer`]; backend failures of the preprocessing.
    pub fn grounding_example(
        &self,
        image: RgbImage,
        question: &Grounding,
        at: Point,
    ) -> Result<TrainExample> {
        let prompt = self.question_ids(&question.to_text())?;
        let mut answer = self.tokenizer.encode(&Grounding::answer_text(at))?;
        answer.extend(self.config.text_config.eos_token_id);
        // The state after `[` writes x: it is the one that must know where the object is.
        let pointing = Pointing {
            answer_token: self.tokenizer.encode("[")?.len(),
            patch: self.patch_of(at, image.dimensions()),
        };
        Ok(TrainExample {
            image: self.preprocess(&image)?,
            prompt,
            answer,
            source: Some(std::sync::Arc::new(image)),
            pointing: Some(pointing),
        })
    }

    /// The image token (row-major patch index) that shows pixel `at` of an image of `size`.
    fn patch_of(&self, at: Point, (width, height): (u32, u32)) -> u32 {
        let side = self.config.vision_config.patches_per_side();
        let cell = |v: i32, extent: u32| {
            let v = (f64::from(v.max(0)) + 0.5) / f64::from(extent.max(1)) * side as f64;
            (v as usize).min(side - 1)
        };
        (cell(at.y, height) * side + cell(at.x, width)) as u32
    }

    /// Answers a grounding question: the most likely x among the integer tokens inside the
    /// image's width after `[`, then the most likely y inside its height after `x, ` (two
    /// forward passes). What a model co-trained on [`Llarva::grounding_example`]s has learnt
    /// to find.
    ///
    /// # Errors
    /// [`ModelError::Generation`] when the tokenizer has no integer tokens for the image's
    /// size; backend failures.
    pub fn point_at(&self, image: &RgbImage, question: &Grounding) -> Result<Point> {
        let pixels = self.preprocess(image)?;
        let (width, height) = image.dimensions();
        let mut ids = self.question_ids(&question.to_text())?;
        ids.extend(self.tokenizer.encode("[")?);
        let x = self.likeliest_integer(&pixels, &ids, width)?;
        ids.extend(self.tokenizer.encode(&format!("{x}, "))?);
        let y = self.likeliest_integer(&pixels, &ids, height)?;
        Ok(Point { x, y })
    }

    /// The integer token below `bound` (canonical digits, one token) the model ranks first
    /// after `ids`.
    fn likeliest_integer(&self, image: &Tensor, ids: &[u32], bound: u32) -> Result<i32> {
        let logits = self.logits(image, ids)?;
        let last = logits.get(logits.dim(0)? - 1)?.to_vec1::<f32>()?;
        let canonical = |s: &str| s == "0" || !s.starts_with('0');
        self.tokenizer
            .surfaces()
            .iter()
            .zip(&last)
            .filter_map(|(surface, score)| {
                let value = surface.parse::<u32>().ok()?;
                (canonical(surface) && value < bound).then_some((value, *score))
            })
            .max_by(|a, b| a.1.total_cmp(&b.1))
            .map(|(value, _)| value as i32)
            .ok_or_else(|| {
                ModelError::Generation(format!(
                    "the tokenizer has no integer tokens below {bound} to point with"
                ))
            })
    }

    /// The decoder's input for `ids` with `features` (`patches x hidden`) in place of the one
    /// image token: `(ids.len() - 1 + patches) x hidden`.
    ///
    /// # Errors
    /// [`ModelError::ImageToken`] unless `ids` holds exactly one image token.
    pub fn embed_sequence(&self, ids: &[u32], features: &Tensor) -> Result<Tensor> {
        let token = self.config.image_token_index;
        let positions: Vec<usize> = ids
            .iter()
            .enumerate()
            .filter(|(_, id)| **id == token)
            .map(|(i, _)| i)
            .collect();
        let [at] = positions[..] else {
            return Err(ModelError::ImageToken {
                token,
                found: positions.len(),
            });
        };
        let vocab = self.config.text_config.vocab_size as u32;
        if let Some(bad) = ids.iter().find(|id| **id >= vocab && **id != token) {
            return Err(ModelError::Config(format!(
                "token id {bad} is outside the vocabulary of {vocab}"
            )));
        }
        // The image token itself may lie outside the embedding table (llava-hf's 32000 does
        // not, but a tokenizer's added token might): it is never embedded.
        let mut parts = Vec::with_capacity(3);
        if at > 0 {
            parts.push(self.embed_ids(&ids[..at])?);
        }
        parts.push(features.clone());
        if at + 1 < ids.len() {
            parts.push(self.embed_ids(&ids[at + 1..])?);
        }
        Ok(Tensor::cat(&parts, 0)?)
    }

    fn embed_ids(&self, ids: &[u32]) -> Result<Tensor> {
        let t = Tensor::new(ids, &self.device)?;
        Ok(self.language_model.embed(&t)?)
    }

    /// Tokenises one example: the instruction and answer normalised with the model's
    /// statistics (when it has some) and written in the model's answer format.
    ///
    /// # Errors
    /// [`ModelError::MissingStats`] or [`ModelError::Tokenizer`].
    pub fn example(
        &self,
        image: Tensor,
        instruction: &Instruction,
        response: &Response,
    ) -> Result<TrainExample> {
        let (instruction, response) = match &self.stats {
            Some(stats) => stats.normalize(instruction, response)?,
            None => (instruction.clone(), response.clone()),
        };
        let prompt = self.prompt_ids(&instruction)?;
        let mut answer = self
            .tokenizer
            .encode(&response.to_text(&self.config.answer_format))?;
        answer.extend(self.config.text_config.eos_token_id);
        Ok(TrainExample {
            image,
            prompt,
            answer,
            source: None,
            pointing: None,
        })
    }

    /// [`Llarva::example`] from a camera image, kept so that training can augment it.
    ///
    /// # Errors
    /// As [`Llarva::example`].
    pub fn example_from_image(
        &self,
        image: RgbImage,
        instruction: &Instruction,
        response: &Response,
    ) -> Result<TrainExample> {
        let mut example = self.example(self.preprocess(&image)?, instruction, response)?;
        // Before it writes anything, the answer's first state should know where the episode
        // ends: the trace's last point.
        if let Some(end) = response.trace.as_ref().and_then(|t| t.last()) {
            example.pointing = Some(Pointing {
                answer_token: 0,
                patch: self.patch_of(*end, image.dimensions()),
            });
        }
        example.source = Some(std::sync::Arc::new(image));
        Ok(example)
    }

    /// Training examples from parsed dataset records (llarva-prompt's [`Sample`]s with an
    /// answer), images read from `image_root`. Records without answer are skipped.
    ///
    /// [`Sample`]: llarva_prompt::Sample
    ///
    /// # Errors
    /// [`ModelError::Data`] for a record without image, [`ModelError::Image`] naming an
    /// image that does not load.
    pub fn examples_from_samples(
        &self,
        samples: &[llarva_prompt::Sample],
        image_root: &std::path::Path,
    ) -> Result<Vec<TrainExample>> {
        let mut out = Vec::with_capacity(samples.len());
        for sample in samples {
            let Some(response) = &sample.response else {
                continue;
            };
            let Some(relative) = &sample.image else {
                return Err(ModelError::Data(format!(
                    "record {:?} has no image",
                    sample.id
                )));
            };
            let image = load_image(&image_root.join(relative))?;
            out.push(self.example_from_image(image, &sample.instruction, response)?);
        }
        Ok(out)
    }

    /// Mean next-token cross-entropy over the answer tokens of `batch` (right-padded; the
    /// language-model head runs only at supervised positions).
    ///
    /// # Errors
    /// [`ModelError::Data`] for an empty batch or an example without answer tokens.
    pub fn loss(&self, batch: &[TrainExample]) -> Result<Tensor> {
        if batch.is_empty() {
            return Err(ModelError::Data("empty batch".into()));
        }
        let images: Vec<&Tensor> = batch.iter().map(|e| &e.image).collect();
        let features = self.image_features(&Tensor::stack(&images, 0)?)?;
        let patches = features.dim(1)?;
        let hidden = self.config.text_config.hidden_size;
        let mut sequences = Vec::with_capacity(batch.len());
        let mut positions = Vec::new();
        let mut targets = Vec::new();
        let mut lengths = Vec::with_capacity(batch.len());
        for (i, example) in batch.iter().enumerate() {
            if example.answer.is_empty() {
                return Err(ModelError::Data(format!(
                    "example {i} has no answer tokens"
                )));
            }
            let ids: Vec<u32> = example
                .prompt
                .iter()
                .chain(&example.answer)
                .copied()
                .collect();
            let seq = self.embed_sequence(&ids, &features.get(i)?)?;
            lengths.push(seq.dim(0)?);
            sequences.push(seq);
        }
        let max_len = lengths.iter().copied().max().unwrap_or(0);
        let mut padded = Vec::with_capacity(batch.len());
        for (i, (seq, len)) in sequences.into_iter().zip(&lengths).enumerate() {
            let example = &batch[i];
            // Answer token j sits at position prompt - 1 + patches + j in the expanded
            // sequence; the hidden state one before predicts it.
            let first = example.prompt.len() - 1 + patches;
            for (j, token) in example.answer.iter().enumerate() {
                positions.push((i * max_len + first + j - 1) as u32);
                targets.push(*token);
            }
            padded.push(if *len < max_len {
                let pad = Tensor::zeros((max_len - len, hidden), DType::F32, &self.device)?;
                Tensor::cat(&[&seq, &pad], 0)?
            } else {
                seq
            });
        }
        let x = Tensor::stack(&padded, 0)?;
        let states = self.language_model.forward_embeds(&x, None)?;
        let states = states.reshape((batch.len() * max_len, hidden))?;
        let positions = Tensor::new(positions, &self.device)?;
        let logits = self
            .language_model
            .logits(&states.index_select(&positions, 0)?)?;
        let targets = Tensor::new(targets, &self.device)?;
        let loss = candle_nn::loss::cross_entropy(&logits, &targets)?;
        match &self.pointing_head {
            Some(head) => match self.pointing_loss(head, batch, &states, max_len, patches)? {
                Some(pointing) => Ok((loss + (pointing * self.config.pointing_weight)?)?),
                None => Ok(loss),
            },
            None => Ok(loss),
        }
    }

    /// The pointing loss of the examples in `batch` that have a target: each one's answer
    /// state scores its image tokens through the pointing head, and the cross-entropy of
    /// those scores against the target patch. `None` when no example points.
    fn pointing_loss(
        &self,
        head: &PointingHead,
        batch: &[TrainExample],
        states: &Tensor,
        max_len: usize,
        patches: usize,
    ) -> Result<Option<Tensor>> {
        let image_id = self.config.image_token_index;
        let (mut answer_at, mut image_at, mut targets) = (Vec::new(), Vec::new(), Vec::new());
        for (i, example) in batch.iter().enumerate() {
            let Some(pointing) = example.pointing else {
                continue;
            };
            if pointing.answer_token >= example.answer.len() || pointing.patch as usize >= patches {
                return Err(ModelError::Data(format!(
                    "example {i} points from answer token {} at patch {}, outside its {} answer tokens and {patches} patches",
                    pointing.answer_token,
                    pointing.patch,
                    example.answer.len()
                )));
            }
            let image = example.prompt.iter().position(|t| *t == image_id).ok_or(
                ModelError::ImageToken {
                    token: image_id,
                    found: 0,
                },
            )?;
            let first = i * max_len + example.prompt.len() - 1 + patches;
            answer_at.push((first + pointing.answer_token - 1) as u32);
            image_at.extend((0..patches).map(|p| (i * max_len + image + p) as u32));
            targets.push(pointing.patch);
        }
        if targets.is_empty() {
            return Ok(None);
        }
        let n = targets.len();
        let answer = states.index_select(&Tensor::new(answer_at, &self.device)?, 0)?;
        let image = states.index_select(&Tensor::new(image_at, &self.device)?, 0)?;
        let query = answer
            .matmul(&head.query.t()?)?
            .reshape((n, 1, POINTING_WIDTH))?;
        let keys = image
            .matmul(&head.key.t()?)?
            .reshape((n, patches, POINTING_WIDTH))?;
        let scores = (query.matmul(&keys.transpose(1, 2)?)? / (POINTING_WIDTH as f64).sqrt())?
            .reshape((n, patches))?;
        let targets = Tensor::new(targets, &self.device)?;
        Ok(Some(candle_nn::loss::cross_entropy(&scores, &targets)?))
    }

    /// Logits at every position of the sequence `ids` with `image` (`3 x size x size`) at the
    /// image token: `positions x vocab`.
    ///
    /// # Errors
    /// As [`Llarva::embed_sequence`].
    pub fn logits(&self, image: &Tensor, ids: &[u32]) -> Result<Tensor> {
        let features = self.image_features(&image.unsqueeze(0)?)?;
        let x = self.embed_sequence(ids, &features.get(0)?)?.unsqueeze(0)?;
        let states = self.language_model.forward_embeds(&x, None)?;
        Ok(self.language_model.logits(&states.get(0)?)?)
    }

    /// Writes an answer of `shape` after `prompt` with a KV cache, every token masked to those
    /// that keep the text a valid prefix; stops when the answer is complete. A token that the
    /// grammar forces (a label, a separator) costs no forward of its own: it goes through the
    /// decoder with the next chosen token.
    ///
    /// # Errors
    /// [`ModelError::Generation`] when no token fits (a tokenizer without single-character
    /// tokens) or the answer is not complete after `max_new_tokens`.
    pub fn generate(
        &self,
        image: &Tensor,
        prompt: &[u32],
        shape: AnswerShape,
        generation: &GenerationConfig,
    ) -> Result<Generation> {
        let mut rng = SplitMix64::new(generation.seed);
        let sampling = generation.sampling;
        self.decode_loop(
            image,
            prompt,
            shape,
            generation.max_new_tokens,
            generation.stop_after_actions,
            |scores, candidates, _| {
                Ok(scores.map_or(0, |s| choose(s, candidates, sampling, &mut rng)))
            },
        )
    }

    /// The log-probability of `answer` after `prompt` under constrained decoding (the model's
    /// distribution renormalised over the allowed tokens at each step), computed along the same
    /// path as [`Llarva::generate`]: the prefill, then cached steps that skip forced tokens.
    /// Ranks candidate answers, and measures decoding cost for an answer of known length.
    ///
    /// # Errors
    /// [`ModelError::Generation`] when `answer` is not a complete answer of `shape` in this
    /// tokenizer's greedy segmentation.
    pub fn score_answer(
        &self,
        image: &Tensor,
        prompt: &[u32],
        shape: AnswerShape,
        answer: &str,
    ) -> Result<f64> {
        Ok(self.score(image, prompt, shape, answer)?.0)
    }

    /// [`Llarva::score_answer`] with the decoding it went through.
    pub(crate) fn score(
        &self,
        image: &Tensor,
        prompt: &[u32],
        shape: AnswerShape,
        answer: &str,
    ) -> Result<(f64, Generation)> {
        let ids = self.tokenizer.encode(answer)?;
        let mut log_prob = 0f64;
        let generation = self.decode_loop(
            image,
            prompt,
            shape,
            ids.len(),
            false,
            |scores, candidates, step| {
                let want = ids.get(step).copied();
                let pick = candidates
                    .iter()
                    .position(|(id, _)| Some(*id) == want)
                    .ok_or_else(|| {
                        ModelError::Generation(format!(
                            "token {want:?} at step {step} of {answer:?} is not allowed there"
                        ))
                    })?;
                // A forced token has probability 1 under the renormalised distribution.
                let Some(scores) = scores else {
                    return Ok(pick);
                };
                let logit = |id: u32| {
                    scores
                        .get(id as usize)
                        .copied()
                        .unwrap_or(f32::NEG_INFINITY)
                };
                let max = candidates
                    .iter()
                    .map(|(id, _)| logit(*id))
                    .fold(f32::NEG_INFINITY, f32::max);
                let total: f64 = candidates
                    .iter()
                    .map(|(id, _)| f64::from(logit(*id) - max).exp())
                    .sum();
                let chosen = f64::from(logit(candidates[pick].0) - max);
                log_prob += chosen - total.ln();
                Ok(pick)
            },
        )?;
        if generation.tokens != ids {
            return Err(ModelError::Generation(format!(
                "{answer:?} is complete after {} of its {} tokens",
                generation.tokens.len(),
                ids.len()
            )));
        }
        Ok((log_prob, generation))
    }

    /// The decoding loop behind [`Llarva::generate`] and [`Llarva::score_answer`]. `pick`
    /// chooses among the allowed tokens from the logits of the position before; it gets no
    /// logits where the grammar leaves no choice. Text the grammar forces (a label, a
    /// separator, closing brackets: [`ResponsePrefix::forced`]) goes in as the tokenizer
    /// segments it, without logits, and the tokens since the last choice go through the
    /// decoder together when the next choice needs logits; the prompt's prefill takes the
    /// answer's forced opening with it (jump-forward decoding, as in SGLang).
    fn decode_loop(
        &self,
        image: &Tensor,
        prompt: &[u32],
        shape: AnswerShape,
        max_new_tokens: usize,
        stop_after_actions: bool,
        mut pick: impl FnMut(Option<&[f32]>, &[(u32, ResponsePrefix)], usize) -> Result<usize>,
    ) -> Result<Generation> {
        let mut prefix = ResponsePrefix::new(shape)?;
        let features = self.image_features_inference(&image.unsqueeze(0)?)?;
        let prompt_embeds = self.embed_sequence(prompt, &features.get(0)?)?;
        let prompt_positions = prompt_embeds.dim(0)?;
        let mut cache = KvCache::new();
        // What the decoder has not seen yet: the prompt until the first choice, then the
        // tokens chosen or forced since the last choice.
        let mut unseen_prompt = Some(prompt_embeds);
        let mut unseen: Vec<u32> = Vec::new();
        let mut tokens: Vec<u32> = Vec::new();
        let mut text = String::new();
        let mut first_tokens = std::collections::HashMap::new();
        let mut forwards = 0;
        'answer: while !prefix.is_complete() {
            let forced = prefix.forced();
            let run = match forced.is_empty() || !self.jump_forward {
                true => None,
                false => self
                    .tokenizer
                    .forced_tokens(
                        tokens.last().copied(),
                        &forced,
                        &continuations(prefix, &forced),
                        &mut first_tokens,
                    )?
                    .filter(|run| !run.is_empty()),
            };
            let steps: Vec<Option<u32>> = match run {
                Some(run) => run.into_iter().map(Some).collect(),
                None => vec![None],
            };
            for step in steps {
                if tokens.len() >= max_new_tokens {
                    return Err(ModelError::Generation(format!(
                        "the answer was not complete after {max_new_tokens} tokens: {text:?}"
                    )));
                }
                if prompt_positions + tokens.len()
                    >= self.config.text_config.max_position_embeddings
                {
                    return Err(ModelError::Generation(format!(
                        "the context of {} positions is full before the answer is complete: \
                         {text:?}",
                        self.config.text_config.max_position_embeddings
                    )));
                }
                let candidates = match step {
                    Some(token) => {
                        let surface = &self.tokenizer.surfaces()[token as usize];
                        let mut next = prefix;
                        let body = match prefix.consumed() {
                            0 => surface.strip_prefix(' ').unwrap_or(surface),
                            _ => surface,
                        };
                        if next.push_str(body).is_err() {
                            return Err(ModelError::Generation(format!(
                                "the forced text {forced:?} does not follow {text:?} as \
                                 tokenised ({surface:?})"
                            )));
                        }
                        vec![(token, next)]
                    }
                    None => self.vocab.allowed(&prefix),
                };
                if candidates.is_empty() {
                    return Err(ModelError::Generation(format!(
                        "no token of the vocabulary can follow {text:?}"
                    )));
                }
                let index = if candidates.len() == 1 && self.jump_forward {
                    pick(None, &candidates, tokens.len())?
                } else {
                    let mut parts = Vec::with_capacity(2);
                    parts.extend(unseen_prompt.take());
                    if !unseen.is_empty() {
                        parts.push(self.embed_ids(&unseen)?);
                        unseen.clear();
                    }
                    let x = Tensor::cat(&parts, 0)?.unsqueeze(0)?;
                    let state = self.language_model.forward_embeds_last(&x, &mut cache)?;
                    forwards += 1;
                    let scores = self.language_model.step_logits(&state)?;
                    pick(Some(&scores), &candidates, tokens.len())?
                };
                let (token, next) = candidates[index.min(candidates.len() - 1)];
                prefix = next;
                tokens.push(token);
                unseen.push(token);
                let surface = &self.tokenizer.surfaces()[token as usize];
                text.push_str(if text.is_empty() {
                    surface.strip_prefix(' ').unwrap_or(surface)
                } else {
                    surface
                });
                if prefix.is_complete() || (stop_after_actions && actions_done(&prefix, &text)) {
                    break 'answer;
                }
            }
        }
        Ok(Generation {
            text,
            tokens,
            prompt_positions,
            forwards,
        })
    }

    /// The answer shape for an instruction as the model reads it and an image of `size`.
    ///
    /// # Errors
    /// [`ModelError::MissingStats`] when the model has statistics but none for this robot.
    pub fn answer_shape(&self, instruction: &Instruction, size: ImageSize) -> Result<AnswerShape> {
        let action_dim = match &self.stats {
            Some(stats) => stats.action_dim(instruction)?,
            None => self.config.default_action_dim,
        };
        Ok(AnswerShape::for_instruction(instruction, action_dim, size)
            .with_format(self.config.answer_format))
    }

    /// Predicts the trace (in pixels of `image`) and the next actions (in the robot's units),
    /// greedily.
    ///
    /// # Errors
    /// [`ModelError::MissingStats`] for a robot or control mode the checkpoint has no
    /// statistics for; [`ModelError::Generation`].
    pub fn predict(&self, image: &RgbImage, instruction: &Instruction) -> Result<Response> {
        self.predict_with(image, instruction, &GenerationConfig::default())
    }

    /// [`Llarva::predict`] with explicit generation settings.
    ///
    /// # Errors
    /// As [`Llarva::predict`].
    pub fn predict_with(
        &self,
        image: &RgbImage,
        instruction: &Instruction,
        generation: &GenerationConfig,
    ) -> Result<Response> {
        instruction.check()?;
        let normalized = match &self.stats {
            Some(stats) => stats.normalize_instruction(instruction)?,
            None => instruction.clone(),
        };
        let (width, height) = image.dimensions();
        let shape = self.answer_shape(instruction, ImageSize { width, height })?;
        let pixels = self.preprocess(image)?;
        let prompt = self.prompt_ids(&normalized)?;
        let out = self.generate(&pixels, &prompt, shape, generation)?;
        let response = Response::parse(&out.text)?;
        match &self.stats {
            Some(stats) => stats.denormalize(instruction, &response),
            None => Ok(response),
        }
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
                    let merged = (w + (b.matmul(a)? * scale)?)?;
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
        Ok(model)
    }

    pub(crate) fn from_parts(
        config: Config,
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

/// What may follow `forced` after `prefix`, up to the next choice: each allowed character
/// with the text the grammar then forces (none once the answer is complete).
fn continuations(prefix: ResponsePrefix, forced: &str) -> Vec<String> {
    let mut end = prefix;
    if end.push_str(forced).is_err() {
        return Vec::new();
    }
    end.allowed()
        .iter()
        .map(|c| {
            let mut next = end;
            next.push(c);
            format!("{c}{}", next.forced())
        })
        .collect()
}

/// Whether an actions-first answer has just closed its actions (only the trace label may
/// follow).
fn actions_done(prefix: &ResponsePrefix, text: &str) -> bool {
    let shape = prefix.shape();
    shape.trace
        && shape.format.order == llarva_prompt::AnswerOrder::ActionsFirst
        && text.ends_with(']')
        && text.starts_with("The next action step")
        && !text.contains("The trajectory")
        && {
            let mut probe = *prefix;
            probe.push_str(". The trajectory: [").is_ok()
        }
}

/// Reads an image file as RGB.
///
/// # Errors
/// [`ModelError::Image`] naming the file.
pub fn load_image(path: &std::path::Path) -> Result<RgbImage> {
    image::open(path)
        .map(|i| i.to_rgb8())
        .map_err(|source| ModelError::Image {
            path: path.to_path_buf(),
            source,
        })
}

/// Picks an index into `candidates` from `scores` (logits by token id).
fn choose(
    scores: &[f32],
    candidates: &[(u32, ResponsePrefix)],
    sampling: Sampling,
    rng: &mut SplitMix64,
) -> usize {
    let logit = |i: usize| {
        scores
            .get(candidates[i].0 as usize)
            .copied()
            .unwrap_or(f32::NEG_INFINITY)
    };
    let greedy = || {
        (0..candidates.len())
            .max_by(|&a, &b| logit(a).total_cmp(&logit(b)))
            .unwrap_or(0)
    };
    match sampling {
        Sampling::Greedy => greedy(),
        Sampling::TopP { temperature, top_p } => {
            if temperature <= 0.0 || !temperature.is_finite() {
                return greedy();
            }
            let max = (0..candidates.len())
                .map(logit)
                .fold(f32::NEG_INFINITY, f32::max);
            let mut probs: Vec<(usize, f64)> = (0..candidates.len())
                .map(|i| (i, (f64::from(logit(i) - max) / temperature).exp()))
                .collect();
            let total: f64 = probs.iter().map(|p| p.1).sum();
            if !(total > 0.0 && total.is_finite()) {
                return greedy();
            }
            probs.sort_by(|a, b| b.1.total_cmp(&a.1));
            let mut kept = Vec::new();
            let mut mass = 0.0;
            for (i, p) in probs {
                kept.push((i, p / total));
                mass += p / total;
                if mass >= top_p.clamp(0.0, 1.0) {
                    break;
                }
            }
            let mut draw = rng.next_f64() * mass;
            for (i, p) in &kept {
                if draw < *p {
                    return *i;
                }
                draw -= p;
            }
            kept.last().map_or(0, |k| k.0)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::IndexOp;

    /// The vision encoder's inference path matches its per-op forward, over a batch of two,
    /// with 3 heads and 10 positions.
    #[test]
    fn vision_inference_path_matches_the_per_op_forward() -> Result<()> {
        let tokenizer = Tokenizer::grammar()?;
        let mut config = Config::llarva_micro(tokenizer.vocab_size());
        let v = &mut config.vision_config;
        (v.hidden_size, v.intermediate_size, v.num_hidden_layers) = (48, 80, 2);
        (v.num_attention_heads, v.image_size) = (3, 48);
        let model = Llarva::random(config, tokenizer, 5, false, &Device::Cpu)?;
        let images = Tensor::randn(0f32, 1.0, (2, 3, 48, 48), &Device::Cpu)?;
        let want = model.vision.forward(&images)?;
        let got = model.vision.forward_inference(&images)?;
        assert_eq!(got.dims(), want.dims());
        let err = (&got - &want)?.sqr()?.sum_all()?.to_scalar::<f32>()?.sqrt();
        let norm = want.sqr()?.sum_all()?.to_scalar::<f32>()?.sqrt();
        assert!(err <= 1e-5 * norm, "{err} against {norm}");
        Ok(())
    }

    /// Jump-forward decoding through the KV cache writes the answer that uncached forwards
    /// write, and scores it with the same log-probability.
    #[test]
    fn skipping_forced_tokens_matches_one_forward_per_token() -> Result<()> {
        let tokenizer = Tokenizer::grammar()?;
        let config = Config::llarva_micro(tokenizer.vocab_size());
        let model = Llarva::random(config, tokenizer, 3, false, &Device::Cpu)?;
        let image = RgbImage::from_fn(32, 32, |x, y| {
            image::Rgb([(x * 8) as u8, (y * 8) as u8, 90])
        });
        let pixels = model.preprocess(&image)?;
        for order in [
            llarva_prompt::AnswerOrder::TraceFirst,
            llarva_prompt::AnswerOrder::ActionsFirst,
        ] {
            let instruction = Instruction::example();
            let size = ImageSize {
                width: 32,
                height: 32,
            };
            let mut shape = model.answer_shape(&instruction, size)?;
            shape.format.order = order;
            let prompt = model.prompt_ids(&instruction)?;
            let generation =
                model.generate(&pixels, &prompt, shape, &GenerationConfig::default())?;

            // One uncached forward per choice, forced text appended as tokenised: greedy, or
            // along `want`; returns the tokens, their log-probability renormalised over the
            // allowed tokens, and the count of forced tokens.
            let reference = |want: Option<&[u32]>| -> Result<(Vec<u32>, f64, usize)> {
                let mut prefix = ResponsePrefix::new(shape)?;
                let (mut ids, mut tokens, mut log_prob) = (prompt.clone(), vec![], 0f64);
                let mut forced = 0;
                while !prefix.is_complete() {
                    // The forced text as the tokenizer segments it, no logits needed.
                    let text = prefix.forced();
                    let run = match text.is_empty() {
                        true => None,
                        false => model
                            .tokenizer()
                            .forced_tokens(
                                tokens.last().copied(),
                                &text,
                                &continuations(prefix, &text),
                                &mut std::collections::HashMap::new(),
                            )?
                            .filter(|run| !run.is_empty()),
                    };
                    if let Some(run) = run {
                        for token in run {
                            let surface = &model.tokenizer().surfaces()[token as usize];
                            assert!(prefix.push_str(surface).is_ok(), "{surface:?}");
                            ids.push(token);
                            tokens.push(token);
                            forced += 1;
                        }
                        continue;
                    }
                    let logits = model.logits(&pixels, &ids)?;
                    let last: Vec<f32> = logits.i(logits.dim(0)? - 1)?.to_vec1()?;
                    let candidates = model.allowed_tokens(&prefix);
                    let logit = |i: usize| f64::from(last[candidates[i].0 as usize]);
                    let index = match want {
                        Some(want) => candidates
                            .iter()
                            .position(|c| Some(&c.0) == want.get(tokens.len()))
                            .ok_or_else(|| {
                                ModelError::Generation(format!(
                                    "{:?} is not allowed after {:?}",
                                    want.get(tokens.len())
                                        .map(|&w| model.tokenizer().surfaces()[w as usize].clone()),
                                    model.tokenizer().decode(&tokens)
                                ))
                            })?,
                        None => (0..candidates.len())
                            .max_by(|&a, &b| logit(a).total_cmp(&logit(b)))
                            .unwrap_or(0),
                    };
                    let max = logit(index).max(logit(0));
                    let total: f64 = (0..candidates.len()).map(|i| (logit(i) - max).exp()).sum();
                    log_prob += logit(index) - max - total.ln();
                    let (token, next) = candidates[index];
                    ids.push(token);
                    tokens.push(token);
                    prefix = next;
                }
                Ok((tokens, log_prob, forced))
            };
            let (greedy, _, forced) = reference(None)?;
            assert!(forced > 5, "{order:?}: only {forced} forced tokens");
            assert_eq!(generation.tokens, greedy, "{order:?}");
            let ids = model.tokenizer().encode(&generation.text)?;
            let (_, log_prob, _) = reference(Some(&ids))?;
            let scored = model.score_answer(&pixels, &prompt, shape, &generation.text)?;
            assert!(
                (scored - log_prob).abs() < 1e-3 * (1.0 + log_prob.abs()),
                "{order:?}: {scored} against {log_prob}"
            );
        }
        Ok(())
    }
}
