//! The image-only behaviour-cloning baseline as a policy: one action per call, from the frame
//! and the current state, asked as an instruction with one previous state and one action.

use llarva_model::{ImageBc, PromptSpec};
use llarva_sim::{Action, Env, Observation, Policy, PolicyCounts, SimError};

use super::prompted::Prompted;
use super::ModelEpisodeStats;

/// An [`ImageBc`] network driving the simulated robot.
pub struct ImageBcPolicy {
    model: ImageBc,
    prompted: Prompted,
}

impl std::fmt::Debug for ImageBcPolicy {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ImageBcPolicy")
            .field("steps_seen", &self.prompted.steps_seen())
            .field("stats", self.prompted.stats())
            .finish_non_exhaustive()
    }
}

impl ImageBcPolicy {
    /// The baseline as a policy.
    pub fn new(model: ImageBc) -> Self {
        let spec = PromptSpec {
            history: 1,
            steps: 1,
            trace: false,
            ..PromptSpec::default()
        };
        ImageBcPolicy {
            model,
            prompted: Prompted::new(spec),
        }
    }

    /// A policy for another worker: the same network (weights shared, not copied), with a
    /// fresh episode state.
    pub fn duplicate(&self) -> Self {
        ImageBcPolicy {
            model: self.model.clone(),
            prompted: self.prompted.fresh(),
        }
    }

    /// What the current episode did so far.
    pub fn stats(&self) -> &ModelEpisodeStats {
        self.prompted.stats()
    }
}

impl Policy for ImageBcPolicy {
    fn name(&self) -> &str {
        "image-bc"
    }

    fn reset(&mut self, env: &Env) -> Result<(), SimError> {
        self.prompted.reset(env);
        Ok(())
    }

    fn act(&mut self, observation: &Observation) -> Result<Vec<Action>, SimError> {
        let model = &self.model;
        self.prompted
            .act("image-bc", observation, |image, instruction| {
                model.predict(image, instruction)
            })
    }

    /// Records the state of an observation the policy was not asked to act on, as
    /// [`super::LlarvaPolicy`] does (the baseline's instruction holds the current state).
    fn observe(&mut self, observation: &Observation) {
        self.prompted.observe(observation);
    }

    fn counts(&self) -> PolicyCounts {
        self.prompted.counts()
    }
}
