//! Learned models as [`Policy`](llarva_sim::Policy)s: the adapters between llarva-model and llarva-sim, one policy
//! type per kind of model.
//!
//! - [`LlarvaPolicy`]: the LLaVA-style [`llarva_model::Llarva`], asked in words exactly as
//!   `llarva demos` wrote the training records (h previous states, n actions, the trace on or
//!   off), all n actions of its answer returned as one chunk;
//! - [`ImageBcPolicy`]: the image-only behaviour-cloning baseline, asked the same way with one
//!   state and one action;
//! - [`KeyframePolicy`]: the keyframe network (or an ensemble of them), one gripper pose per
//!   call, lifted from its pixel and height readout through the episode's camera.
//!
//! [`ModelSource::resolve`] reads a model folder once (where it is, its adapter, what kind of
//! model it holds, the prompt it was trained with) and [`ModelSource::load`] builds the policy
//! for it, a [`LoadedPolicy`].
//!
//! An answer that does not parse, or parses into the wrong shape (not n actions, or an action of
//! the wrong length or with a non-finite value), or a keyframe readout that lifts to no pose,
//! does not stop the evaluation: it is counted as a parse failure, logged at warn with the task,
//! scene seed and step, and replaced by one [`hold_action`]. Holding is the least surprising
//! thing a robot can do with no command, and it leaves the next step's observation, and so the
//! next question, as close as possible to the one that failed. Any other model error (a tensor
//! error, missing normalization statistics for this robot) would fail at every step, so it ends
//! the evaluation: `act` returns it as [`SimError::Policy`], the model's error its source, and
//! the evaluation returns it with the episode it stopped.
//!
//! This module holds no model or physics code: it only composes them.

mod image_bc;
mod keyframe;
mod llarva;
mod loaded;
mod prompted;
mod source;

use std::time::Instant;

use llarva_prompt::Point;
use llarva_sim::{Action, BoxError, ControlMode, Env, Frame, Observation, PolicyCounts, SimError};

pub use image_bc::ImageBcPolicy;
pub use keyframe::KeyframePolicy;
pub use llarva::{LlarvaPolicy, TaskModels};
pub use loaded::LoadedPolicy;
pub use source::{ModelKind, ModelSource, PolicyChoice};

/// What one episode of a model policy did, for the report and the media.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct ModelEpisodeStats {
    /// Calls to the model.
    pub predictions: usize,
    /// Answers that did not parse or had the wrong shape (each replaced by a hold action).
    pub parse_failures: usize,
    /// Wall time of each call, milliseconds.
    pub call_ms: Vec<f64>,
    /// The trace the model predicted at its first call, in pixels of the camera frame.
    pub first_trace: Option<Vec<Point>>,
}

/// The action that keeps the robot where it is: zero velocity or delta, the measured joints for
/// absolute joint position control, the measured gripper pose for keyframe control, the
/// gripper as it is.
pub fn hold_action(observation: &Observation) -> Action {
    let values = match observation.control {
        ControlMode::JointPosition => observation.joint_positions.clone(),
        ControlMode::DeltaEndEffector => vec![0.0; 6],
        ControlMode::EndEffectorKeyframe => llarva_sim::keyframe_values(&observation.tcp).to_vec(),
        ControlMode::JointVelocity | ControlMode::DeltaJointPosition => {
            vec![0.0; observation.joint_positions.len()]
        }
    };
    Action::new(observation.control, values, observation.gripper_open)
}

/// Why an answer was not usable.
#[derive(Debug)]
enum Unusable {
    /// Counted as a parse failure; the episode goes on with a hold action.
    Parse(String),
    /// Ends the evaluation.
    Fatal(BoxError),
}

/// What every model policy keeps of the episode it plays: the scene (named in the warning about
/// an unusable answer) and what the model did.
#[derive(Debug, Clone, Default)]
struct Episode {
    scene_seed: u64,
    stats: ModelEpisodeStats,
}

