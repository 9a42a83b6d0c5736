//! From the network's maps to a keyframe: the inputs it reads, and the peak of the heat map
//! refined over a window, with the depth, yaw and heads read there.

use candle_core::Tensor;

use llarva_nn::{NnError, Result};

use crate::*;

/// What the network reads: the frames `(b, grid, grid, patch * patch * channels)`, the
/// conditioning `(b, condition_len)`, and with [`KeyframeConfig::depth_residual`] the observed
/// depth per map cell `(b, map * map)`, and with [`KeyframeConfig::height_reading`] the rays'
/// plane depths and depth change per metre of height, `(b, map * map)` each.
pub(crate) struct Inputs {
    pub(crate) image: Tensor,
    pub(crate) cond: Tensor,
    pub(crate) observed: Option<Tensor>,
    pub(crate) rays: Option<(Tensor, Tensor)>,
}

/// The nearest depth the image shows within each cell of a `map` x `map` grid over a `size`
/// x `size` depth image, capped at `far` (a ray that hits nothing reads `far`).
pub(crate) fn observed_depth(depth: &[f32], size: usize, map: usize, far: f64) -> Vec<f32> {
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
        .ok_or_else(|| NnError::Data("no readout for the query".into()))
}

pub(crate) fn sigmoid(v: f32) -> f64 {
    1.0 / (1.0 + (-f64::from(v)).exp())
}

/// The heat map's peak refined by the softmax-weighted mean over a window around it, in map
/// coordinates (cell centres at i + 0.5).
pub(crate) fn peak(logits: &[f32], map: usize, radius: usize) -> (f64, f64) {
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
pub(crate) fn bilinear(values: &[f32], map: usize, x: f64, y: f64) -> f64 {
    let fx = (x - 0.5).clamp(0.0, (map - 1) as f64);
    let fy = (y - 0.5).clamp(0.0, (map - 1) as f64);
    let (x0, y0) = (fx.floor() as usize, fy.floor() as usize);
    let (x1, y1) = ((x0 + 1).min(map - 1), (y0 + 1).min(map - 1));
    let (ax, ay) = (fx - x0 as f64, fy - y0 as f64);
    let at = |x: usize, y: usize| f64::from(values[y * map + x]);
    (1.0 - ay) * ((1.0 - ax) * at(x0, y0) + ax * at(x1, y0))
        + ay * ((1.0 - ax) * at(x0, y1) + ax * at(x1, y1))
}
