//! The keyframe model's readout lifted through the camera: the rays of its map cells
//! ([`ray_depths`]) and the keyframe action a readout names ([`lift`]).

use llarva_keyframe::{KeyframeConfig, KeyframeReadout};
use llarva_sim::{Action, Camera, ControlMode, TABLE_TOP_Z_M};
use llarva_trace::Pixel;

/// The camera's rays over the `config.map_size`² grid of its image, as
/// [`KeyframeQuery::ray_depths_m`](llarva_keyframe::KeyframeQuery::ray_depths_m) reads them: for
/// each cell (row-major) the depth along the optical axis at which the ray through the cell's
/// centre meets the table's top (z = [`TABLE_TOP_Z_M`]), then for each cell the change of that
/// depth per metre above the table. A ray that does not go down (above the horizon) reads
/// `config.depth_far_m` and 0.
///
/// ```
/// # fn main() -> anyhow::Result<()> {
/// let camera = llarva_sim::EnvConfig::default().camera.camera()?;
/// let config = llarva_bridge::keyframe::sim_config()?; // a 64 x 64 map
/// let rays = llarva_bridge::keyframe::ray_depths(&camera, &config);
/// assert_eq!(rays.len(), 2 * 64 * 64);
/// // The front camera looks down at the table: a point higher up on a ray is nearer.
/// assert!(rays[32 * 64 + 32] > 0.5 && rays[64 * 64 + 32 * 64 + 32] < 0.0);
/// # Ok(())
/// # }
/// ```
pub fn ray_depths(camera: &Camera, config: &KeyframeConfig) -> Vec<f32> {
    let (map, far_m) = (config.map_size, config.depth_far_m);
    let intrinsics = camera.intrinsics();
    let (sx, sy) = (
        f64::from(intrinsics.width) / map as f64,
        f64::from(intrinsics.height) / map as f64,
    );
    let eye_z = camera.eye()[2];
    let cells = map * map;
    let mut out = vec![0f32; 2 * cells];
    for i in 0..cells {
        let pixel = Pixel::new(sx * ((i % map) as f64 + 0.5), sy * ((i / map) as f64 + 0.5));
        // World z gained per metre of depth along this ray (negative when it goes down).
        let dz = camera.unproject(pixel, 1.0).map_or(0.0, |p| p[2] - eye_z);
        let (plane, per_m) = if dz < -1e-3 {
            ((TABLE_TOP_Z_M - eye_z) / dz, 1.0 / dz)
        } else {
            (far_m, 0.0)
        };
        out[i] = plane as f32;
        out[cells + i] = per_m as f32;
    }
    out
}

/// The keyframe action a readout names, seen from `camera`. `now` is the TCP pose as keyframe
/// values ([`llarva_sim::keyframe_values`]), which a hold keeps; without it a hold goes where
/// the heat map points (at the gripper, in a hold).
///
/// # Errors
/// A depth that is not positive and finite.
pub fn lift(
    readout: &KeyframeReadout,
    now: Option<[f64; 6]>,
    camera: &Camera,
) -> Result<Action, llarva_trace::TraceError> {
    let values = match now {
        Some(now) if readout.hold > 0.5 => now.to_vec(),
        _ => {
            let p = camera.unproject(
                Pixel::new(readout.pixel[0], readout.pixel[1]),
                readout.depth_m,
            )?;
            vec![p[0], p[1], p[2], 0.0, 0.0, readout.yaw]
        }
    };
    let gripper = if readout.gripper_open > 0.5 { 1.0 } else { 0.0 };
    Ok(Action::new(
        ControlMode::EndEffectorKeyframe,
        values,
        gripper,
    ))
}

