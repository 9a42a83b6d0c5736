//! The keyframe model ([`KeyframeNet`](llarva_keyframe::KeyframeNet)) in the simulator: its vocabulary, its training data
//! from the scripted expert, its answer lifted to a keyframe action, and its training run.
//!
//! **Data.** [`expert_examples`] plays the expert in keyframe control and keeps, before each
//! keyframe, the frame the policy would see (colour and depth), the task's words, the
//! keyframe's index, and the keyframe: the pixel and camera depth its TCP position projects
//! to, its yaw, whether it holds the TCP in place (a gripper-only keyframe: within 1 mm and
//! 0.01 rad of the pose before it) and the gripper. Scenes come from seeds far from the
//! evaluation's (1 000 000 up): training from 0, the held-out check from 2 000 000.
//!
//! **Acting** ([`lift`]): the heat map's pixel and the depth map's depth at it, through the
//! camera's inverse projection, give the position; the yaw map's value the yaw (the gripper
//! points down, roll and pitch 0, as every expert keyframe does); a hold keeps the measured
//! TCP pose. The keyframe index is the number of keyframes the episode has taken
//! (`Observation::step`), the policy's own clock. [`answer`] asks a model one
//! [`KeyframeQuestion`] outside the simulator (a frame from a file) and lifts the answer.

mod answer;
mod data;
mod lift;
mod training;

use llarva_keyframe::KeyframeConfig;
use llarva_sim::{Env, EnvConfig, SimError, Task, PALETTE};

pub use answer::{answer, pose_of_history, KeyframeAnswer, KeyframeQuestion, MAX_KEYFRAME_INDEX};
pub use data::{expert_examples, ExpertData};
pub use lift::{answer_at_points, lift, ray_depths};
pub use training::{task_weights, KeyframeProgress, KeyframeTraining, KEYFRAME_LOG, TRAINING_FILE};

/// Words of the drawer tasks read into slots, like the colours.
pub const DRAWER_WORDS: [&str; 3] = ["bottom", "middle", "top"];

/// Seed of the first held-out scene of [`expert_examples`] checks (training uses seeds from 0,
/// the evaluation from 1 000 000).
pub const HELD_OUT_FIRST_SEED: u64 = 2_000_000;

/// The keyframe model's vocabulary for the simulator's tasks: the words of their descriptions
/// as a bag (colours and drawer names excluded), the palette's colours and the drawer names as
/// slot words, and the palette's RGB for the colour-match inputs.
///
/// # Errors
/// When a scene cannot be built.
pub fn sim_config() -> Result<KeyframeConfig, SimError> {
    let slot_words: Vec<String> = PALETTE
        .iter()
        .map(|(name, _)| name.to_string())
        .chain(DRAWER_WORDS.iter().map(|w| w.to_string()))
        .collect();
    let word_colours = PALETTE
        .iter()
        .map(|(name, rgb)| (name.to_string(), *rgb))
        .collect();
    let mut env = Env::new(EnvConfig {
        render_images: false,
        ..EnvConfig::default()
    })?;
    let mut bag = std::collections::BTreeSet::new();
    for task in Task::ALL {
        // A few scenes per task say every phrasing (push_buttons names one to three buttons).
        for seed in 0..12 {
            env.reset(task, seed)?;
            let Some(scene) = env.scene() else { continue };
            for w in scene
                .description()
                .split(|c: char| !c.is_alphanumeric())
                .filter(|w| !w.is_empty())
            {
                let w = w.to_lowercase();
                if !slot_words.contains(&w) && w.parse::<f64>().is_err() {
                    bag.insert(w);
                }
            }
        }
    }
    Ok(KeyframeConfig::new(
        bag.into_iter().collect(),
        slot_words,
        word_colours,
    ))
}

#[cfg(test)]
mod tests {
    use super::*;
    #[test]
    fn the_vocabulary_has_the_task_verbs_and_every_colour() -> anyhow::Result<()> {
        let c = sim_config()?;
        for w in ["reach", "push", "stack", "drawer", "slide"] {
            assert!(
                c.task_words.iter().any(|t| t == w),
                "{w} missing from {:?}",
                c.task_words
            );
        }
        assert_eq!(c.slot_words.len(), PALETTE.len() + 3);
        assert_eq!(c.word_colours.len(), PALETTE.len());
        Ok(())
    }
}
