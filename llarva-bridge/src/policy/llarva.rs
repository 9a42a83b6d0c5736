//! The LLaVA-style LLARVA model as a policy: each call builds the instruction with the model's
//! [`PromptSpec`] (h previous states, n actions, the trace on or off), predicts greedily (a
//! model that writes the actions first stops after them, unless the episode pictures need its
//! trace; [`LlarvaPolicy::sample_retries`] samples every answer after the episode's first
//! instead), and returns all n actions of the chunk, which the evaluation loop executes in order
//! before asking again. A model whose keyframe actions sit at its trace points
//! ([`llarva_model::LlarvaConfig::actions_at_points`]) has each action's x and y lifted from its
//! point through the episode's camera ([`crate::keyframe::answer_at_points`]).

use llarva_model::{DecodeThreads, ModelError, TaskAdapters};
use llarva_model::{GenerationConfig, Llarva, PromptSpec, Sampling};
use llarva_sim::{Action, Camera, Env, Observation, Policy, PolicyCounts, SimError};

use super::prompted::Prompted;
use super::ModelEpisodeStats;

/// The model or models a [`LlarvaPolicy`] answers with.
#[derive(Debug, Clone)]
pub enum TaskModels {
    /// One model, its adapter (if any) applied, for every task.
    One(Box<Llarva>),
    /// One adapter per task ([`TaskAdapters`]): each instruction answered by the adapter
    /// trained on its task words.
    ByTask(Box<TaskAdapters>),
}

impl TaskModels {
    /// The model that answers an instruction of task phrase `task`.
    pub fn model_for(&self, task: &str) -> &Llarva {
        match self {
            TaskModels::One(model) => model,
            TaskModels::ByTask(set) => set.model_for(task),
        }
    }

    /// Decodes on `threads` in every model.
    pub fn set_decode_threads(&mut self, threads: DecodeThreads) {
        match self {
            TaskModels::One(model) => model.set_decode_threads(threads),
            TaskModels::ByTask(set) => set.set_decode_threads(threads),
        }
    }
}

