//! The keyframe network of llarva-rs ([`KeyframeNet`]): where the tool should go next, found
//! in one camera frame, as a heat map over the image with depth, yaw and gripper read at its
//! peak.
//!
//! It is a small U-Net with FiLM conditioning on the task's words and the keyframe's index,
//! and one comparison row of the project's results: it reads depth and, optionally, the
//! episode's first frame and a colour-match channel. It answers in pixels and depths and has
//! no camera; `llarva-bridge` lifts its answer to a pose and makes its training data. A saved
//! model is a folder ([`KEYFRAME_CONFIG`], [`KEYFRAME_WEIGHTS`]), several of them an ensemble
//! ([`KEYFRAME_ENSEMBLE`]).
//!
//! [`mod@bench`] times its training step at the shipped shapes (`llarva bench --train` reports it).
//!
//! It depends on `llarva-nn` (parameters, files, the trainer) and `llarva-kernels` (its layers'
//! fused ops, [`layers::ConvKernels`]) and never on the Llama decoder.

pub mod bench;
mod config;
mod ensemble;
mod example;
pub mod layers;
mod net;
mod readout;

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

pub use config::{
    colour_match, HeightReading, KeyframeConfig, MAX_KEYFRAMES, MAX_SLOTS, MAX_WIDTH, MAX_WORDS,
};
pub use ensemble::{EnsembleManifest, KeyframeEnsemble, KEYFRAME_ENSEMBLE, MAX_ENSEMBLE_MEMBERS};
pub use example::{EpisodeFrame, KeyframeExample, KeyframeQuery, KeyframeReadout, KeyframeTarget};
pub use net::KeyframeNet;

#[cfg(test)]
mod kernel_tests;
#[cfg(test)]
mod tests;
