//! What the keyframe network is asked (a query), what it answers (a readout), and what it
//! trains on (an example and its target).
use std::sync::Arc;

use image::RgbImage;

/// What the model is asked about: one frame, the task's words and the keyframe's index.
#[derive(Debug, Clone, Copy)]
pub struct KeyframeQuery<'a> {
    /// The camera frame, [`crate::KeyframeConfig::image_size`] square.
    pub rgb: &'a RgbImage,
    /// The rendered depth image, metres, row-major (needed when the model reads depth).
    pub depth_m: Option<&'a [f32]>,
    /// The task as said.
    pub description: &'a str,
    /// Keyframes taken so far in the episode.
    pub keyframe: usize,
    /// The episode's first frame (needed when [`crate::KeyframeConfig::first_frame`]; at the first
    /// keyframe it is `rgb` itself).
    pub first_rgb: Option<&'a RgbImage>,
    /// The first frame's depth image (needed when the model reads both).
    pub first_depth_m: Option<&'a [f32]>,
    /// The camera's rays over the map (needed with [`crate::KeyframeConfig::height_reading`]):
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
    /// The episode's first frame (read when [`crate::KeyframeConfig::first_frame`]).
    pub first: Option<EpisodeFrame>,
    /// The camera's rays over the map ([`KeyframeQuery::ray_depths_m`]; read with
    /// [`crate::KeyframeConfig::height_reading`]).
    pub ray_depths_m: Option<Arc<Vec<f32>>>,
    /// What the model should answer.
    pub target: KeyframeTarget,
}

impl KeyframeExample {
    pub(crate) fn query(&self) -> KeyframeQuery<'_> {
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