impl Episode {
    /// A fresh episode in the scene `env` was just reset to.
    fn reset(&mut self, env: &Env) {
        *self = Episode {
            scene_seed: env.scene().map_or(0, |s| s.seed),
            stats: ModelEpisodeStats::default(),
        };
    }

    /// Counts a call to the model that started at `started`: the time is measured up to here,
    /// whether the call answered or failed.
    fn count_call(&mut self, started: Instant) {
        self.stats
            .call_ms
            .push(1e3 * started.elapsed().as_secs_f64());
        self.stats.predictions += 1;
    }

    fn counts(&self) -> PolicyCounts {
        PolicyCounts {
            predictions: self.stats.predictions,
            parse_failures: self.stats.parse_failures,
            decoded: self.stats.predictions,
        }
    }

    /// What `act` returns for a prediction: its actions, one hold action for an unusable
    /// answer (counted and logged), or the error that ends the evaluation, in the name of
    /// `policy`.
    fn settle(
        &mut self,
        policy: &str,
        observation: &Observation,
        predicted: Result<Vec<Action>, Unusable>,
    ) -> Result<Vec<Action>, SimError> {
        match predicted {
            Ok(actions) => Ok(actions),
            Err(Unusable::Parse(reason)) => {
                self.stats.parse_failures += 1;
                tracing::warn!(
                    task = %observation.task,
                    scene_seed = self.scene_seed,
                    step = observation.step,
                    "unusable answer ({reason}); holding still for one step"
                );
                Ok(vec![hold_action(observation)])
            }
            Err(Unusable::Fatal(source)) => Err(SimError::Policy {
                policy: policy.to_owned(),
                source,
            }),
        }
    }
}

/// The camera frame every model reads; an environment that renders none cannot be played.
fn frame_of(observation: &Observation) -> Result<&Frame, Unusable> {
    observation.frame.as_ref().ok_or_else(|| {
        Unusable::Fatal(
            "the model policy needs camera frames, but the environment renders none".into(),
        )
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use llarva_sim::{EnvConfig, Task};

    fn observation(control: ControlMode) -> Observation {
        let mut env = Env::new(EnvConfig {
            render_images: false,
            control,
            ..EnvConfig::default()
        })
        .unwrap_or_else(|e| panic!("{e}"));
        env.reset(Task::ReachTarget, 0)
            .unwrap_or_else(|e| panic!("{e}"))
    }

    #[test]
    fn hold_actions_have_the_environment_shape_and_keep_the_robot_still() {
        for control in ControlMode::ALL {
            let obs = observation(control);
            let hold = hold_action(&obs);
            let dof = obs.joint_positions.len();
            assert!(hold.validate(dof).is_ok(), "{control}");
            assert_eq!(hold.gripper_open, obs.gripper_open);
            if control == ControlMode::JointPosition {
                assert_eq!(hold.values, obs.joint_positions);
            } else if control.is_keyframe() {
                assert_eq!(hold.values, llarva_sim::keyframe_values(&obs.tcp));
            } else {
                assert!(hold.values.iter().all(|v| *v == 0.0), "{control}");
            }
        }
    }

    #[test]
    fn an_unusable_answer_is_counted_and_held() {
        let obs = observation(ControlMode::JointVelocity);
        let mut episode = Episode::default();
        let actions = episode
            .settle("model", &obs, Err(Unusable::Parse("no actions".into())))
            .unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(actions, vec![hold_action(&obs)]);
        assert_eq!(episode.counts().parse_failures, 1);
        let fatal = episode.settle("model", &obs, Err(Unusable::Fatal("broken".into())));
        assert!(
            matches!(&fatal, Err(SimError::Policy { policy, .. }) if policy == "model"),
            "{fatal:?}"
        );
        assert_eq!(episode.counts().parse_failures, 1);
    }
}
