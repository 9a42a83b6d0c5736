//! The keyframe model ([`KeyframeNet`]): where the tool should go next, found in one camera
//! frame.

mod ensemble;
pub(crate) mod layers;

use std::collections::BTreeMap;
use std::path::Path;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;

use candle_core::{Device, Module, Tensor, Var, D};
use candle_nn::{linear, Linear};
use image::RgbImage;
use serde::{Deserialize, Serialize};

use crate::checkpoint::{read_safetensors, safetensors_bytes, write_atomic, write_json};
use crate::error::{ModelError, Result};
use crate::store::ParamStore;
use crate::train::Trainable;
pub use ensemble::{EnsembleManifest, KeyframeEnsemble, KEYFRAME_ENSEMBLE};
use layers::{pointwise, upsample2, BatchNormNhwc, ConvBlock};

/// The file that holds a [`KeyframeNet`]'s configuration.
pub const KEYFRAME_CONFIG: &str = "keyframe_config.json";
/// The file that holds a [`KeyframeNet`]'s weights.
pub const KEYFRAME_WEIGHTS: &str = "keyframe_model.safetensors";

/// Input channels besides the optional depth and colour-match ones: RGB and the pixel's x and y.
const BASE_CHANNELS: usize = 5;
/// Hidden width of the conditioning MLP.
const COND_HIDDEN: usize = 128;
/// Blocks that FiLM scales and shifts.
const FILMED: usize = 5;

/// The shape of a [`KeyframeNet`] and how it is trained.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct KeyframeConfig {
    /// Side of the square input frame, pixels.
    pub image_size: usize,
    /// Side of the patches the frame is cut into, pixels.
    pub patch: usize,
    /// Side of the output maps, cells (2 x 2 per patch).
    pub map_size: usize,
    /// Channels of every block.
    pub width: usize,
    /// Keyframe indices the conditioning tells apart (later ones read as the last).
    pub keyframes: usize,
    /// Slot words read from a description, in order.
    pub slots: usize,
    /// Words read as a bag: one input each, 1 when the description says it.
    pub task_words: Vec<String>,
    /// Words read in order into the slots (colours, drawer names).
    pub slot_words: Vec<String>,
    /// RGB of the slot words that are colours: each slot gets a colour-match input channel.
    #[serde(default)]
    pub word_colours: BTreeMap<String, [u8; 3]>,
    /// Whether the rendered depth image is an input.
    pub depth_input: bool,
    /// Depths are `depth_mid_m + depth_scale_m * raw`, metres (inputs and the depth map).
    pub depth_mid_m: f64,
    /// See `depth_mid_m`.
    pub depth_scale_m: f64,
    /// Input depth where a ray hits nothing (and the cap of every depth), metres.
    pub depth_far_m: f64,
    /// Standard deviation of the heat map's Gaussian target, map cells.
    pub sigma_cells: f64,
    /// Weight of the depth error (per cm) against the heat map's cross-entropy.
    pub depth_weight: f64,
    /// Standard deviation, map cells, of the Gaussian that weights the depth error around the
    /// target; `None` uses [`KeyframeConfig::sigma_cells`] (models saved before it existed).
    ///
    /// The target depth is one number for the whole window, but with
    /// [`KeyframeConfig::depth_residual`] each cell reaches it from its own observed depth:
    /// cells on a small object need a small offset, cells beside it (where the table behind
    /// shows) a large negative one. A wide window asks the network for offsets that jump
    /// within a cell or two, and its smooth answer is too near at the object's centre, where
    /// the readout is. A window about the readout's own size avoids that.
    #[serde(default)]
    pub depth_sigma_cells: Option<f64>,
    /// Weight of the yaw error (per radian).
    pub yaw_weight: f64,
    /// Weight of the hold and gripper logits' binary cross-entropy.
    pub head_weight: f64,
    /// The readout refines the heat map's peak by the softmax-weighted mean over a window of
    /// `2 r + 1` cells around it; this is r.
    ///
    /// It reads out only (training never uses it), so a saved model's can be changed. The
    /// default, 4, is twice [`KeyframeConfig::sigma_cells`]: a window that cuts the map's
    /// Gaussian closer in cuts it unevenly about its centre (the window is centred on the
    /// peak cell, not on the Gaussian), which pulls the readout towards the peak cell's centre:
    /// by 0.17 cells at radius 2 for a centre 0.3 cells off, 0.04 at radius 4. On held-out scenes radius 4 took
    /// the shipped ensemble's median keyframe error from 1.03 to 0.95 cm (docs/results.md);
    /// models saved before release 9 hold 2.
    pub readout_radius: usize,
    /// Whether the depth map mixes two readings per cell: the observed depth (the nearest
    /// surface the depth image shows within the cell) plus a learnt offset, and an absolute
    /// depth, weighted by a learnt gate. A keyframe on a visible surface (a button, a sphere,
    /// a grasp) then needs only its small offset; one in mid-air the absolute reading. Off in
    /// models saved before it existed.
    #[serde(default)]
    pub depth_residual: bool,
    /// Whether the yaw map is the doubled angle as a vector (cos 2ψ, sin 2ψ), which a parallel
    /// gripper's half-turn symmetry leaves without a jump, instead of the angle itself. Off in
    /// models saved before it existed.
    #[serde(default)]
    pub yaw_vector: bool,
    /// Whether the episode's first frame (colour, depth and colour-match channels) is an input
    /// beside the current one: what the scene looked like before the arm moved in front of it
    /// (pick_and_lift's goal sphere, for one, is mostly hidden behind the arm when the lift is
    /// asked for). Off in models saved before it existed.
    #[serde(default)]
    pub first_frame: bool,
    /// Whether the depth map's absolute reading is a height above the table, carried along the
    /// cell's camera ray to a depth ([`KeyframeQuery::ray_depths_m`]), instead of a depth
    /// itself. A keyframe in mid-air (8 cm above a block, in front of a drawer) sits at a
    /// height that the task fixes, where its depth changes with the scene; the expert's
    /// approach poses are a few such heights. `None` reads depths, as models saved before it
    /// existed.
    #[serde(default)]
    pub height_reading: Option<HeightReading>,
}

