//! A vision transformer with a regression head: one camera image (and optionally the robot's
//! current state) in, `K` points of the end-effector's visual trace and the next action out,
//! trained with mean squared error.
//!
//! It has two uses:
//! - **vision pre-training** (step 0 of the default model): trace points only, no state and no
//!   action ([`ImageBcConfig::trace_only`]). The target depends only on where the gripper and
//!   the objects are in the image, so the encoder must learn to find them; its
//!   `vision_tower.*` weights then start step 1 ([`Llarva::init_vision_tower`]). This stands in
//!   for the pre-trained CLIP encoder that LLaVA starts from and that a model trained from
//!   scratch on a laptop does not have.
//! - **the image-only behaviour-cloning baseline** (the paper's Image-BC row): the same network
//!   with the current joint state as input and the action as output
//!   ([`ImageBcConfig::baseline`]), with no language and no history.
//!
//! Either can also read the task as a bag of words ([`ImageBcConfig::task_words`]). Without
//! them the model cannot know which of a scene's objects the task names (every simulated task
//! picks its target by colour among distractors), so that is the image-only baseline's ceiling
//! by design; with them it is a language-conditioned baseline, and a step-0 target that is not
//! ambiguous.
//!
//! The encoder's weights use [`Llarva`]'s names (`vision_tower.vision_model.*`), the head's
//! `head.*`. A saved model is a folder: `image_bc.json` (the configuration),
//! `model.safetensors`, and `normalization.json` when it regresses actions or reads states.
//!
//! [`Llarva`]: crate::Llarva
//! [`Llarva::init_vision_tower`]: crate::Llarva::init_vision_tower
use std::collections::BTreeMap;
use std::path::Path;
use std::sync::Arc;

use candle_core::{Device, Module, Tensor, Var};
use candle_nn::VarBuilder;
use image::RgbImage;
use llarva_prompt::{Instruction, Point, Response};
use serde::{Deserialize, Serialize};

use crate::config::{LlarvaConfig, VisionConfig};
use crate::error::{ModelError, Result};
use crate::stats::NormStats;
use crate::vision::VisionTransformer;
use llarva_nn::Augment;
use llarva_nn::Trainable;
use llarva_nn::TrainingMode;
use llarva_nn::{read_safetensors, safetensors_bytes, write_atomic, write_json};
use llarva_nn::{ParamStore, SplitMix64};

/// The file that holds an [`ImageBc`]'s configuration.
pub const IMAGE_BC_CONFIG: &str = "image_bc.json";

/// The shape of an [`ImageBc`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ImageBcConfig {
    /// The vision encoder (the same as the LLARVA model's it pre-trains for).
    pub vision_config: VisionConfig,
    /// Per-channel mean of the image normalisation.
    pub image_mean: [f32; 3],
    /// Per-channel standard deviation of the image normalisation.
    pub image_std: [f32; 3],
    /// Trace points regressed, evenly spaced in time from now to the end of the episode
    /// (0: none).
    pub trace_points: usize,
    /// Action components regressed, in normalised units (0: none).
    pub action_dim: usize,
    /// Components of the current state read as input, in normalised units (0: none).
    pub state_dim: usize,
    /// Words the head reads the task by, as a bag of words: one input per word, 1 when the
    /// task names it (empty: the task is not read, as in the paper's image-only baseline).
    /// With the words, the model knows which of the scene's objects the task is about. They
    /// scale and shift every patch feature (FiLM, Perez et al. 2018: a colour word can then
    /// light up the patches of its colour before the head reads them) and are inputs of the
    /// head's MLP as well.
    #[serde(default)]
    pub task_words: Vec<String>,
    /// Whether the head reads the mean of the patch features instead of every patch in its
    /// place. Pooled, where things are must be written into the features themselves (the
    /// position embeddings let the encoder do so), which is what a decoder's attention, a
    /// weighted mean over the patches, can read; in place, the head's own weights per patch
    /// tell the positions apart.
    #[serde(default)]
    pub pooled: bool,
    /// When above 0, the head reads the patches through this many attention readouts instead
    /// (in place of `pooled` and the per-patch weights): each readout's query (learnt, plus one
    /// made from the task words when the model reads them) scores every patch's key, and the
    /// readout is the softmax-weighted mean of the patches' values (`reduce` wide) and of
    /// their centres (x, y in -1..1), a spatial soft-argmax. Finding "the purple sphere" is then
    /// one query matching the patches of its colour, the readout a decoder's attention makes.
    #[serde(default)]
    pub attention_heads: usize,
    /// Weight of a pointing loss on the first attention readout (0: none): the cross-entropy
    /// of its logits over the patches against the patch where the trace ends, which teaches
    /// the query to find the named object directly rather than through the regression alone.
    /// With it, the trace's end point is the centre that readout attends to plus the MLP's
    /// offset.
    #[serde(default)]
    pub pointing_weight: f64,
    /// Width each patch feature is reduced to when the head reads the patches in place (the
    /// reduced features of every patch, in order, are then its input), and the width of each
    /// attention readout's values.
    pub reduce: usize,
    /// Hidden width of the head's two-layer MLP.
    pub hidden: usize,
    /// Weight of the action error against the trace error.
    pub action_weight: f64,
}