/// A keyframe answer whose actions sit at its trace points
/// ([`LlarvaConfig::actions_at_points`](llarva_model::LlarvaConfig::actions_at_points)), in the
/// robot's units: action k's x and y become the point where the ray through trace point
/// k + 1 (the pixel's centre, in an image of `image` pixels seen by `camera`) meets the
/// height z the action holds. The rest of each action is kept as written.
///
/// ```
/// # fn main() -> anyhow::Result<()> {
/// use llarva_prompt::{Point, Response};
/// let camera = llarva_sim::EnvConfig::default().camera.camera()?;
/// let target = [0.45, 0.1, 1.0];
/// let pixel = camera.project(target).unwrap().to_int();
/// let answer = Response {
///     trace: Some(vec![Point { x: 64, y: 14 }, Point { x: pixel.x, y: pixel.y }]),
///     actions: vec![vec![0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]],
/// };
/// let lifted = llarva_bridge::keyframe::answer_at_points(&answer, &camera, (128, 128))?;
/// // Within the pixel's footprint (about 6 mm here) of the target, at the height written.
/// let a = &lifted.actions[0];
/// assert!((a[0] - target[0]).abs() < 0.01 && (a[1] - target[1]).abs() < 0.01);
/// assert_eq!(a[2], 1.0);
/// # Ok(())
/// # }
/// ```
///
/// # Errors
/// An answer with fewer than `actions + 1` trace points, an action of fewer than 3 values, or
/// a ray that does not meet the height in front of the camera.
pub fn answer_at_points(
    response: &llarva_prompt::Response,
    camera: &Camera,
    image: (u32, u32),
) -> anyhow::Result<llarva_prompt::Response> {
    let points = response.trace.as_deref().unwrap_or_default();
    if points.len() < response.actions.len() + 1 {
        anyhow::bail!(
            "{} actions sit at trace points 1 to {}, and the answer has {} points",
            response.actions.len(),
            response.actions.len(),
            points.len()
        );
    }
    let intrinsics = camera.intrinsics();
    let (sx, sy) = (
        f64::from(intrinsics.width) / f64::from(image.0.max(1)),
        f64::from(intrinsics.height) / f64::from(image.1.max(1)),
    );
    let mut out = response.clone();
    for (k, action) in out.actions.iter_mut().enumerate() {
        let point = points[k + 1];
        let Some(&z) = action.get(2) else {
            anyhow::bail!(
                "action {k} has {} values: no height to lift to",
                action.len()
            );
        };
        let ray = camera.ray(Pixel::new(
            sx * (f64::from(point.x) + 0.5),
            sy * (f64::from(point.y) + 0.5),
        ));
        let t = (z - ray.origin[2]) / ray.direction[2];
        if !(t.is_finite() && t > 0.0) {
            anyhow::bail!(
                "the ray through trace point {} ({}, {}) does not reach height {z} m in front of the camera",
                k + 1,
                point.x,
                point.y
            );
        }
        action[0] = ray.origin[0] + t * ray.direction[0];
        action[1] = ray.origin[1] + t * ray.direction[1];
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::super::data::target_of;
    use super::super::expert_examples;
    use super::*;
    use llarva_sim::{Env, EnvConfig, ExpertPolicy, Policy, Task};
    #[test]
    fn a_perfect_readout_lifts_back_to_the_expert_keyframe() -> anyhow::Result<()> {
        let mut env = Env::new(EnvConfig {
            control: ControlMode::EndEffectorKeyframe,
            ..EnvConfig::default()
        })?;
        let obs = env.reset(Task::Destack, 5)?;
        let camera = *env.camera();
        let mut expert = ExpertPolicy::new();
        expert.reset(&env)?;
        let action = expert.act(&obs)?.remove(0);
        let t = target_of(&action, &obs, &camera)?;
        let readout = KeyframeReadout {
            pixel: t.pixel,
            depth_m: t.depth_m,
            yaw: t.yaw,
            hold: 0.0,
            gripper_open: 1.0,
        };
        let now = llarva_sim::keyframe_values(&obs.tcp);
        let lifted = lift(&readout, Some(now), &camera)?;
        for (a, b) in lifted.values.iter().zip(&action.values) {
            assert!(
                (a - b).abs() < 1e-6,
                "{:?} against {:?}",
                lifted.values,
                action.values
            );
        }
        assert_eq!(lifted.gripper_open, action.gripper_open);
        // A hold keeps the measured pose.
        let held = lift(
            &KeyframeReadout {
                hold: 0.9,
                ..readout
            },
            Some(now),
            &camera,
        )?;
        assert_eq!(held.values, now.to_vec());
        Ok(())
    }

    #[test]
    fn a_height_along_a_ray_lifts_to_that_height_above_the_table() -> anyhow::Result<()> {
        let camera = EnvConfig::default().camera.camera()?;
        let config = KeyframeConfig::new(Vec::new(), Vec::new(), Default::default());
        let map = config.map_size;
        let rays = ray_depths(&camera, &config);
        let width = f64::from(camera.intrinsics().width);
        for (cell, height) in [
            (40 * map + 20, 0.0),
            (50 * map + 32, 0.12),
            (45 * map + 50, 0.3),
        ] {
            let depth = f64::from(rays[cell]) + f64::from(rays[map * map + cell]) * height;
            let scale = width / map as f64;
            let pixel = Pixel::new(
                scale * ((cell % map) as f64 + 0.5),
                scale * ((cell / map) as f64 + 0.5),
            );
            let p = camera.unproject(pixel, depth)?;
            assert!(
                (p[2] - (TABLE_TOP_Z_M + height)).abs() < 1e-4,
                "cell {cell}: z {} for height {height}",
                p[2]
            );
        }
        // The expert's examples carry them.
        let data = expert_examples(Task::ReachTarget, &EnvConfig::default(), 0..1, None)?;
        assert_eq!(
            data.examples[0].ray_depths_m.as_deref().map(Vec::as_slice),
            Some(rays.as_slice())
        );
        Ok(())
    }
}