/// How [`KeyframeConfig::height_reading`] scales the height map: `mid_m + scale_m * raw`,
/// metres above the table.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct HeightReading {
    /// The height that a raw output of 0 reads as, metres.
    pub mid_m: f64,
    /// Metres per unit of raw output.
    pub scale_m: f64,
}

impl Default for HeightReading {
    /// 0.15 m ± 0.15 m per unit: the expert's keyframes lie 0 to 0.45 m above the table.
    fn default() -> Self {
        HeightReading {
            mid_m: 0.15,
            scale_m: 0.15,
        }
    }
}

impl KeyframeConfig {
    /// The default shape (128 x 128 frames, 64 channels, 24 keyframes, 3 slots, depth input)
    /// for a vocabulary.
    pub fn new(
        task_words: Vec<String>,
        slot_words: Vec<String>,
        word_colours: BTreeMap<String, [u8; 3]>,
    ) -> KeyframeConfig {
        KeyframeConfig {
            image_size: 128,
            patch: 4,
            map_size: 64,
            width: 64,
            keyframes: 24,
            slots: 3,
            task_words,
            slot_words,
            word_colours,
            depth_input: true,
            depth_mid_m: 1.2,
            depth_scale_m: 0.3,
            depth_far_m: 3.0,
            sigma_cells: 2.0,
            depth_weight: 0.2,
            depth_sigma_cells: Some(0.75),
            yaw_weight: 2.0,
            head_weight: 1.0,
            readout_radius: 4,
            depth_residual: true,
            yaw_vector: true,
            first_frame: false,
            height_reading: None,
        }
    }

    /// Output maps per cell: heat, depth, yaw, and the residual depth's offset and gate and the
    /// yaw vector's second part when those are on.
    pub fn maps(&self) -> usize {
        3 + 2 * usize::from(self.depth_residual) + usize::from(self.yaw_vector)
    }

    /// Cells per side of the patch grid.
    pub fn grid(&self) -> usize {
        self.image_size / self.patch
    }

    /// Input channels per pixel.
    pub fn channels(&self) -> usize {
        // x and y once, then each frame's own channels.
        BASE_CHANNELS - 3 + self.frame_channels() * (1 + usize::from(self.first_frame))
    }

    /// Input channels per pixel of one frame: RGB, the depth if it is an input, a colour match
    /// per slot if the slot words have colours.
    fn frame_channels(&self) -> usize {
        3 + usize::from(self.depth_input)
            + if self.word_colours.is_empty() {
                0
            } else {
                self.slots
            }
    }

    /// Length of the conditioning vector.
    pub fn condition_len(&self) -> usize {
        self.task_words.len() + self.keyframes + self.slots * self.slot_words.len()
    }

    /// Checks that the sizes fit together.
    ///
    /// # Errors
    /// [`ModelError::Config`] naming the value at fault.
    pub fn validate(&self) -> Result<()> {
        let bad = |what: String| Err(ModelError::Config(format!("keyframe model: {what}")));
        if self.patch == 0 || !self.image_size.is_multiple_of(self.patch) {
            return bad(format!(
                "image_size {} is not a multiple of patch {}",
                self.image_size, self.patch
            ));
        }
        let grid = self.grid();
        if !grid.is_multiple_of(4) {
            return bad(format!("the patch grid ({grid}) must be a multiple of 4"));
        }
        if self.map_size == 0 || !self.map_size.is_multiple_of(grid) {
            return bad(format!(
                "map_size {} is not a multiple of the patch grid {grid}",
                self.map_size
            ));
        }
        if self.width == 0 || self.keyframes == 0 {
            return bad("width and keyframes must be at least 1".into());
        }
        if !(self.depth_scale_m > 0.0
            && self.depth_far_m > 0.0
            && self.sigma_cells > 0.0
            && self.depth_sigma_cells.is_none_or(|s| s > 0.0))
        {
            return bad(
                "depth_scale_m, depth_far_m, sigma_cells and depth_sigma_cells must be positive"
                    .into(),
            );
        }
        if self.depth_residual && !self.depth_input {
            return bad("depth_residual needs depth_input".into());
        }
        if self
            .height_reading
            .is_some_and(|h| !(h.scale_m > 0.0 && h.mid_m.is_finite()))
        {
            return bad("height_reading's scale_m must be positive and mid_m finite".into());
        }
        if !self.image_size.is_multiple_of(self.map_size) {
            return bad(format!(
                "image_size {} is not a multiple of map_size {}",
                self.image_size, self.map_size
            ));
        }
        Ok(())
    }

    /// The lower-case words of a description, in order.
    fn words(description: &str) -> impl Iterator<Item = String> + '_ {
        description
            .split(|c: char| !c.is_alphanumeric())
            .filter(|w| !w.is_empty())
            .map(str::to_lowercase)
    }

    /// The description's slot words, in the order said, as indices into `slot_words`.
    pub fn slots_of(&self, description: &str) -> Vec<usize> {
        KeyframeConfig::words(description)
            .filter_map(|w| self.slot_words.iter().position(|s| *s == w))
            .take(self.slots)
            .collect()
    }

    /// The conditioning vector: the bag of task words, the keyframe index one-hot, the slots.
    pub fn condition(&self, description: &str, keyframe: usize) -> Vec<f32> {
        let mut out = vec![0f32; self.condition_len()];
        for w in KeyframeConfig::words(description) {
            if let Some(i) = self.task_words.iter().position(|t| *t == w) {
                out[i] = 1.0;
            }
        }
        out[self.task_words.len() + keyframe.min(self.keyframes - 1)] = 1.0;
        let base = self.task_words.len() + self.keyframes;
        for (s, w) in self.slots_of(description).into_iter().enumerate() {
            out[base + s * self.slot_words.len() + w] = 1.0;
        }
        out
    }
}

/// How well a rendered pixel matches a colour under some shading: the pixel against the colour
/// scaled by the best factor in [0.3, 1.2] (ambient light to full light), as `exp(-(d / 20)^2)`
/// of the RGB distance d that remains.
///
/// ```
/// use llarva_model::colour_match;
/// assert!(colour_match([200, 40, 40], [250, 50, 50]) > 0.9); // red in shade
/// assert!(colour_match([40, 40, 200], [250, 50, 50]) < 0.01); // blue
/// ```
pub fn colour_match(pixel: [u8; 3], colour: [u8; 3]) -> f32 {
    let p = pixel.map(f32::from);
    let c = colour.map(f32::from);
    let cc = c.iter().map(|v| v * v).sum::<f32>().max(1.0);
    let k = (p.iter().zip(&c).map(|(a, b)| a * b).sum::<f32>() / cc).clamp(0.3, 1.2);
    let d2 = p
        .iter()
        .zip(&c)
        .map(|(a, b)| (a - k * b).powi(2))
        .sum::<f32>();
    (-d2 / 400.0).exp()
}

