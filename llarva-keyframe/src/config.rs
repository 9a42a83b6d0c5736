//! The keyframe network's configuration: its shape, its vocabulary of task words, what it
//! reads, and the colour match of its optional colour channels.
use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

use llarva_nn::{NnError, Result};

use crate::*;

/// The widest U-Net a keyframe config may ask for (channels of its first level; the shipped
/// ones are 64 wide).
pub const MAX_WIDTH: usize = 1_024;

/// The most keyframe indices a config may condition on (the shipped ones: 24; an episode takes
/// a few dozen at most).
pub const MAX_KEYFRAMES: usize = 1_024;

/// The most object slots a config may read (the shipped ones: 3).
pub const MAX_SLOTS: usize = 64;

/// The most task or slot words a config may list (the shipped ones: 26 and 23).
pub const MAX_WORDS: usize = 65_536;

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
    pub(crate) fn frame_channels(&self) -> usize {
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

    /// Checks that the sizes fit together, each within its bound ([`MAX_WIDTH`],
    /// [`MAX_KEYFRAMES`], [`MAX_SLOTS`], [`MAX_WORDS`], the image side of
    /// [`llarva_nn::MAX_IMAGE_SIDE_PX`], a readout radius within the map).
    ///
    /// # Errors
    /// [`NnError::Config`] naming the value at fault.
    pub fn validate(&self) -> Result<()> {
        let bad = |what: String| Err(NnError::Config(format!("keyframe model: {what}")));
        // Sizes first, so that nothing below computes with an absurd one (issue 42: a
        // `keyframes` of 2^64-1 overflowed `condition_len`).
        let bounds = [
            (
                "image_size",
                self.image_size,
                llarva_nn::MAX_IMAGE_SIDE_PX as usize,
            ),
            ("width", self.width, MAX_WIDTH),
            ("keyframes", self.keyframes, MAX_KEYFRAMES),
            ("slots", self.slots, MAX_SLOTS),
            ("task_words", self.task_words.len(), MAX_WORDS),
            ("slot_words", self.slot_words.len(), MAX_WORDS),
            ("readout_radius", self.readout_radius, self.map_size),
        ];
        if let Some((name, value, cap)) = bounds.iter().find(|(_, value, cap)| value > cap) {
            return bad(format!("{name} {value} is more than the {cap} accepted"));
        }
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
/// use llarva_keyframe::colour_match;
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
    let x = -d2 / 400.0;
    // Below -110 the f32 exponential is 0 (under half the least subnormal), and libm's `expf`
    // reaches it by a slow path for underflow: most pixels are far from a slot's colour, and
    // that path was a fifth of the time a training batch's inputs took.
    if x < -110.0 {
        0.0
    } else {
        x.exp()
    }
}