impl ImageBcConfig {
    /// Vision pre-training for `model`'s encoder: `trace_points` trace points from the image
    /// alone.
    pub fn trace_only(model: &LlarvaConfig, trace_points: usize) -> ImageBcConfig {
        ImageBcConfig {
            vision_config: model.vision_config.clone(),
            image_mean: model.image_mean,
            image_std: model.image_std,
            trace_points,
            action_dim: 0,
            state_dim: 0,
            task_words: Vec::new(),
            pooled: false,
            attention_heads: 0,
            pointing_weight: 0.0,
            reduce: 16,
            hidden: 256,
            action_weight: 1.0,
        }
    }

    /// The image-only behaviour-cloning baseline with `model`'s encoder: the image and the
    /// current state in, `trace_points` trace points (an auxiliary target; 0 for none) and
    /// the action out.
    pub fn baseline(
        model: &LlarvaConfig,
        trace_points: usize,
        action_dim: usize,
        state_dim: usize,
    ) -> ImageBcConfig {
        ImageBcConfig {
            action_dim,
            state_dim,
            ..ImageBcConfig::trace_only(model, trace_points)
        }
    }

    /// Numbers the head writes: two per trace point, then the action.
    pub fn outputs(&self) -> usize {
        2 * self.trace_points + self.action_dim
    }

    /// Numbers the head reads besides the image: the state, then the task's bag of words.
    pub fn inputs(&self) -> usize {
        self.state_dim + self.task_words.len()
    }

    /// The distinct words of `tasks`, sorted: the [`ImageBcConfig::task_words`] of a model
    /// that reads them.
    ///
    /// ```
    /// let words = llarva_model::ImageBcConfig::task_vocabulary(["reach the red target", "Reach the blue one"]);
    /// assert_eq!(words, ["blue", "one", "reach", "red", "target", "the"]);
    /// ```
    pub fn task_vocabulary<'a>(tasks: impl IntoIterator<Item = &'a str>) -> Vec<String> {
        let words: std::collections::BTreeSet<String> =
            tasks.into_iter().flat_map(task_words_of).collect();
        words.into_iter().collect()
    }

    /// Checks the sizes: among them, at most [`MAX_TRACE_POINTS`] trace points.
    ///
    /// # Errors
    /// [`ModelError::Config`] naming the field at fault.
    pub fn validate(&self) -> Result<()> {
        self.vision_config.validate()?;
        if self.trace_points > MAX_TRACE_POINTS {
            return Err(ModelError::Config(format!(
                "image-BC trace_points {} is above the {MAX_TRACE_POINTS} accepted",
                self.trace_points
            )));
        }
        if self.outputs() == 0 {
            return Err(ModelError::Config(
                "an image-BC model needs trace_points or action_dim above 0".into(),
            ));
        }
        if !(self.pointing_weight.is_finite() && self.pointing_weight >= 0.0) {
            return Err(ModelError::Config(format!(
                "image-BC pointing_weight {} must be a number >= 0",
                self.pointing_weight
            )));
        }
        if self.pointing_weight > 0.0 && (self.attention_heads == 0 || self.trace_points == 0) {
            return Err(ModelError::Config(
                "image-BC pointing_weight needs attention_heads and trace_points above 0".into(),
            ));
        }
        if self.pooled && self.attention_heads > 0 {
            return Err(ModelError::Config(
                "an image-BC head reads the patches pooled or through attention, not both".into(),
            ));
        }
        if self.reduce == 0 || self.hidden == 0 {
            return Err(ModelError::Config(
                "image-BC reduce and hidden must be at least 1".into(),
            ));
        }
        Ok(())
    }
}