/// What the model is asked about: one frame, the task's words and the keyframe's index.
#[derive(Debug, Clone, Copy)]
pub struct KeyframeQuery<'a> {
    /// The camera frame, [`KeyframeConfig::image_size`] square.
    pub rgb: &'a RgbImage,
    /// The rendered depth image, metres, row-major (needed when the model reads depth).
    pub depth_m: Option<&'a [f32]>,
    /// The task as said.
    pub description: &'a str,
    /// Keyframes taken so far in the episode.
    pub keyframe: usize,
    /// The episode's first frame (needed when [`KeyframeConfig::first_frame`]; at the first
    /// keyframe it is `rgb` itself).
    pub first_rgb: Option<&'a RgbImage>,
    /// The first frame's depth image (needed when the model reads both).
    pub first_depth_m: Option<&'a [f32]>,
    /// The camera's rays over the map (needed with [`KeyframeConfig::height_reading`]):
    /// `2 * map_size²` values, first for each map cell (row-major) the depth along the optical
    /// axis at which the ray through the cell's centre meets the table's plane, then for each
    /// cell how much that depth changes per metre above the plane (negative: higher is
    /// nearer a camera that looks down). llarva-bridge's `keyframe::ray_depths` makes them
    /// from a camera.
    pub ray_depths_m: Option<&'a [f32]>,
}

/// Where the next keyframe is, as the model reads it out.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct KeyframeReadout {
    /// The pixel the TCP position projects to, image coordinates (pixel centres at i + 0.5).
    pub pixel: [f64; 2],
    /// Its depth along the optical axis, metres.
    pub depth_m: f64,
    /// The grasp's turn about the vertical, radians.
    pub yaw: f64,
    /// Probability that the keyframe holds the TCP where it is.
    pub hold: f64,
    /// Probability that the gripper is open during the keyframe.
    pub gripper_open: f64,
}

/// What a keyframe should be, for training.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct KeyframeTarget {
    /// The pixel the keyframe's TCP position projects to.
    pub pixel: [f64; 2],
    /// Its depth along the optical axis, metres.
    pub depth_m: f64,
    /// The grasp's yaw, radians.
    pub yaw: f64,
    /// Whether the keyframe holds the TCP where it is.
    pub hold: bool,
    /// Whether the gripper is open during it.
    pub gripper_open: bool,
}

/// A frame kept for the whole episode (shared, so that examples clone cheaply).
#[derive(Debug, Clone)]
pub struct EpisodeFrame {
    /// The colour image.
    pub rgb: Arc<RgbImage>,
    /// Its depth image, metres.
    pub depth_m: Option<Arc<Vec<f32>>>,
}

/// One training example: the frame at the start of a keyframe's segment and the keyframe.
#[derive(Debug, Clone)]
pub struct KeyframeExample {
    /// The frame (shared, so that batches clone cheaply).
    pub rgb: Arc<RgbImage>,
    /// Its depth image, metres.
    pub depth_m: Option<Arc<Vec<f32>>>,
    /// The task as said.
    pub description: Arc<str>,
    /// The keyframe's index in its episode.
    pub keyframe: usize,
    /// The episode's first frame (read when [`KeyframeConfig::first_frame`]).
    pub first: Option<EpisodeFrame>,
    /// The camera's rays over the map ([`KeyframeQuery::ray_depths_m`]; read with
    /// [`KeyframeConfig::height_reading`]).
    pub ray_depths_m: Option<Arc<Vec<f32>>>,
    /// What the model should answer.
    pub target: KeyframeTarget,
}

impl KeyframeExample {
    fn query(&self) -> KeyframeQuery<'_> {
        KeyframeQuery {
            rgb: &self.rgb,
            depth_m: self.depth_m.as_deref().map(Vec::as_slice),
            description: &self.description,
            keyframe: self.keyframe,
            first_rgb: self.first.as_ref().map(|f| f.rgb.as_ref()),
            first_depth_m: self
                .first
                .as_ref()
                .and_then(|f| f.depth_m.as_deref().map(Vec::as_slice)),
            ray_depths_m: self.ray_depths_m.as_deref().map(Vec::as_slice),
        }
    }
}

/// The maps and logits of one forward pass.
struct Outputs {
    /// `(batch, map * map)` each.
    logits: Tensor,
    depth: Tensor,
    /// The angle, or with [`KeyframeConfig::yaw_vector`] cos 2ψ.
    yaw: Tensor,
    /// sin 2ψ, with [`KeyframeConfig::yaw_vector`].
    yaw_sin: Option<Tensor>,
    /// `(batch, 2)`: hold, gripper open.
    heads: Tensor,
}