/// A [`Llarva`] model (its adapter applied), or one adapter per task, driving the simulated
/// robot.
pub struct LlarvaPolicy {
    models: TaskModels,
    generation: GenerationConfig,
    prompted: Prompted,
    /// The episode's camera (from [`Policy::reset`]), which lifts actions at points.
    camera: Option<Camera>,
    /// The temperature of the answers after the episode's first (greedy when `None`).
    retry_temperature: Option<f64>,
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
        LlarvaPolicy::with_models(TaskModels::One(Box::new(model)), spec)
    }

    /// A policy from one model or one adapter per task, and the prompt they were trained with.
    pub fn with_models(models: TaskModels, spec: PromptSpec) -> Self {
        LlarvaPolicy {
            models,
            // A model that writes the actions first need not write the trace to act; a
            // trace-first answer is unaffected.
            generation: GenerationConfig {
                stop_after_actions: true,
                ..GenerationConfig::default()
            },
            prompted: Prompted::new(spec),
            camera: None,
            retry_temperature: None,
        }
    }

    /// A policy for another worker: the same model (weights shared, not copied), prompt and
    /// generation settings, with a fresh episode state.
    pub fn duplicate(&self) -> Self {
        LlarvaPolicy {
            models: self.models.clone(),
            generation: self.generation,
            prompted: self.prompted.fresh(),
            camera: None,
            retry_temperature: self.retry_temperature,
        }
    }

    /// Whether answers are written to the end, trace included, even by a model that writes
    /// the actions first (the episode pictures draw the predicted trace). Off by default.
    pub fn keep_traces(&mut self, keep: bool) {
        self.generation.stop_after_actions = !keep;
    }

    /// Samples every answer after the episode's first at `temperature` (the whole allowed
    /// distribution, no nucleus cut) instead of choosing greedily; `None` (the default) keeps
    /// every answer greedy. In keyframe control a greedy try after a miss writes nearly the
    /// spot it missed from, so a sampled one explores instead: on reach_target it converted
    /// 71 % of p16's misses where greedy tries converted 60 % (docs/training.md). The first
    /// answer stays greedy. The sampler's seed comes from the step and the joint positions, so
    /// an episode replays the same.
    ///
    /// # Errors
    /// A temperature that is not a finite number above 0, named.
    pub fn sample_retries(&mut self, temperature: Option<f64>) -> anyhow::Result<()> {
        if let Some(t) = temperature.filter(|t| !(t.is_finite() && *t > 0.0)) {
            anyhow::bail!("the retry temperature must be a finite number above 0, not {t}");
        }
        self.retry_temperature = temperature;
        Ok(())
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
        let mut generation = self.generation;
        if let (Some(temperature), true) = (self.retry_temperature, observation.step > 0) {
            generation.sampling = Sampling::TopP {
                temperature,
                top_p: 1.0,
            };
            generation.seed = observation
                .joint_positions
                .iter()
                .fold(observation.step as u64, |seed, q| {
                    seed.rotate_left(7) ^ q.to_bits()
                });
        }
        let (models, generation, camera) = (&self.models, &generation, self.camera);
        self.prompted
            .act("model", observation, |image, instruction| {
                let model = models.model_for(&instruction.task);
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

#[cfg(test)]
mod tests {
    use std::path::Path;

    use llarva_sim::{ControlMode, Env, EnvConfig, Policy, Task};

    use crate::policy::{LoadedPolicy, ModelSource, PolicyChoice};

    /// The shipped folder's LLaVA model (no adapter: per-step joint velocity), as a policy.
    fn policy(config: &EnvConfig) -> LoadedPolicy {
        let shipped = Path::new(env!("CARGO_MANIFEST_DIR")).join("../models/llarva-tiny");
        let adapter = Path::new(llarva_model::NO_ADAPTER);
        ModelSource::resolve(PolicyChoice::Model, Some(&shipped), Some(adapter))
            .and_then(|source| source.load(config))
            .unwrap_or_else(|e| panic!("{e:#}"))
    }

    #[test]
    fn sampled_retries_keep_the_first_answer_greedy_and_sample_the_later_ones_reproducibly() {
        let config = EnvConfig {
            control: ControlMode::JointVelocity,
            ..EnvConfig::default()
        };
        let mut greedy = policy(&config);
        for bad in [0.0, -1.0, f64::NAN, f64::INFINITY] {
            let err = greedy.sample_retries(Some(bad)).expect_err("refused");
            assert!(err.to_string().contains("retry temperature"), "{err}");
        }
        let mut sampled = [policy(&config), policy(&config)];
        for p in &mut sampled {
            p.sample_retries(Some(1.0))
                .unwrap_or_else(|e| panic!("{e}"));
        }
        let mut env = Env::new(config).unwrap_or_else(|e| panic!("{e}"));
        let first = env
            .reset(Task::ReachTarget, 1_000_000)
            .unwrap_or_else(|e| panic!("{e}"));
        for p in std::iter::once(&mut greedy).chain(&mut sampled) {
            p.reset(&env).unwrap_or_else(|e| panic!("{e}"));
        }
        let act = |p: &mut LoadedPolicy, o| p.act(o).unwrap_or_else(|e| panic!("{e}"));
        let want = act(&mut greedy, &first);
        for p in &mut sampled {
            assert_eq!(act(p, &first), want, "the first answer is greedy");
        }
        let second = env
            .step(&want[0])
            .unwrap_or_else(|e| panic!("{e}"))
            .observation;
        assert_eq!(second.step, 1);
        let greedy_second = act(&mut greedy, &second);
        let [a, b] = &mut sampled;
        let (a, b) = (act(a, &second), act(b, &second));
        assert_eq!(a, b, "the same state gives the same sample");
        assert_ne!(a, greedy_second, "a later answer is sampled");
    }
}