/// The most trace points an [`ImageBcConfig`] regresses (the release writes 30): its output
/// layer grows with them, and a count from a flag is bounded before it allocates (issue 42).
pub const MAX_TRACE_POINTS: usize = 1024;

/// The lower-case words of a task text.
fn task_words_of(task: &str) -> impl Iterator<Item = String> + '_ {
    task.split(|c: char| !c.is_alphanumeric())
        .filter(|w| !w.is_empty())
        .map(str::to_lowercase)
}

/// One training example of an [`ImageBc`]: the preprocessed image, the inputs besides it and
/// the regression target, all normalised.
#[derive(Debug, Clone)]
pub struct ImageBcExample {
    /// The preprocessed image, `3 x size x size`.
    pub image: Tensor,
    /// The camera image before preprocessing, kept for augmentation.
    pub source: Option<Arc<RgbImage>>,
    /// The inputs besides the image ([`ImageBcConfig::inputs`]): the current state
    /// (`state_dim` values), then 0 or 1 for each of the task words.
    pub state: Vec<f32>,
    /// The trace points (x, y in -1..1 of the image) then the action.
    pub target: Vec<f32>,
}

/// The vision transformer with its regression head: one camera image (and optionally the
/// robot's current state) in, `K` trace points and the next action out.
///
/// Two uses: pre-training the vision encoder on trace points alone
/// ([`ImageBcConfig::trace_only`]; [`crate::Llarva::init_vision_tower`] then starts a LLARVA
/// model from its `vision_tower.*` weights, in place of the pre-trained CLIP a laptop-trained
/// model does not have), and the paper's image-only behaviour-cloning baseline
/// ([`ImageBcConfig::baseline`]: no language, no history). A saved model is a folder:
/// `image_bc.json`, `model.safetensors`, and `normalization.json` when it regresses actions or
/// reads states.
///
/// ```
/// use llarva_model::{LlarvaConfig, ImageBc, ImageBcConfig};
/// use llarva_prompt::{Instruction, Response};
///
/// let mut model_config = LlarvaConfig::llarva_micro(64);
/// model_config.vision_config.image_size = 32;
/// let model = ImageBc::random(ImageBcConfig::trace_only(&model_config, 4), 7, true)?;
/// let image = image::RgbImage::new(48, 32);
/// let example = model.example(image.clone(), &Instruction::example(), &Response::example())?;
/// let loss = model.loss_of(&[example])?.to_scalar::<f32>()?;
/// assert!(loss.is_finite());
/// let answer = model.predict(&image, &Instruction::example())?;
/// assert_eq!(answer.trace.map(|t| t.len()), Some(4));
/// # Ok::<(), llarva_model::ModelError>(())
/// ```
#[derive(Debug, Clone)]
pub struct ImageBc {
    config: ImageBcConfig,
    vision: VisionTransformer,
    reduce: Option<candle_nn::Linear>,
    film: Option<candle_nn::Linear>,
    attention: Option<Readout>,
    fc1: candle_nn::Linear,
    fc2: candle_nn::Linear,
    store: ParamStore,
    stats: Option<NormStats>,
    device: Device,
}

