//! [`LoadedPolicy`]: whichever of the three policies a model folder held, as one type that
//! an evaluation can play and read the episode statistics of.

use llarva_sim::{Action, Env, Observation, Policy, PolicyCounts, SimError};

use super::{ImageBcPolicy, KeyframePolicy, LlarvaPolicy, ModelEpisodeStats};

/// The policy [`ModelSource::load`](crate::ModelSource::load) built: one of the three, itself a [`Policy`] that answers
/// as the one it holds, so that an evaluation can play whichever the folder held. Each is boxed,
/// since their sizes differ by kilobytes.
#[derive(Debug)]
pub enum LoadedPolicy {
    /// A LLaVA-style model.
    Llarva(Box<LlarvaPolicy>),
    /// The image-BC baseline.
    ImageBc(Box<ImageBcPolicy>),
    /// A keyframe model or ensemble.
    Keyframe(Box<KeyframePolicy>),
}

impl LoadedPolicy {
    /// A policy for another worker: the same model (weights shared, not copied) and settings,
    /// with a fresh episode state.
    pub fn duplicate(&self) -> Self {
        match self {
            LoadedPolicy::Llarva(p) => LoadedPolicy::Llarva(Box::new(p.duplicate())),
            LoadedPolicy::ImageBc(p) => LoadedPolicy::ImageBc(Box::new(p.duplicate())),
            LoadedPolicy::Keyframe(p) => LoadedPolicy::Keyframe(Box::new(p.duplicate())),
        }
    }

    /// Whether a LLaVA model writes its answers to the end, trace included
    /// ([`LlarvaPolicy::keep_traces`]); the other models answer in one piece and ignore it.
    pub fn keep_traces(&mut self, keep: bool) {
        if let LoadedPolicy::Llarva(p) = self {
            p.keep_traces(keep);
        }
    }

    /// Whether a LLaVA model samples its answers after the episode's first, at this
    /// temperature ([`LlarvaPolicy::sample_retries`]); the other models ignore it.
    ///
    /// # Errors
    /// A temperature that is not a finite number above 0.
    pub fn sample_retries(&mut self, temperature: Option<f64>) -> anyhow::Result<()> {
        match self {
            LoadedPolicy::Llarva(p) => p.sample_retries(temperature),
            _ => Ok(()),
        }
    }

    /// What the current episode did so far.
    pub fn stats(&self) -> &ModelEpisodeStats {
        match self {
            LoadedPolicy::Llarva(p) => p.stats(),
            LoadedPolicy::ImageBc(p) => p.stats(),
            LoadedPolicy::Keyframe(p) => p.stats(),
        }
    }

    fn inner(&self) -> &dyn Policy {
        match self {
            LoadedPolicy::Llarva(p) => p.as_ref(),
            LoadedPolicy::ImageBc(p) => p.as_ref(),
            LoadedPolicy::Keyframe(p) => p.as_ref(),
        }
    }

    fn inner_mut(&mut self) -> &mut dyn Policy {
        match self {
            LoadedPolicy::Llarva(p) => p.as_mut(),
            LoadedPolicy::ImageBc(p) => p.as_mut(),
            LoadedPolicy::Keyframe(p) => p.as_mut(),
        }
    }
}

impl Policy for LoadedPolicy {
    fn name(&self) -> &str {
        self.inner().name()
    }

    fn reset(&mut self, env: &Env) -> Result<(), SimError> {
        self.inner_mut().reset(env)
    }

    fn act(&mut self, observation: &Observation) -> Result<Vec<Action>, SimError> {
        self.inner_mut().act(observation)
    }

    fn observe(&mut self, observation: &Observation) {
        self.inner_mut().observe(observation);
    }

    fn counts(&self) -> PolicyCounts {
        self.inner().counts()
    }
}
