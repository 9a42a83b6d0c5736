//! The keyframe network (or an ensemble of them, [`KeyframeEnsemble`]) as a policy, keyframe
//! control only: one keyframe per call, from the frame, its depth, the task's words and the
//! number of keyframes taken so far (and, for the networks that read them, the episode's first
//! frame and the camera's rays), its pixel and height readout lifted to a gripper pose through
//! the episode's camera ([`crate::keyframe::lift`]).

use std::sync::Arc;
use std::time::Instant;

use llarva_keyframe::{KeyframeEnsemble, KeyframeQuery};
use llarva_prompt::Point;
use llarva_sim::{Action, Camera, Env, Frame, Observation, Policy, PolicyCounts, SimError};

use super::{frame_of, Episode, ModelEpisodeStats, Unusable};

/// Keyframe models that answer as one driving the simulated robot.
pub struct KeyframePolicy {
    model: Arc<KeyframeEnsemble>,
    /// The episode's camera (the readout's pixel is lifted through it).
    camera: Option<Camera>,
    /// The episode's first frame, for a model that reads it
    /// ([`llarva_keyframe::KeyframeConfig::first_frame`]).
    first_frame: Option<Arc<Frame>>,
    /// The camera's rays, for a model that reads heights along them
    /// ([`crate::keyframe::ray_depths`]); made on the first prediction after a reset.
    rays: Option<Arc<Vec<f32>>>,
    episode: Episode,
}

impl std::fmt::Debug for KeyframePolicy {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("KeyframePolicy")
            .field("members", &self.model.members().len())
            .field("camera", &self.camera)
            .field("stats", &self.episode.stats)
            .finish_non_exhaustive()
    }
}

impl KeyframePolicy {
    /// The ensemble as a policy (one model is an ensemble of one, which answers exactly as the
    /// model does: `KeyframeEnsemble::from(net)`).
    pub fn new(model: KeyframeEnsemble) -> Self {
        KeyframePolicy {
            model: Arc::new(model),
            camera: None,
            first_frame: None,
            rays: None,
            episode: Episode::default(),
        }
    }

    /// A policy for another worker: the same models (shared, not copied), with a fresh
    /// episode state.
    pub fn duplicate(&self) -> Self {
        KeyframePolicy {
            model: Arc::clone(&self.model),
            camera: None,
            first_frame: None,
            rays: None,
            episode: Episode::default(),
        }
    }

    /// What the current episode did so far.
    pub fn stats(&self) -> &ModelEpisodeStats {
        &self.episode.stats
    }

    fn predict(&mut self, observation: &Observation) -> Result<Vec<Action>, Unusable> {
        let frame = frame_of(observation)?;
        if !observation.control.is_keyframe() {
            return Err(Unusable::Fatal(
                format!(
                    "the keyframe model names keyframes, and the environment runs {} control; pass --control keyframe",
                    observation.control
                )
                .into(),
            ));
        }
        let camera = self.camera.ok_or_else(|| {
            Unusable::Fatal("the keyframe policy was not reset with its environment".into())
        })?;
        if self.model.reads_first_frame() && self.first_frame.is_none() {
            // Asked first after the reset: this is the episode's first frame.
            self.first_frame = Some(Arc::new(frame.clone()));
        }
        if self.model.reads_rays() && self.rays.is_none() {
            self.rays = Some(Arc::new(crate::keyframe::ray_depths(
                &camera,
                self.model.config(),
            )));
        }
        let first = self.first_frame.as_deref();
        let query = KeyframeQuery {
            rgb: &frame.rgb,
            depth_m: Some(&frame.depth_m),
            description: &observation.description,
            keyframe: observation.step,
            first_rgb: first.map(|f| &f.rgb),
            first_depth_m: first.map(|f| f.depth_m.as_slice()),
            ray_depths_m: self.rays.as_deref().map(Vec::as_slice),
        };
        let started = Instant::now();
        let readout = self.model.predict(&query);
        self.episode.count_call(started);
        let readout = readout.map_err(|e| {
            Unusable::Fatal(
                anyhow::Error::new(e)
                    .context("the keyframe model could not predict")
                    .into(),
            )
        })?;
        if self.episode.stats.predictions == 1 {
            self.episode.stats.first_trace = Some(vec![Point {
                x: readout.pixel[0].floor() as i32,
                y: readout.pixel[1].floor() as i32,
            }]);
        }
        let action = crate::keyframe::lift(
            &readout,
            Some(llarva_sim::keyframe_values(&observation.tcp)),
            &camera,
        )
        .map_err(|e| Unusable::Parse(format!("the readout does not lift to a pose: {e}")))?;
        Ok(vec![action])
    }
}

impl Policy for KeyframePolicy {
    fn name(&self) -> &str {
        "model"
    }

    fn reset(&mut self, env: &Env) -> Result<(), SimError> {
        self.episode.reset(env);
        self.camera = Some(*env.camera());
        self.first_frame = None;
        self.rays = None;
        Ok(())
    }

    fn act(&mut self, observation: &Observation) -> Result<Vec<Action>, SimError> {
        let predicted = self.predict(observation);
        self.episode.settle("model", observation, predicted)
    }

    /// Its answers are printed from the readout, never decoded: none of them counts as text.
    fn counts(&self) -> PolicyCounts {
        PolicyCounts {
            decoded: 0,
            ..self.episode.counts()
        }
    }
}