impl ImageBc {
    fn from_store(config: ImageBcConfig, store: ParamStore, device: &Device) -> Result<ImageBc> {
        config.validate()?;
        let vb = store.var_builder(device);
        let vc = &config.vision_config;
        let vision = VisionTransformer::new(
            vc,
            vc.num_hidden_layers,
            vb.pp("vision_tower"),
            &TrainingMode::new(0),
        )?;
        let head = vb.pp("head");
        let mut attention = None;
        let (reduce, features) = if config.attention_heads > 0 {
            let readout = Readout::new(&config, head.pp("attention"), device)?;
            let features = config.attention_heads * (config.reduce + 2);
            attention = Some(readout);
            (None, features)
        } else if config.pooled {
            (None, vc.hidden_size)
        } else {
            let reduce = candle_nn::linear(vc.hidden_size, config.reduce, head.pp("reduce"))?;
            (Some(reduce), vc.num_patches() * config.reduce)
        };
        let film = if config.task_words.is_empty() {
            None
        } else {
            Some(candle_nn::linear(
                config.task_words.len(),
                2 * vc.hidden_size,
                head.pp("film"),
            )?)
        };
        let fc1 = candle_nn::linear(features + config.inputs(), config.hidden, head.pp("fc1"))?;
        let fc2 = candle_nn::linear(config.hidden, config.outputs(), head.pp("fc2"))?;
        Ok(ImageBc {
            config,
            vision,
            reduce,
            film,
            attention,
            fc1,
            fc2,
            store,
            stats: None,
            device: device.clone(),
        })
    }

    /// A randomly initialised model on the CPU, reproducible from `seed`; `trainable` makes
    /// every weight a variable.
    ///
    /// # Errors
    /// [`ModelError::Config`] for inconsistent sizes.
    pub fn random(config: ImageBcConfig, seed: u64, trainable: bool) -> Result<ImageBc> {
        ImageBc::from_store(config, ParamStore::random(seed, trainable), &Device::Cpu)
    }

    /// Loads a folder written by [`ImageBc::save`]; `trainable` makes the weights variables
    /// (to resume training).
    ///
    /// # Errors
    /// [`ModelError::Io`] or [`ModelError::Json`] naming the file, [`ModelError::Candle`]
    /// naming a missing weight.
    pub fn load(dir: impl AsRef<Path>, trainable: bool) -> Result<ImageBc> {
        let dir = dir.as_ref();
        let config_path = dir.join(IMAGE_BC_CONFIG);
        let text = llarva_nn::read_folder_text(dir, IMAGE_BC_CONFIG, llarva_nn::MAX_JSON_BYTES)?;
        let config: ImageBcConfig =
            serde_json::from_str(&text).map_err(|source| ModelError::Json {
                path: config_path.clone(),
                source,
            })?;
        let device = Device::Cpu;
        let weights = llarva_nn::inside_folder(dir, "model.safetensors")?;
        let tensors = read_safetensors(&weights, &device)?;
        let mut model = ImageBc::from_store(
            config,
            ParamStore::from_tensors(tensors, trainable),
            &device,
        )?;
        let stats_path = llarva_nn::inside_folder(dir, "normalization.json")?;
        if stats_path.exists() {
            model.stats = Some(NormStats::from_file(&stats_path)?);
        }
        Ok(model)
    }

    /// Saves `image_bc.json`, `model.safetensors` and, when set, `normalization.json` to `dir`.
    ///
    /// # Errors
    /// [`ModelError::Io`] naming the file.
    pub fn save(&self, dir: impl AsRef<Path>) -> Result<()> {
        let dir = dir.as_ref();
        std::fs::create_dir_all(dir).map_err(|e| ModelError::io(dir, e))?;
        write_json(&dir.join(IMAGE_BC_CONFIG), &self.config)?;
        if let Some(stats) = &self.stats {
            write_json(&dir.join("normalization.json"), stats)?;
        }
        let path = dir.join("model.safetensors");
        Ok(write_atomic(
            &path,
            &safetensors_bytes(&self.store.tensors()?, &path)?,
        )?)
    }

    /// The configuration.
    pub fn config(&self) -> &ImageBcConfig {
        &self.config
    }

    /// The normalisation statistics of actions and states (needed when the model regresses
    /// actions or reads states).
    pub fn stats(&self) -> Option<&NormStats> {
        self.stats.as_ref()
    }

    /// Sets the statistics.
    pub fn set_stats(&mut self, stats: Option<NormStats>) {
        self.stats = stats;
    }

    /// Every weight, current values (`vision_tower.*` and `head.*`).
    ///
    /// # Errors
    /// Only on backend failure.
    pub fn tensors(&self) -> Result<BTreeMap<String, Tensor>> {
        Ok(self.store.tensors()?)
    }

