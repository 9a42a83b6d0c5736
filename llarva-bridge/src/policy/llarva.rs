//! The LLaVA-style LLARVA model as a policy: each call builds the instruction with the model's
//! [`PromptSpec`] (h previous states, n actions, the trace on or off), predicts greedily (a
//! model that writes the actions first stops after them, unless the episode pictures need its
//! trace), and returns all n actions of the chunk, which the evaluation loop executes in order
//! before asking again. A model whose keyframe actions sit at its trace points
//! ([`llarva_model::LlarvaConfig::actions_at_points`]) has each action's x and y lifted from its
//! point through the episode's camera ([`crate::keyframe::answer_at_points`]).

use llarva_model::ModelError;
use llarva_model::{GenerationConfig, Llarva, PromptSpec};
use llarva_sim::{Action, Camera, Env, Observation, Policy, PolicyCounts, SimError};

use super::prompted::Prompted;
use super::ModelEpisodeStats;

/// A [`Llarva`] model (its adapter applied) driving the simulated robot.
pub struct LlarvaPolicy {
    model: Llarva,
    generation: GenerationConfig,
    prompted: Prompted,
    /// The episode's camera (from [`Policy::reset`]), which lifts actions at points.
    camera: Option<Camera>,
}

impl std::fmt::Debug for LlarvaPolicy {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("LlarvaPolicy")
            .field("spec", self.prompted.spec())
            .field("steps_seen", &self.prompted.steps_seen())
            .field("stats", self.prompted.stats())
            .finish_non_exhaustive()
    }
}

impl LlarvaPolicy {
    /// A policy from a loaded model and the prompt it was trained with.
    pub fn new(model: Llarva, spec: PromptSpec) -> Self {
        LlarvaPolicy {
            model,
            // A model that writes the actions first need not write the trace to act; a
            // trace-first answer is unaffected.
            generation: GenerationConfig {
                stop_after_actions: true,
                ..GenerationConfig::default()
            },
            prompted: Prompted::new(spec),
            camera: None,
        }
    }

    /// A policy for another worker: the same model (weights shared, not copied), prompt and
    /// generation settings, with a fresh episode state.
    pub fn duplicate(&self) -> Self {
        LlarvaPolicy {
            model: self.model.clone(),
            generation: self.generation,
            prompted: self.prompted.fresh(),
            camera: None,
        }
    }

    /// Whether answers are written to the end, trace included, even by a model that writes
    /// the actions first (the episode pictures draw the predicted trace). Off by default.
    pub fn keep_traces(&mut self, keep: bool) {
        self.generation.stop_after_actions = !keep;
    }

    /// The prompt the model is asked with.
    pub fn spec(&self) -> &PromptSpec {
        self.prompted.spec()
    }

    /// What the current episode did so far.
    pub fn stats(&self) -> &ModelEpisodeStats {
        self.prompted.stats()
    }
}

impl Policy for LlarvaPolicy {
    fn name(&self) -> &str {
        "model"
    }

    fn reset(&mut self, env: &Env) -> Result<(), SimError> {
        self.prompted.reset(env);
        self.camera = Some(*env.camera());
        Ok(())
    }

    fn act(&mut self, observation: &Observation) -> Result<Vec<Action>, SimError> {
        let (model, generation, camera) = (&self.model, &self.generation, self.camera);
        self.prompted
            .act("model", observation, |image, instruction| {
                let answer = model.predict_with(image, instruction, generation)?;
                match (model.actions_sit_at_points(instruction), camera) {
                    (true, Some(camera)) => {
                        crate::keyframe::answer_at_points(&answer, &camera, image.dimensions())
                            .map_err(|e| ModelError::Generation(format!("{e:#}")))
                    }
                    _ => Ok(answer),
                }
            })
    }

    /// Records the state of an observation the policy was not asked to act on (the steps
    /// inside a chunk), so that the next instruction's history holds every step, as the
    /// training records did. Calling it for an observation already seen does nothing.
    fn observe(&mut self, observation: &Observation) {
        self.prompted.observe(observation);
    }

    fn counts(&self) -> PolicyCounts {
        self.prompted.counts()
    }
}
