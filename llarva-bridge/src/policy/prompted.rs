//! What the two models asked in words share ([`super::LlarvaPolicy`] and
//! [`super::ImageBcPolicy`]): the episode's states for the instruction's history window, the
//! instruction built exactly as `llarva demos` built the training records ([`instruction_at`]),
//! and the answer checked against the environment's action shape.

use std::time::Instant;

use image::RgbImage;
use llarva_model::{ModelError, PromptSpec};
use llarva_prompt::{Instruction, Response};
use llarva_sim::{Action, ControlMode, Env, Observation, PolicyCounts, SimError};

use super::{frame_of, Episode, ModelEpisodeStats, Unusable};
use crate::records::{instruction_at, state_of, RecordOptions};

/// A model asked one instruction per call: its prompt settings and the episode so far.
#[derive(Debug)]
pub(super) struct Prompted {
    spec: PromptSpec,
    /// The states of this episode ([`state_of`]), one per step (`history[t]` at step t).
    history: Vec<Vec<f64>>,
    episode: Episode,
}

impl Prompted {
    /// Asks with the prompt `spec`, before any episode.
    pub(super) fn new(spec: PromptSpec) -> Self {
        Prompted {
            spec,
            history: Vec::new(),
            episode: Episode::default(),
        }
    }

    /// The same prompt settings with a fresh episode state, for another worker.
    pub(super) fn fresh(&self) -> Self {
        Prompted::new(self.spec.clone())
    }

    pub(super) fn spec(&self) -> &PromptSpec {
        &self.spec
    }

    pub(super) fn steps_seen(&self) -> usize {
        self.history.len()
    }

    pub(super) fn stats(&self) -> &ModelEpisodeStats {
        &self.episode.stats
    }

    pub(super) fn counts(&self) -> PolicyCounts {
        self.episode.counts()
    }

    pub(super) fn reset(&mut self, env: &Env) {
        self.history.clear();
        self.episode.reset(env);
    }

    /// Records the state of an observation (the steps inside a chunk too), so that the next
    /// instruction's history holds every step, as the training records did. An observation
    /// already seen does nothing.
    pub(super) fn observe(&mut self, observation: &Observation) {
        let state = state_of(
            observation.control,
            &observation.joint_positions,
            &observation.tcp,
            observation.gripper_open,
        );
        // Steps never observed (a loop that only shows the chunk boundaries) are filled with
        // the nearest later state.
        while self.history.len() < observation.step {
            self.history.push(state.clone());
        }
        if self.history.len() == observation.step {
            self.history.push(state);
        }
    }

    /// [`llarva_sim::Policy::act`] for a model that `ask` calls, in the name of `policy`.
    pub(super) fn act(
        &mut self,
        policy: &str,
        observation: &Observation,
        ask: impl FnOnce(&RgbImage, &Instruction) -> Result<Response, ModelError>,
    ) -> Result<Vec<Action>, SimError> {
        self.observe(observation);
        let predicted = self.predict(observation, ask);
        self.episode.settle(policy, observation, predicted)
    }

    fn options(&self) -> RecordOptions {
        RecordOptions {
            history: self.spec.history,
            steps: self.spec.steps,
            trace: self.spec.trace,
            ..RecordOptions::default()
        }
    }

    fn predict(
        &mut self,
        observation: &Observation,
        ask: impl FnOnce(&RgbImage, &Instruction) -> Result<Response, ModelError>,
    ) -> Result<Vec<Action>, Unusable> {
        let frame = frame_of(observation)?;
        let instruction = instruction_at(
            observation.robot.name(),
            observation.control,
            &observation.description,
            &self.history,
            observation.step,
            &self.options(),
        );
        let started = Instant::now();
        let predicted = ask(&frame.rgb, &instruction);
        self.episode.count_call(started);
        let response = match predicted {
            Ok(response) => response,
            Err(err @ (ModelError::Prompt(_) | ModelError::Generation(_))) => {
                return Err(Unusable::Parse(err.to_string()))
            }
            Err(err) => {
                return Err(Unusable::Fatal(
                    anyhow::Error::new(err)
                        .context("the model could not predict")
                        .into(),
                ))
            }
        };
        tracing::debug!(
            step = observation.step,
            trace_points = response.trace.as_ref().map_or(0, Vec::len),
            actions = response.actions.len(),
            "prediction"
        );
        if self.episode.stats.predictions == 1 {
            self.episode.stats.first_trace = response.trace.clone();
        }
        self.actions_of(
            &response,
            observation.control,
            observation.joint_positions.len(),
        )
    }

    /// The n actions of one answer, checked against the environment's shape.
    fn actions_of(
        &self,
        response: &Response,
        mode: ControlMode,
        dof: usize,
    ) -> Result<Vec<Action>, Unusable> {
        if response.actions.len() != self.spec.steps {
            return Err(Unusable::Parse(format!(
                "{} actions in the answer, {} asked for",
                response.actions.len(),
                self.spec.steps
            )));
        }
        response
            .actions
            .iter()
            .map(|values| {
                Action::from_values(mode, values, dof).map_err(|e| Unusable::Parse(e.to_string()))
            })
            .collect()
    }
}