    /// Preprocesses an image as the LLARVA model would.
    ///
    /// # Errors
    /// [`ModelError::Data`] for an empty image.
    pub fn preprocess(&self, image: &RgbImage) -> Result<Tensor> {
        llarva_nn::preprocess(
            image,
            self.config.vision_config.image_size as u32,
            self.config.image_mean,
            self.config.image_std,
            &self.device,
        )
        .map_err(ModelError::from)
    }

    /// The head's outputs for `images` (`batch x 3 x size x size`) and the other inputs
    /// `states` (`batch x inputs`: the state then the task's words; ignored when there are
    /// none): `batch x outputs`.
    ///
    /// # Errors
    /// When the shapes do not fit.
    pub fn forward(&self, images: &Tensor, states: &Tensor) -> Result<Tensor> {
        Ok(self.forward_with_logits(images, states)?.0)
    }

    /// [`ImageBc::forward`] and, with attention readouts, the first readout's logits over the
    /// patches (`batch x patches`, row by row): where the model looks.
    ///
    /// # Errors
    /// When the shapes do not fit.
    pub fn forward_with_logits(
        &self,
        images: &Tensor,
        states: &Tensor,
    ) -> Result<(Tensor, Option<Tensor>)> {
        let features = self.vision.forward(images)?;
        let (b, patches, d) = features.dims3()?;
        let words = (!self.config.task_words.is_empty())
            .then(|| states.narrow(1, self.config.state_dim, self.config.task_words.len()))
            .transpose()?;
        let features = match (&self.film, &words) {
            (Some(film), Some(words)) => {
                let gb = film.forward(words)?;
                let gamma = (gb.narrow(1, 0, d)? + 1.0)?.unsqueeze(1)?;
                let beta = gb.narrow(1, d, d)?.unsqueeze(1)?;
                features.broadcast_mul(&gamma)?.broadcast_add(&beta)?
            }
            _ => features,
        };
        let (mut logits, mut pointed) = (None, None);
        let reduced = match (&self.attention, &self.reduce) {
            (Some(readout), _) => {
                let (read, scores, at) = readout.forward(&features, words.as_ref())?;
                logits = Some(scores);
                pointed = Some(at);
                read
            }
            (None, Some(reduce)) => reduce
                .forward(&features)?
                .gelu_erf()?
                .reshape((b, patches * self.config.reduce))?,
            (None, None) => features.mean(1)?,
        };
        let input = if self.config.inputs() > 0 {
            Tensor::cat(&[&reduced, states], 1)?
        } else {
            reduced
        };
        let mut out = self.fc2.forward(&self.fc1.forward(&input)?.gelu_erf()?)?;
        if let (Some(at), true) = (pointed, self.config.pointing_weight > 0.0) {
            // The trace's end point is where the first readout looks plus the MLP's offset.
            let end = 2 * self.config.trace_points - 2;
            let rest = self.config.outputs() - end - 2;
            let mut parts = vec![out.narrow(1, end, 2)?.add(&at)?];
            if end > 0 {
                parts.insert(0, out.narrow(1, 0, end)?);
            }
            if rest > 0 {
                parts.push(out.narrow(1, end + 2, rest)?);
            }
            out = Tensor::cat(&parts, 1)?;
        }
        Ok((out, logits))
    }

    /// The inputs besides the image: the normalised current state, then the task's words.
    fn state_of(&self, instruction: &Instruction) -> Result<Vec<f32>> {
        let mut inputs = Vec::with_capacity(self.config.inputs());
        if self.config.state_dim > 0 {
            inputs.extend(self.current_state(instruction)?);
        }
        if !self.config.task_words.is_empty() {
            let named: std::collections::BTreeSet<String> =
                task_words_of(&instruction.task).collect();
            inputs.extend(self.config.task_words.iter().map(|w| {
                if named.contains(w) {
                    1.0
                } else {
                    0.0
                }
            }));
        }
        Ok(inputs)
    }

    fn current_state(&self, instruction: &Instruction) -> Result<Vec<f32>> {
        let stats = self.needed_stats()?;
        let normed = stats.normalize_instruction(instruction)?;
        let state = normed.history.last().ok_or_else(|| {
            ModelError::Data("the instruction has no state in its history".into())
        })?;
        if state.len() != self.config.state_dim {
            return Err(ModelError::Data(format!(
                "the state has {} values, the model reads {}",
                state.len(),
                self.config.state_dim
            )));
        }
        Ok(state.iter().map(|v| *v as f32).collect())
    }