/// The keyframe model: where the tool should go next, found in one camera frame.
///
/// In keyframe (next-best-pose) control a policy names the next pose of the tool centre point
/// and the gripper, and the simulator's planner moves the arm there. An episode is then a
/// handful of decisions, and success rests on perception: the expert's own keyframes executed
/// with 1 cm of noise per axis still solve 95 % of the simulator's tasks. This model is
/// built for that measure. It reads the frame (colour, pixel coordinates and, by default, the
/// rendered depth), the task's words and the keyframe's index in the episode, and writes dense
/// maps over a 64 x 64 grid of the image:
///
/// - a **heat map** whose peak is the pixel the keyframe's TCP position projects to (trained by
///   cross-entropy between its spatial softmax and a Gaussian at the true pixel: a dense
///   target that binds the colour word within minutes, where regressing 3-D positions learnt
///   nothing in this project's experiments);
/// - a **depth map**: the keyframe's depth along the camera's optical axis, read where the heat
///   map peaks, so that the pixel lifts to 3-D (`Camera::unproject` in llarva-trace);
/// - a **yaw map**: the grasp's turn about the vertical at that place;
///
/// and two logits from the conditioning alone: whether the keyframe *holds* the TCP where it is
/// (the gripper closes or opens in place) and whether the gripper is open during it.
///
/// The network is a small U-Net over 4 x 4 pixel patches (space to depth: 32 x 32 cells), two
/// stride-2 blocks down to 8 x 8 and back up with skip sums, every block a 3 x 3 convolution,
/// BatchNormNhwc and ReLU; FiLM (a per-channel scale and shift from a two-layer MLP of the
/// conditioning) after five of them; each cell writes its 2 x 2 sub-cells of every map (depth
/// to space). The conditioning is a bag of the task's words ([`KeyframeConfig::task_words`]),
/// the keyframe's index (one-hot), and the description's *slot words* (colours, drawer names)
/// in the order they are said, so that "push the red button, then the blue one" tells the
/// first button from the second. Where [`KeyframeConfig::word_colours`] gives a slot word's
/// colour, an input channel per slot says how well each pixel matches it under shading: the
/// measured difference between finding a target sphere among distractors (2.6 cm) and not
/// (17.6 cm) in the project's perception probe.
///
/// This model has no camera: it answers in pixels and depth, and the caller (llarva-bridge,
/// which knows the simulator's camera) lifts them to a pose.
///
/// A saved model is a folder: [`KEYFRAME_CONFIG`] and [`KEYFRAME_WEIGHTS`] (the weights and
/// the BatchNormNhwc running statistics).
pub struct KeyframeNet {
    config: KeyframeConfig,
    store: ParamStore,
    device: Device,
    training: AtomicBool,
    embed: Linear,
    embed_bn: BatchNormNhwc,
    e2: ConvBlock,
    d2: ConvBlock,
    d3: ConvBlock,
    d4: ConvBlock,
    u16: ConvBlock,
    u32: ConvBlock,
    head: Linear,
    film1: Linear,
    film2: Linear,
    cond_head: Linear,
}

impl std::fmt::Debug for KeyframeNet {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("KeyframeNet")
            .field("config", &self.config)
            .finish_non_exhaustive()
    }
}

impl KeyframeNet {
    /// A new model with weights drawn from `seed`.
    ///
    /// # Errors
    /// [`ModelError::Config`] for sizes that do not fit together.
    pub fn new(config: KeyframeConfig, seed: u64, device: &Device) -> Result<KeyframeNet> {
        KeyframeNet::build(config, ParamStore::random(seed, true), device)
    }

    fn build(config: KeyframeConfig, store: ParamStore, device: &Device) -> Result<KeyframeNet> {
        config.validate()?;
        let vb = store.var_builder(device);
        let w = config.width;
        let sub = config.map_size / config.grid();
        let inputs = config.patch * config.patch * config.channels();
        Ok(KeyframeNet {
            embed: linear(inputs, w, vb.pp("embed"))?,
            embed_bn: BatchNormNhwc::new(vb.pp("embed_bn"), w)?,
            e2: ConvBlock::new(vb.pp("e2"), w, w, 1)?,
            d2: ConvBlock::new(vb.pp("d2"), w, w, 2)?,
            d3: ConvBlock::new(vb.pp("d3"), w, w, 2)?,
            d4: ConvBlock::new(vb.pp("d4"), w, w, 1)?,
            u16: ConvBlock::new(vb.pp("u16"), w, w, 1)?,
            u32: ConvBlock::new(vb.pp("u32"), w, w, 1)?,
            head: linear(w, config.maps() * sub * sub, vb.pp("head"))?,
            film1: linear(config.condition_len(), COND_HIDDEN, vb.pp("film1"))?,
            film2: linear(COND_HIDDEN, 2 * FILMED * w, vb.pp("film2"))?,
            cond_head: linear(COND_HIDDEN, 2, vb.pp("cond_head"))?,
            config,
            store,
            device: device.clone(),
            training: AtomicBool::new(false),
        })
    }

    /// The configuration.
    pub fn config(&self) -> &KeyframeConfig {
        &self.config
    }

    /// Trainable parameters.
    pub fn parameter_count(&self) -> usize {
        self.store.vars().iter().map(|v| v.elem_count()).sum()
    }

