//! The keyframe model's training data: the scripted expert's keyframes, each with the frame
//! seen before it ([`expert_examples`]).

use std::ops::Range;
use std::sync::Arc;

use llarva_keyframe::{EpisodeFrame, KeyframeConfig, KeyframeExample, KeyframeTarget};
use llarva_sim::{
    Action, Camera, ControlMode, Env, EnvConfig, ExpertPolicy, Observation, Policy, SimError, Task,
};

use super::ray_depths;

/// What [`expert_examples`] made.
#[derive(Debug, Default)]
pub struct ExpertData {
    /// The examples, in scene order.
    pub examples: Vec<KeyframeExample>,
    /// Scenes played.
    pub scenes: usize,
    /// Keyframes the expert asked for after the episode had ended (success before its last
    /// holds), not kept.
    pub after_end: usize,
}

/// The expert's keyframes of `task` on the scenes `seeds` (or, with `keyframes`, from the
/// first seed until that many are kept), each with the frame seen before it. `config` is the
/// environment's (its control mode is set to keyframe control and rendering on).
///
/// # Errors
/// What the environment or the expert return; a keyframe behind the camera.
pub fn expert_examples(
    task: Task,
    config: &EnvConfig,
    seeds: Range<u64>,
    keyframes: Option<usize>,
) -> Result<ExpertData, SimError> {
    let mut env = Env::new(EnvConfig {
        control: ControlMode::EndEffectorKeyframe,
        render_images: true,
        ..config.clone()
    })?;
    let mut data = ExpertData::default();
    // The default model's map and far depth (the vocabulary does not matter here).
    let model = KeyframeConfig::new(Vec::new(), Vec::new(), Default::default());
    let mut rays: Option<Arc<Vec<f32>>> = None;
    for seed in seeds {
        if keyframes.is_some_and(|n| data.examples.len() >= n) {
            break;
        }
        let mut obs = env.reset(task, seed)?;
        let camera = *env.camera();
        // The camera is the configuration's, the same in every scene: its rays once.
        let rays = rays
            .get_or_insert_with(|| Arc::new(ray_depths(&camera, &model)))
            .clone();
        let mut expert = ExpertPolicy::new();
        expert.reset(&env)?;
        data.scenes += 1;
        let description: Arc<str> = obs.description.as_str().into();
        // The episode's first frame, which models with `first_frame` read beside each one.
        let first = obs.frame.as_ref().map(|f| EpisodeFrame {
            rgb: Arc::new(f.rgb.clone()),
            depth_m: Some(Arc::new(f.depth_m.clone())),
        });
        'episode: while !env.is_done() {
            for action in expert.act(&obs)? {
                if env.is_done() {
                    data.after_end += 1;
                    break 'episode;
                }
                let frame = obs.frame.as_ref().ok_or(SimError::EpisodeState(
                    "keyframe data needs rendered frames",
                ))?;
                let target = target_of(&action, &obs, &camera)?;
                data.examples.push(KeyframeExample {
                    rgb: Arc::new(frame.rgb.clone()),
                    depth_m: Some(Arc::new(frame.depth_m.clone())),
                    description: description.clone(),
                    keyframe: obs.step,
                    first: first.clone(),
                    ray_depths_m: Some(rays.clone()),
                    target,
                });
                obs = env.step(&action)?.observation;
            }
        }
    }
    Ok(data)
}

/// The target of an expert keyframe action seen from `camera`.
pub(super) fn target_of(
    action: &Action,
    obs: &Observation,
    camera: &Camera,
) -> Result<KeyframeTarget, SimError> {
    let v = &action.values;
    let position = [v[0], v[1], v[2]];
    let pixel = camera.project(position).ok_or(SimError::EpisodeState(
        "an expert keyframe behind the camera",
    ))?;
    let now = llarva_sim::keyframe_values(&obs.tcp);
    let moved = (0..3).map(|i| (v[i] - now[i]).powi(2)).sum::<f64>().sqrt();
    Ok(KeyframeTarget {
        pixel: [pixel.x, pixel.y],
        depth_m: camera.world_to_camera(position)[2],
        yaw: v[5],
        hold: moved < 1e-3 && (v[5] - now[5]).abs() < 0.01,
        gripper_open: action.gripper_open > 0.5,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    #[test]
    fn expert_keyframes_project_into_the_frame_and_holds_are_marked() -> anyhow::Result<()> {
        let data = expert_examples(Task::PickAndLift, &EnvConfig::default(), 0..2, None)?;
        assert_eq!(data.scenes, 2);
        assert!(data.examples.len() >= 6, "{}", data.examples.len());
        // A pick closes the gripper in place: one hold per scene at least.
        assert!(data.examples.iter().filter(|e| e.target.hold).count() >= 2);
        for e in &data.examples {
            let [x, y] = e.target.pixel;
            assert!(
                (0.0..128.0).contains(&x) && (0.0..128.0).contains(&y),
                "{x}, {y}"
            );
            assert!(e.target.depth_m > 0.3 && e.target.depth_m < 3.0);
            assert_eq!(e.depth_m.as_ref().map(|d| d.len()), Some(128 * 128));
        }
        Ok(())
    }
}