    fn needed_stats(&self) -> Result<&NormStats> {
        self.stats.as_ref().ok_or_else(|| {
            ModelError::Config(
                "this image-BC model reads states or writes actions but has no normalisation statistics".into(),
            )
        })
    }

    /// One training example from a camera image and a record's instruction and answer.
    ///
    /// # Errors
    /// [`ModelError::Data`] when the answer has no trace (and the model regresses one), an
    /// action or state of another size, or no action; [`ModelError::MissingStats`].
    pub fn example(
        &self,
        image: RgbImage,
        instruction: &Instruction,
        response: &Response,
    ) -> Result<ImageBcExample> {
        let mut target = Vec::with_capacity(self.config.outputs());
        if self.config.trace_points > 0 {
            let trace = response
                .trace
                .as_deref()
                .filter(|t| !t.is_empty())
                .ok_or_else(|| {
                    ModelError::Data(
                        "the answer has no trace; make the demos with traces, or train with no trace points".into(),
                    )
                })?;
            let (w, h) = image.dimensions();
            for (x, y) in resample(trace, self.config.trace_points) {
                target.push((x / f64::from(w.max(1)) * 2.0 - 1.0) as f32);
                target.push((y / f64::from(h.max(1)) * 2.0 - 1.0) as f32);
            }
        }
        if self.config.action_dim > 0 {
            let stats = self.needed_stats()?;
            let (_, normed) = stats.normalize(instruction, response)?;
            let action = normed
                .actions
                .first()
                .ok_or_else(|| ModelError::Data("the answer has no action".into()))?;
            if action.len() != self.config.action_dim {
                return Err(ModelError::Data(format!(
                    "the action has {} values, the model writes {}",
                    action.len(),
                    self.config.action_dim
                )));
            }
            target.extend(action.iter().map(|v| *v as f32));
        }
        Ok(ImageBcExample {
            image: self.preprocess(&image)?,
            state: self.state_of(instruction)?,
            source: Some(Arc::new(image)),
            target,
        })
    }

    /// Mean squared error over `batch`: the trace part plus `action_weight` times the action
    /// part, each averaged over its components.
    ///
    /// # Errors
    /// [`ModelError::Data`] for an empty batch.
    pub fn loss_of(&self, batch: &[ImageBcExample]) -> Result<Tensor> {
        if batch.is_empty() {
            return Err(ModelError::Data("empty batch".into()));
        }
        let images: Vec<&Tensor> = batch.iter().map(|e| &e.image).collect();
        let images = Tensor::stack(&images, 0)?;
        let n = batch.len();
        let states: Vec<f32> = batch.iter().flat_map(|e| e.state.iter().copied()).collect();
        let states = Tensor::from_vec(states, (n, self.config.inputs()), &self.device)?;
        let targets: Vec<f32> = batch
            .iter()
            .flat_map(|e| e.target.iter().copied())
            .collect();
        let targets = Tensor::from_vec(targets, (n, self.config.outputs()), &self.device)?;
        let (out, logits) = self.forward_with_logits(&images, &states)?;
        let errors = (out - targets)?.sqr()?;
        let trace = 2 * self.config.trace_points;
        let mut loss = None;
        if trace > 0 {
            loss = Some(errors.narrow(1, 0, trace)?.mean_all()?);
        }
        if let (Some(logits), true) = (logits, trace > 0 && self.config.pointing_weight > 0.0) {
            let side = self.config.vision_config.patches_per_side();
            let cell = |v: f32| {
                ((v + 1.0) / 2.0 * side as f32)
                    .floor()
                    .clamp(0.0, side as f32 - 1.0) as u32
            };
            let patches: Vec<u32> = batch
                .iter()
                .map(|e| cell(e.target[trace - 2]) + side as u32 * cell(e.target[trace - 1]))
                .collect();
            let patches = Tensor::from_vec(patches, n, &self.device)?;
            let pointing =
                (candle_nn::loss::cross_entropy(&logits, &patches)? * self.config.pointing_weight)?;
            loss = Some(match loss {
                Some(l) => (l + pointing)?,
                None => pointing,
            });
        }
        if self.config.action_dim > 0 {
            let action = (errors
                .narrow(1, trace, self.config.action_dim)?
                .mean_all()?
                * self.config.action_weight)?;
            loss = Some(match loss {
                Some(l) => (l + action)?,
                None => action,
            });
        }
        loss.ok_or_else(|| ModelError::Config("the model regresses nothing".into()))
    }

