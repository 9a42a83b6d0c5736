//! A keyframe model asked one question outside the simulator ([`answer`]), as `llarva
//! predict` asks it.

use anyhow::Context;
use image::RgbImage;
use llarva_keyframe::{KeyframeEnsemble, KeyframeQuery, KeyframeReadout};
use llarva_prompt::{Point, Response};
use llarva_sim::{Action, Camera};

use super::{lift, ray_depths};

/// One question to a keyframe model outside the simulator, as `llarva predict` asks it: a
/// frame (with its depth where the model reads depth), the task, and where the episode is.
#[derive(Debug, Clone, Copy)]
pub struct KeyframeQuestion<'a> {
    /// The camera frame.
    pub rgb: &'a RgbImage,
    /// Its depth, metres, row-major (`f32::INFINITY` where nothing is hit), as
    /// [`llarva_sim::read_depth_png`] reads it; needed when the model reads depth.
    pub depth_m: Option<&'a [f32]>,
    /// The task as said.
    pub task: &'a str,
    /// Keyframes the episode has taken so far.
    pub keyframe: usize,
    /// The episode's first frame and its depth, for a model that reads the first frame;
    /// `None` at the first keyframe, where it is `rgb` and `depth_m` themselves.
    pub first: Option<(&'a RgbImage, Option<&'a [f32]>)>,
    /// The gripper's pose now as keyframe values, which a hold keeps (see [`lift`]).
    pub now: Option<[f64; 6]>,
}

/// The largest [`KeyframeQuestion::keyframe`] [`answer`] accepts: an episode's keyframes are
/// a few dozen at most (the models read every index past their last as the last).
pub const MAX_KEYFRAME_INDEX: usize = 1_000;

/// A keyframe model's answer to a [`KeyframeQuestion`].
#[derive(Debug, Clone, PartialEq)]
pub struct KeyframeAnswer {
    /// What the model read out, in pixels and depths.
    pub readout: KeyframeReadout,
    /// The readout lifted through the camera to the next keyframe.
    pub action: Action,
}

impl KeyframeAnswer {
    /// The answer written as a LLARVA answer: one action (the keyframe's values, then the
    /// gripper), and with `trace` a trace of one point, the keyframe's pixel.
    pub fn response(&self, trace: bool) -> Response {
        let mut values = self.action.values.clone();
        values.push(self.action.gripper_open);
        let point = Point {
            x: self.readout.pixel[0].floor() as i32,
            y: self.readout.pixel[1].floor() as i32,
        };
        Response {
            trace: trace.then(|| vec![point]),
            actions: vec![values],
        }
    }
}

/// The gripper's pose in a keyframe history (the last state: x, y, z, roll, pitch, yaw, then
/// the gripper), for [`KeyframeQuestion::now`]; `None` for an empty history or a state too
/// short to hold a pose.
pub fn pose_of_history(history: &[Vec<f64>]) -> Option<[f64; 6]> {
    history
        .last()
        .filter(|s| s.len() >= 6)
        .map(|s| [s[0], s[1], s[2], s[3], s[4], s[5]])
}

/// Asks `net` for the next keyframe and lifts its readout through `camera` (the simulator's
/// default camera, `EnvConfig::default().camera.camera()`, for frames rendered as the
/// training frames were), with the camera's rays where the model reads them.
///
/// # Errors
/// When the model cannot read the question (a missing depth or first frame, a frame of the
/// wrong size) or its readout cannot be lifted.
pub fn answer(
    net: &KeyframeEnsemble,
    question: &KeyframeQuestion<'_>,
    camera: &Camera,
) -> anyhow::Result<KeyframeAnswer> {
    if question.keyframe > MAX_KEYFRAME_INDEX {
        anyhow::bail!(
            "--keyframe {} is not a count of keyframes an episode takes (at most {MAX_KEYFRAME_INDEX})",
            question.keyframe
        );
    }
    let rays = net.reads_rays().then(|| ray_depths(camera, net.config()));
    let (first_rgb, first_depth_m) = question.first.unwrap_or((question.rgb, question.depth_m));
    let readout = net
        .predict(&KeyframeQuery {
            rgb: question.rgb,
            depth_m: question.depth_m,
            description: question.task,
            keyframe: question.keyframe,
            first_rgb: Some(first_rgb),
            first_depth_m,
            ray_depths_m: rays.as_deref(),
        })
        .context("prediction failed")?;
    let action = lift(&readout, question.now, camera)?;
    Ok(KeyframeAnswer { readout, action })
}