    fn batch_norms(&self) -> [(&'static str, &BatchNormNhwc); 7] {
        [
            ("embed_bn", &self.embed_bn),
            ("e2.bn", self.e2.batch_norm()),
            ("d2.bn", self.d2.batch_norm()),
            ("d3.bn", self.d3.batch_norm()),
            ("d4.bn", self.d4.batch_norm()),
            ("u16.bn", self.u16.batch_norm()),
            ("u32.bn", self.u32.batch_norm()),
        ]
    }

    /// Every weight and running statistic, current values.
    ///
    /// # Errors
    /// Only on backend failure.
    pub fn tensors(&self) -> Result<BTreeMap<String, Tensor>> {
        let mut out = self.store.tensors()?;
        for (name, bn) in self.batch_norms() {
            let running = bn.running();
            out.insert(format!("{name}.running_mean"), running.0.copy()?);
            out.insert(format!("{name}.running_var"), running.1.copy()?);
        }
        Ok(out)
    }

    /// Saves the model to `dir` ([`KEYFRAME_CONFIG`], [`KEYFRAME_WEIGHTS`]), each file
    /// atomically.
    ///
    /// # Errors
    /// [`ModelError::Io`] naming the file.
    pub fn save(&self, dir: impl AsRef<Path>) -> Result<()> {
        let dir = dir.as_ref();
        std::fs::create_dir_all(dir).map_err(|e| ModelError::io(dir, e))?;
        write_json(&dir.join(KEYFRAME_CONFIG), &self.config)?;
        let path = dir.join(KEYFRAME_WEIGHTS);
        write_atomic(&path, &safetensors_bytes(&self.tensors()?, &path)?)
    }

    /// Whether `dir` holds a saved keyframe model.
    pub fn is_saved_in(dir: &Path) -> bool {
        dir.join(KEYFRAME_CONFIG).is_file()
    }

    /// Loads a model saved by [`KeyframeNet::save`]; `trainable` makes its weights variables.
    ///
    /// # Errors
    /// [`ModelError::Io`] or [`ModelError::Json`] naming the file; a missing or misshapen
    /// weight as a tensor error naming it.
    pub fn load(dir: impl AsRef<Path>, trainable: bool, device: &Device) -> Result<KeyframeNet> {
        let dir = dir.as_ref();
        let path = dir.join(KEYFRAME_CONFIG);
        let text = std::fs::read_to_string(&path).map_err(|e| ModelError::io(&path, e))?;
        let config: KeyframeConfig =
            serde_json::from_str(&text).map_err(|source| ModelError::Json { path, source })?;
        let mut tensors = read_safetensors(&dir.join(KEYFRAME_WEIGHTS), device)?;
        let mut running = BTreeMap::new();
        tensors.retain(|name, t| {
            if name.ends_with(".running_mean") || name.ends_with(".running_var") {
                running.insert(name.clone(), t.clone());
                false
            } else {
                true
            }
        });
        let net = KeyframeNet::build(config, ParamStore::from_tensors(tensors, trainable), device)?;
        for (name, bn) in net.batch_norms() {
            let mut get = |what: &str| {
                let key = format!("{name}.{what}");
                running.remove(&key).ok_or_else(|| {
                    ModelError::Config(format!(
                        "{}: the keyframe model has no tensor {key}",
                        dir.join(KEYFRAME_WEIGHTS).display()
                    ))
                })
            };
            let (mean, var) = (get("running_mean")?, get("running_var")?);
            if mean.dims() != [net.config.width] || var.dims() != [net.config.width] {
                return Err(ModelError::Config(format!(
                    "{}: {name}'s running statistics are not {} wide",
                    dir.join(KEYFRAME_WEIGHTS).display(),
                    net.config.width
                )));
            }
            *bn.running() = (mean, var);
        }
        Ok(net)
    }

    /// Resumes training from a checkpoint that [`Trainer::save_checkpoint`](crate::Trainer)
    /// wrote for a keyframe model: the model (trainable) and the trainer at the saved step.
    /// A checkpoint interrupted while it was being replaced is recovered first. `None` when
    /// `dir` holds no checkpoint.
    ///
    /// # Errors
    /// As [`KeyframeNet::load`] and [`Trainer::resume_for`](crate::Trainer::resume_for).
    pub fn resume(dir: &Path, device: &Device) -> Result<Option<(KeyframeNet, crate::Trainer)>> {
        crate::checkpoint::recover_checkpoint(dir)?;
        if !KeyframeNet::is_saved_in(dir) {
            return Ok(None);
        }
        let net = KeyframeNet::load(dir, true, device)?;
        let trainer = crate::Trainer::resume_for(&net, dir, device)?;
        Ok(Some((net, trainer)))
    }

    /// Checks a query against the configuration.
    fn check(&self, q: &KeyframeQuery<'_>) -> Result<()> {
        let n = self.config.image_size as u32;
        if q.rgb.dimensions() != (n, n) {
            return Err(ModelError::Data(format!(
                "the keyframe model reads {n} x {n} frames, this one is {} x {}",
                q.rgb.width(),
                q.rgb.height()
            )));
        }
        if self.config.depth_input {
            match q.depth_m {
                None => {
                    return Err(ModelError::Data(
                        "the keyframe model reads the depth image, and none was given".into(),
                    ))
                }
                Some(d) if d.len() != (n * n) as usize => {
                    return Err(ModelError::Data(format!(
                        "the depth image has {} values, the frame {} pixels",
                        d.len(),
                        n * n
                    )))
                }
                Some(_) => {}
            }
        }
        if self.config.first_frame {
            match q.first_rgb {
                None => return Err(ModelError::Data(
                    "the keyframe model reads the episode's first frame too, and none was given"
                        .into(),
                )),
                Some(first) if first.dimensions() != (n, n) => {
                    return Err(ModelError::Data(format!(
                        "the keyframe model reads {n} x {n} frames, the first frame is {} x {}",
                        first.width(),
                        first.height()
                    )))
                }
                Some(_) => {}
            }
            if self.config.depth_input
                && q.first_depth_m.is_none_or(|d| d.len() != (n * n) as usize)
            {
                return Err(ModelError::Data(format!(
                    "the keyframe model reads the first frame's depth image too: {n} x {n} values"
                )));
            }
        }
        if self.config.height_reading.is_some() {
            let want = 2 * self.config.map_size * self.config.map_size;
            match q.ray_depths_m {
                None => return Err(ModelError::Data(
                    "the keyframe model reads heights along the camera's rays, and no ray depths were given"
                        .into(),
                )),
                Some(r) if r.len() != want => {
                    return Err(ModelError::Data(format!(
                        "the ray depths have {} values, the model's {} x {} map needs {want}",
                        r.len(),
                        self.config.map_size,
                        self.config.map_size
                    )))
                }
                Some(_) => {}
            }
        }
        Ok(())
    }

    /// The network's input `(b, grid, grid, patch * patch * channels)`, patch-major, and the
    /// conditioning `(b, condition_len)`.
    fn inputs(&self, queries: &[KeyframeQuery<'_>]) -> Result<Inputs> {
        let c = &self.config;
        let (size, patch, grid) = (c.image_size, c.patch, c.grid());
        let channels = c.channels();
        let plane = size * size;
        let mut images = vec![0f32; queries.len() * channels * plane];
        let mut cond = Vec::with_capacity(queries.len() * c.condition_len());
        let map = c.map_size;
        let mut observed = Vec::new();
        let mut rays = Vec::new();
        for (b, q) in queries.iter().enumerate() {
            self.check(q)?;
            if let (Some(_), Some(r)) = (c.height_reading, q.ray_depths_m) {
                rays.extend_from_slice(r);
            }
            if let (true, Some(depth)) = (c.depth_residual, q.depth_m) {
                observed.extend(observed_depth(depth, size, map, c.depth_far_m));
            }
            let colours: Vec<Option<[u8; 3]>> = if c.word_colours.is_empty() {
                Vec::new()
            } else {
                let said = c.slots_of(q.description);
                (0..c.slots)
                    .map(|s| {
                        said.get(s)
                            .and_then(|&w| c.word_colours.get(&c.slot_words[w]).copied())
                    })
                    .collect()
            };
            let base = b * channels * plane;
            // Each frame: its image and depth, where its RGB goes and where its depth and colour
            // matches follow. The current frame's RGB is followed by x and y; the first
            // frame's channels come after all of the current frame's.
            let mut frames = vec![(q.rgb, q.depth_m, 0, BASE_CHANNELS)];
            if c.first_frame {
                if let Some(first) = q.first_rgb {
                    let at = BASE_CHANNELS - 3 + c.frame_channels();
                    frames.push((first, q.first_depth_m, at, at + 3));
                }
            }
            for (rgb_image, depth_m, rgb_at, rest_at) in frames {
                let raw = rgb_image.as_raw();
                for y in 0..size {
                    for x in 0..size {
                        let src = y * size + x;
                        let cell = (y / patch) * grid + x / patch;
                        let within = (y % patch) * patch + x % patch;
                        let o = base + (cell * patch * patch + within) * channels;
                        let rgb = [raw[3 * src], raw[3 * src + 1], raw[3 * src + 2]];
                        for (k, v) in rgb.iter().enumerate() {
                            images[o + rgb_at + k] = f32::from(*v) / 255.0 - 0.5;
                        }
                        if rgb_at == 0 {
                            images[o + 3] = 2.0 * (x as f32 + 0.5) / size as f32 - 1.0;
                            images[o + 4] = 2.0 * (y as f32 + 0.5) / size as f32 - 1.0;
                        }
                        let mut next = rest_at;
                        if let (true, Some(depth)) = (c.depth_input, depth_m) {
                            let d = f64::from(depth[src]);
                            let d = if d.is_finite() { d } else { c.depth_far_m };
                            let d = d.clamp(0.0, c.depth_far_m);
                            images[o + next] = ((d - c.depth_mid_m) / c.depth_scale_m) as f32;
                            next += 1;
                        }
                        for (s, colour) in colours.iter().enumerate() {
                            if let Some(colour) = colour {
                                images[o + next + s] = colour_match(rgb, *colour);
                            }
                        }
                    }
                }
            }
            cond.extend(c.condition(q.description, q.keyframe));
        }
        let n = queries.len();
        Ok(Inputs {
            image: Tensor::from_vec(
                images,
                (n, grid, grid, patch * patch * channels),
                &self.device,
            )?,
            cond: Tensor::from_vec(cond, (n, c.condition_len()), &self.device)?,
            observed: if c.depth_residual {
                Some(Tensor::from_vec(observed, (n, map * map), &self.device)?)
            } else {
                None
            },
            rays: if c.height_reading.is_some() {
                let r = Tensor::from_vec(rays, (n, 2, map * map), &self.device)?;
                Some((
                    r.narrow(1, 0, 1)?.squeeze(1)?,
                    r.narrow(1, 1, 1)?.squeeze(1)?,
                ))
            } else {
                None
            },
        })
    }

    fn forward(&self, inputs: &Inputs) -> Result<Outputs> {
        let (x, cond) = (&inputs.image, &inputs.cond);
        let train = self.training.load(Ordering::Relaxed);
        let b = x.dim(0)?;
        let w = self.config.width;
        let hidden = self.film1.forward(cond)?.relu()?;
        let f = self.film2.forward(&hidden)?;
        let heads = self.cond_head.forward(&hidden)?;
        let mut offset = 0;
        let mut film = |x: Tensor| -> candle_core::Result<Tensor> {
            let gamma = (f.narrow(1, offset, w)?.reshape((b, 1, 1, w))? + 1.0)?;
            let beta = f.narrow(1, offset + w, w)?.reshape((b, 1, 1, w))?;
            offset += 2 * w;
            x.broadcast_mul(&gamma)?.broadcast_add(&beta)
        };
        let h = self
            .embed_bn
            .forward(&pointwise(&self.embed, x)?, train)?
            .relu()?;
        let h = film(h)?;
        let h32 = film(self.e2.forward(&h, train)?)?;
        let h16 = film(self.d2.forward(&h32, train)?)?;
        let h8 = self.d3.forward(&h16, train)?;
        let h8 = film(self.d4.forward(&h8, train)?)?;
        let u = self.u16.forward(&(upsample2(&h8)? + &h16)?, train)?;
        let u = film(self.u32.forward(&(upsample2(&u)? + &h32)?, train)?)?;
        let out = pointwise(&self.head, &u)?;
        let (grid, map) = (self.config.grid(), self.config.map_size);
        let sub = map / grid;
        // Depth to space: cell (i, j)'s sub-cell (a, c) is map cell (sub i + a, sub j + c).
        let to_map = |k: usize| -> candle_core::Result<Tensor> {
            out.narrow(3, k * sub * sub, sub * sub)?
                .reshape((b, grid, grid, sub, sub))?
                .permute((0, 1, 3, 2, 4))?
                .contiguous()?
                .reshape((b, map * map))
        };
        let c = &self.config;
        let mut depth = match (c.height_reading, &inputs.rays) {
            (Some(h), Some((plane, per_m))) => {
                let height = ((to_map(1)? * h.scale_m)? + h.mid_m)?;
                (plane + (per_m * height)?)?
            }
            _ => ((to_map(1)? * c.depth_scale_m)? + c.depth_mid_m)?,
        };
        if let Some(observed) = &inputs.observed {
            let near = (observed + (to_map(3)? * c.depth_scale_m)?)?;
            let gate = candle_nn::ops::sigmoid(&to_map(4)?)?;
            depth = ((&near - &depth)? * gate)?.add(&depth)?;
        }
        Ok(Outputs {
            logits: to_map(0)?,
            depth,
            yaw: to_map(2)?,
            yaw_sin: if c.yaw_vector {
                Some(to_map(c.maps() - 1)?)
            } else {
                None
            },
            heads,
        })
    }

    /// Reads out the next keyframe for each query.
    ///
    /// # Errors
    /// [`ModelError::Data`] for a frame of the wrong size or a missing depth image.
    pub fn predict_many(&self, queries: &[KeyframeQuery<'_>]) -> Result<Vec<KeyframeReadout>> {
        Ok(self
            .query_maps(queries)?
            .iter()
            .map(|m| read_out(&self.config, m))
            .collect())
    }

    /// The maps and head logits of each query, as [`read_out`] reads them.
    pub(crate) fn query_maps(&self, queries: &[KeyframeQuery<'_>]) -> Result<Vec<QueryMaps>> {
        if queries.is_empty() {
            return Ok(Vec::new());
        }
        let out = self.forward(&self.inputs(queries)?)?;
        let logits: Vec<Vec<f32>> = out.logits.to_vec2()?;
        let depth: Vec<Vec<f32>> = out.depth.to_vec2()?;
        let yaw: Vec<Vec<f32>> = out.yaw.to_vec2()?;
        let yaw_sin: Option<Vec<Vec<f32>>> = out.yaw_sin.map(|t| t.to_vec2()).transpose()?;
        let heads: Vec<Vec<f32>> = out.heads.to_vec2()?;
        let mut yaw_sin = yaw_sin.map(Vec::into_iter);
        Ok(logits
            .into_iter()
            .zip(depth)
            .zip(yaw)
            .zip(heads)
            .map(|(((logits, depth), yaw), heads)| QueryMaps {
                logits,
                depth,
                yaw,
                yaw_sin: yaw_sin.as_mut().and_then(Iterator::next),
                hold: sigmoid(heads[0]),
                gripper_open: sigmoid(heads[1]),
            })
            .collect())
    }

    /// Reads out the next keyframe for one query.
    ///
    /// # Errors
    /// As [`KeyframeNet::predict_many`].
    pub fn predict(&self, query: &KeyframeQuery<'_>) -> Result<KeyframeReadout> {
        only(self.predict_many(std::slice::from_ref(query))?)
    }

    /// The heat map of one query as probabilities over the `map_size`² cells, row-major (for
    /// pictures).
    ///
    /// # Errors
    /// As [`KeyframeNet::predict_many`].
    pub fn heat_map(&self, query: &KeyframeQuery<'_>) -> Result<Vec<f32>> {
        let out = self.forward(&self.inputs(std::slice::from_ref(query))?)?;
        Ok(candle_nn::ops::softmax_last_dim(&out.logits)?
            .squeeze(0)?
            .to_vec1()?)
    }

    /// A Gaussian over the map (sums to 1) at an image pixel, clamped into the map, with
    /// standard deviation `sigma` cells.
    fn gaussian(&self, pixel: [f64; 2], sigma: f64) -> Vec<f32> {
        let map = self.config.map_size;
        let scale = map as f64 / self.config.image_size as f64;
        let cx = (pixel[0] * scale).clamp(0.0, map as f64);
        let cy = (pixel[1] * scale).clamp(0.0, map as f64);
        let s2 = 2.0 * sigma.powi(2);
        let mut w: Vec<f64> = (0..map * map)
            .map(|i| {
                let dx = (i % map) as f64 + 0.5 - cx;
                let dy = (i / map) as f64 + 0.5 - cy;
                (-(dx * dx + dy * dy) / s2).exp()
            })
            .collect();
        let sum: f64 = w.iter().sum();
        w.iter_mut().for_each(|v| *v /= sum);
        w.into_iter().map(|v| v as f32).collect()
    }

    /// The training loss of a batch and its parts: heat-map cross-entropy, depth error (cm),
    /// yaw error (rad) and the heads' binary cross-entropy, the last four as plain numbers.
    ///
    /// # Errors
    /// As [`KeyframeNet::predict_many`]; [`ModelError::Data`] for an empty batch.
    pub fn loss_parts(&self, batch: &[KeyframeExample]) -> Result<(Tensor, [f32; 4])> {
        if batch.is_empty() {
            return Err(ModelError::Data("empty batch".into()));
        }
        let queries: Vec<KeyframeQuery<'_>> = batch.iter().map(KeyframeExample::query).collect();
        let out = self.forward(&self.inputs(&queries)?)?;
        let n = batch.len();
        let map = self.config.map_size;
        let c = &self.config;
        let depth_sigma = c.depth_sigma_cells.filter(|&s| s != c.sigma_cells);
        let mut weights = Vec::with_capacity(n * map * map);
        let mut depth_weights = Vec::with_capacity(depth_sigma.map_or(0, |_| n * map * map));
        let (mut z, mut yaw, mut yaw_sin, mut flags) =
            (Vec::new(), Vec::new(), Vec::new(), Vec::new());
        for e in batch {
            weights.extend(self.gaussian(e.target.pixel, c.sigma_cells));
            if let Some(sigma) = depth_sigma {
                depth_weights.extend(self.gaussian(e.target.pixel, sigma));
            }
            z.push(e.target.depth_m as f32);
            if self.config.yaw_vector {
                yaw.push((2.0 * e.target.yaw).cos() as f32);
                yaw_sin.push((2.0 * e.target.yaw).sin() as f32);
            } else {
                yaw.push(e.target.yaw as f32);
            }
            flags.push(f32::from(u8::from(e.target.hold)));
            flags.push(f32::from(u8::from(e.target.gripper_open)));
        }
        let dev = &self.device;
        let weights = Tensor::from_vec(weights, (n, map * map), dev)?;
        let depth_weights = match depth_sigma {
            Some(_) => Tensor::from_vec(depth_weights, (n, map * map), dev)?,
            None => weights.clone(),
        };
        let z = Tensor::from_vec(z, (n, 1), dev)?;
        let yaw = Tensor::from_vec(yaw, (n, 1), dev)?;
        let flags = Tensor::from_vec(flags, (n, 2), dev)?;
        let logp = candle_nn::ops::log_softmax(&out.logits, D::Minus1)?;
        let ce = (logp * &weights)?.sum(1)?.mean(0)?.neg()?;
        let near_target =
            |map: &Tensor, truth: &Tensor, weights: &Tensor| -> candle_core::Result<Tensor> {
                (map.broadcast_sub(truth)?.abs()? * weights)?
                    .sum(1)?
                    .mean(0)
            };
        let at_target = |map: &Tensor, truth: &Tensor| near_target(map, truth, &weights);
        let dz_cm = (near_target(&out.depth, &z, &depth_weights)? * 100.0)?;
        let mut dyaw = at_target(&out.yaw, &yaw)?;
        if let Some(sin) = &out.yaw_sin {
            // |Δcos 2ψ| + |Δsin 2ψ| is about 2.5 |Δψ| for small errors: halve it to read as
            // radians, roughly.
            let truth = Tensor::from_vec(yaw_sin, (n, 1), dev)?;
            dyaw = ((dyaw + at_target(sin, &truth)?)? * 0.5)?;
        }
        // Binary cross-entropy with logits, stable: max(l, 0) - l t + log(1 + exp(-|l|)).
        let l = &out.heads;
        let bce =
            ((l.relu()? - (l * &flags)?)? + (l.abs()?.neg()?.exp()? + 1.0)?.log()?)?.mean_all()?;
        let total = (((&ce + (&dz_cm * c.depth_weight)?)? + (&dyaw * c.yaw_weight)?)?
            + (&bce * (2.0 * c.head_weight))?)?;
        let parts = [
            ce.to_scalar::<f32>()?,
            dz_cm.to_scalar::<f32>()?,
            dyaw.to_scalar::<f32>()?,
            bce.to_scalar::<f32>()?,
        ];
        Ok((total, parts))
    }
}

/// What the network reads: the frames `(b, grid, grid, patch * patch * channels)`, the
/// conditioning `(b, condition_len)`, and with [`KeyframeConfig::depth_residual`] the observed
/// depth per map cell `(b, map * map)`, and with [`KeyframeConfig::height_reading`] the rays'
/// plane depths and depth change per metre of height, `(b, map * map)` each.
struct Inputs {
    image: Tensor,
    cond: Tensor,
    observed: Option<Tensor>,
    rays: Option<(Tensor, Tensor)>,
}

/// The nearest depth the image shows within each cell of a `map` x `map` grid over a `size`
/// x `size` depth image, capped at `far` (a ray that hits nothing reads `far`).
fn observed_depth(depth: &[f32], size: usize, map: usize, far: f64) -> Vec<f32> {
    let k = size / map;
    let far = far as f32;
    let mut out = vec![far; map * map];
    for y in 0..size {
        for x in 0..size {
            let d = depth[y * size + x];
            let d = if d.is_finite() {
                d.clamp(0.0, far)
            } else {
                far
            };
            let cell = &mut out[(y / k) * map + x / k];
            *cell = cell.min(d);
        }
    }
    out
}

/// One query's maps over the `map_size`² cells (row-major) and its heads, before the readout.
#[derive(Debug, Clone)]
pub(crate) struct QueryMaps {
    /// The heat map's logits (any per-map constant added: the readout is shift-invariant).
    pub(crate) logits: Vec<f32>,
    /// The keyframe's depth, metres.
    pub(crate) depth: Vec<f32>,
    /// The yaw, or with [`KeyframeConfig::yaw_vector`] cos 2ψ.
    pub(crate) yaw: Vec<f32>,
    /// sin 2ψ, with [`KeyframeConfig::yaw_vector`].
    pub(crate) yaw_sin: Option<Vec<f32>>,
    /// Probability of a hold.
    pub(crate) hold: f64,
    /// Probability that the gripper is open.
    pub(crate) gripper_open: f64,
}

/// The readout of one query's maps: the heat map's peak, refined over
/// [`KeyframeConfig::readout_radius`] cells, with the depth and yaw maps read there.
pub(crate) fn read_out(config: &KeyframeConfig, m: &QueryMaps) -> KeyframeReadout {
    let map = config.map_size;
    let scale = config.image_size as f64 / map as f64;
    let (mx, my) = peak(&m.logits, map, config.readout_radius);
    KeyframeReadout {
        pixel: [scale * mx, scale * my],
        depth_m: bilinear(&m.depth, map, mx, my),
        yaw: match &m.yaw_sin {
            Some(sin) => 0.5 * bilinear(sin, map, mx, my).atan2(bilinear(&m.yaw, map, mx, my)),
            None => bilinear(&m.yaw, map, mx, my),
        },
        hold: m.hold,
        gripper_open: m.gripper_open,
    }
}

/// The one readout of a one-query call.
pub(crate) fn only(mut out: Vec<KeyframeReadout>) -> Result<KeyframeReadout> {
    out.pop()
        .ok_or_else(|| ModelError::Data("no readout for the query".into()))
}

fn sigmoid(v: f32) -> f64 {
    1.0 / (1.0 + (-f64::from(v)).exp())
}

/// The heat map's peak refined by the softmax-weighted mean over a window around it, in map
/// coordinates (cell centres at i + 0.5).
fn peak(logits: &[f32], map: usize, radius: usize) -> (f64, f64) {
    let (mut best, mut at) = (f32::NEG_INFINITY, 0);
    for (i, &v) in logits.iter().enumerate() {
        if v > best {
            best = v;
            at = i;
        }
    }
    let (px, py) = ((at % map) as i64, (at / map) as i64);
    let (r, last) = (radius as i64, map as i64 - 1);
    let (mut sw, mut sx, mut sy) = (0.0, 0.0, 0.0);
    for y in (py - r).max(0)..=(py + r).min(last) {
        for x in (px - r).max(0)..=(px + r).min(last) {
            let w = f64::from(logits[(y * map as i64 + x) as usize] - best).exp();
            sw += w;
            sx += w * (x as f64 + 0.5);
            sy += w * (y as f64 + 0.5);
        }
    }
    (sx / sw, sy / sw)
}

/// Bilinear read of a map at map coordinates.
fn bilinear(values: &[f32], map: usize, x: f64, y: f64) -> f64 {
    let fx = (x - 0.5).clamp(0.0, (map - 1) as f64);
    let fy = (y - 0.5).clamp(0.0, (map - 1) as f64);
    let (x0, y0) = (fx.floor() as usize, fy.floor() as usize);
    let (x1, y1) = ((x0 + 1).min(map - 1), (y0 + 1).min(map - 1));
    let (ax, ay) = (fx - x0 as f64, fy - y0 as f64);
    let at = |x: usize, y: usize| f64::from(values[y * map + x]);
    (1.0 - ay) * ((1.0 - ax) * at(x0, y0) + ax * at(x1, y0))
        + ay * ((1.0 - ax) * at(x0, y1) + ax * at(x1, y1))
}

impl Trainable for KeyframeNet {
    type Example = KeyframeExample;

    fn named_trainable_vars(&self) -> Vec<(String, Var)> {
        self.store.named_vars().into_iter().collect()
    }

    fn loss(&self, batch: &[KeyframeExample]) -> Result<Tensor> {
        Ok(self.loss_parts(batch)?.0)
    }

    fn set_training(&self, _seed: u64, training: bool) {
        self.training.store(training, Ordering::Relaxed);
    }

    fn save_to(&self, dir: &Path) -> Result<()> {
        self.save(dir)
    }
}

#[cfg(test)]
mod tests;