    /// The trace (`trace_points` points, in pixels of `image`) and the next action (in the
    /// robot's units) for `image` and `instruction` (only its current state is read, and its
    /// task when the model reads task words).
    ///
    /// # Errors
    /// As [`ImageBc::example`].
    pub fn predict(&self, image: &RgbImage, instruction: &Instruction) -> Result<Response> {
        let pixels = self.preprocess(image)?.unsqueeze(0)?;
        let state = self.state_of(instruction)?;
        let states = Tensor::from_vec(state, (1, self.config.inputs()), &self.device)?;
        let out: Vec<f32> = self.forward(&pixels, &states)?.squeeze(0)?.to_vec1()?;
        let (w, h) = image.dimensions();
        let trace = (self.config.trace_points > 0).then(|| {
            out[..2 * self.config.trace_points]
                .chunks(2)
                .map(|p| Point {
                    x: ((f64::from(p[0]) + 1.0) / 2.0 * f64::from(w)).round() as i32,
                    y: ((f64::from(p[1]) + 1.0) / 2.0 * f64::from(h)).round() as i32,
                })
                .collect()
        });
        let mut response = Response {
            trace,
            actions: Vec::new(),
        };
        if self.config.action_dim > 0 {
            let action = out[2 * self.config.trace_points..]
                .iter()
                .map(|v| f64::from(*v))
                .collect();
            response.actions.push(action);
            response = self.needed_stats()?.denormalize(instruction, &response)?;
        }
        Ok(response)
    }
}

/// Width of each attention readout's queries and keys.
const READOUT_KEY_DIM: usize = 32;

/// The attention readouts of [`ImageBcConfig::attention_heads`].
#[derive(Debug, Clone)]
struct Readout {
    heads: usize,
    values: usize,
    key: candle_nn::Linear,
    value: candle_nn::Linear,
    /// The learnt part of the queries, `heads * READOUT_KEY_DIM`.
    query: Tensor,
    /// The task words' part, when the model reads them.
    query_words: Option<candle_nn::Linear>,
    /// Patch centres, `patches x 2`, x then y in -1..1.
    centres: Tensor,
}

impl Readout {
    fn new(config: &ImageBcConfig, vb: VarBuilder, device: &Device) -> Result<Readout> {
        let vc = &config.vision_config;
        let (heads, values) = (config.attention_heads, config.reduce);
        let width = heads * READOUT_KEY_DIM;
        let key = candle_nn::linear(vc.hidden_size, width, vb.pp("key"))?;
        let value = candle_nn::linear(vc.hidden_size, heads * values, vb.pp("value"))?;
        // Zero queries start every readout at the plain mean over the patches.
        let query = vb.get_with_hints(width, "query", candle_nn::Init::Const(0.0))?;
        let query_words = if config.task_words.is_empty() {
            None
        } else {
            Some(candle_nn::linear_no_bias(
                config.task_words.len(),
                width,
                vb.pp("query_words"),
            )?)
        };
        let side = vc.patches_per_side();
        let centres: Vec<f32> = (0..side * side)
            .flat_map(|p| {
                let centre = |i: usize| ((i as f32 + 0.5) / side as f32) * 2.0 - 1.0;
                [centre(p % side), centre(p / side)]
            })
            .collect();
        Ok(Readout {
            heads,
            values,
            key,
            value,
            query,
            query_words,
            centres: Tensor::from_vec(centres, (side * side, 2), device)?,
        })
    }

    /// `features` (`batch x patches x d`) read out as `batch x heads * (values + 2)`, and the
    /// first readout's logits over the patches (`batch x patches`) and the centre it attends to
    /// (`batch x 2`).
    fn forward(
        &self,
        features: &Tensor,
        words: Option<&Tensor>,
    ) -> Result<(Tensor, Tensor, Tensor)> {
        let (b, patches, _) = features.dims3()?;
        let h = self.heads;
        let split = |t: Tensor, width: usize| -> Result<Tensor> {
            Ok(t.reshape((b, patches, h, width))?
                .transpose(1, 2)?
                .contiguous()?)
        };
        let keys = split(self.key.forward(features)?, READOUT_KEY_DIM)?;
        let values = split(self.value.forward(features)?, self.values)?;
        let width = h * READOUT_KEY_DIM;
        let query = match (&self.query_words, words) {
            (Some(linear), Some(words)) => linear.forward(words)?.broadcast_add(&self.query)?,
            _ => self
                .query
                .unsqueeze(0)?
                .broadcast_as((b, width))?
                .contiguous()?,
        };
        let query = query.reshape((b, h, READOUT_KEY_DIM, 1))?;
        // b x h x patches x 1 is laid out as b x h x 1 x patches.
        let scale = 1.0 / (READOUT_KEY_DIM as f64).sqrt();
        let scores = keys.matmul(&query)?.reshape((b, h, 1, patches))?;
        let weights = llarva_kernels::scaled_softmax(&scores, scale, false)?;
        let first = (scores.narrow(1, 0, 1)?.reshape((b, patches))? * scale)?;
        let read = weights.matmul(&values)?;
        let centres = self
            .centres
            .unsqueeze(0)?
            .unsqueeze(0)?
            .broadcast_as((b, h, patches, 2))?;
        let at = weights.matmul(&centres.contiguous()?)?;
        let first_at = at.narrow(1, 0, 1)?.reshape((b, 2))?;
        let read = Tensor::cat(&[&read, &at], 3)?.reshape((b, h * (self.values + 2)))?;
        Ok((read, first, first_at))
    }
}

/// `k` points evenly spaced in time along `trace` (linear between its points).
fn resample(trace: &[Point], k: usize) -> Vec<(f64, f64)> {
    let last = trace.len() - 1;
    (0..k)
        .map(|i| {
            let f = if k == 1 {
                0.0
            } else {
                i as f64 * last as f64 / (k - 1) as f64
            };
            let (a, frac) = (f.floor() as usize, f.fract());
            let b = (a + 1).min(last);
            let lerp = |p: i32, q: i32| f64::from(p) * (1.0 - frac) + f64::from(q) * frac;
            (lerp(trace[a].x, trace[b].x), lerp(trace[a].y, trace[b].y))
        })
        .collect()
}

impl Trainable for ImageBc {
    type Example = ImageBcExample;

    fn named_trainable_vars(&self) -> Vec<(String, Var)> {
        self.store.named_vars().into_iter().collect()
    }

    fn loss(&self, batch: &[ImageBcExample]) -> llarva_nn::Result<Tensor> {
        self.loss_of(batch).map_err(llarva_nn::NnError::model)
    }

    fn augment(
        &self,
        example: &ImageBcExample,
        augment: &Augment,
        rng: &mut SplitMix64,
    ) -> llarva_nn::Result<ImageBcExample> {
        let mut out = example.clone();
        if let Some(raw) = &example.source {
            let (image, (dx, dy)) = augment.apply_with_shift(raw, rng);
            out.image = self.preprocess(&image).map_err(llarva_nn::NnError::model)?;
            // The trace points (x, y in -1..1) move with the image; the action does not.
            let (w, h) = raw.dimensions();
            let (sx, sy) = (
                2.0 * dx as f32 / w.max(1) as f32,
                2.0 * dy as f32 / h.max(1) as f32,
            );
            for point in out.target[..2 * self.config.trace_points].chunks_exact_mut(2) {
                point[0] += sx;
                point[1] += sy;
            }
        }
        Ok(out)
    }

    fn save_to(&self, dir: &Path) -> llarva_nn::Result<()> {
        self.save(dir).map_err(llarva_nn::NnError::model)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn resampling_keeps_the_ends_and_interpolates() {
        let trace = [
            Point { x: 0, y: 0 },
            Point { x: 10, y: 20 },
            Point { x: 20, y: 20 },
        ];
        let points = resample(&trace, 5);
        assert_eq!(points.first(), Some(&(0.0, 0.0)));
        assert_eq!(points.last(), Some(&(20.0, 20.0)));
        assert_eq!(points[1], (5.0, 10.0));
        assert_eq!(resample(&trace[..1], 3), vec![(0.0, 0.0); 3]);
    }
}
