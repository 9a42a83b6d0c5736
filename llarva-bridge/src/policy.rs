//! A LLARVA model as a [`Policy`]: the adapter between llarva-model and llarva-sim.
//!
//! Each call builds the instruction exactly as `llarva demos` built the training records
//! ([`instruction_at`] with the model's [`PromptSpec`]: h previous states, n actions, the
//! trace on or off), predicts greedily (a model that writes the actions first stops after them,
//! unless the episode pictures need its trace), and returns all n actions of the chunk, which
//! the evaluation loop executes in order before asking again.
//!
//! An answer that does not parse, or parses into the wrong shape (not n actions, or an action of
//! the wrong length or with a non-finite value), does not stop the evaluation: it is counted as
//! a parse failure, logged at warn with the task, scene seed and step, and replaced by one
//! *hold* action: zero velocity or zero delta (absolute joint position control: the measured
//! joints), the gripper kept as it is. Holding is the least surprising thing a robot can do
//! with no command, and it leaves the next step's observation, and so the next question, as
//! close as possible to the one that failed. Any other model error (a tensor error, missing
//! normalization statistics for this robot) would fail at every step, so it ends the
//! evaluation: `act` returns it as [`SimError::Policy`], the model's error its source, and the
//! evaluation returns it with the episode it stopped.
//!
//! [`load_model_policy`] builds the policy from the folders `llarva eval` is given. This module
//! holds no model or physics code: it only composes them.

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

use anyhow::Context;
use image::RgbImage;
use llarva_keyframe::{KeyframeEnsemble, KeyframeNet, KeyframeQuery};
use llarva_model::{GenerationConfig, ImageBc, Llarva, ModelError, ModelFolder, PromptSpec};
use llarva_prompt::{Point, Response};
use llarva_sim::{
    Action, BoxError, Camera, ControlMode, Env, EnvConfig, Observation, Policy, PolicyCounts,
    SimError,
};

use crate::control::phrase;
use crate::records::{instruction_at, state_of, RecordOptions};

/// What one episode of a [`ModelPolicy`] did, for the report and the media.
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

/// What answers: a LLARVA model, or the image-only baseline.
#[derive(Clone)]
enum Predictor {
    Llarva(Box<Llarva>),
    ImageBc(Box<ImageBc>),
    Keyframe(Arc<KeyframeEnsemble>),
}

/// A [`Llarva`] model (or an [`ImageBc`] baseline) driving the simulated robot.
pub struct ModelPolicy {
    model: Predictor,
    spec: PromptSpec,
    generation: GenerationConfig,
    /// The states of this episode ([`state_of`]), one per step (`history[t]` at step t).
    history: Vec<Vec<f64>>,
    scene_seed: u64,
    /// The episode's camera (a keyframe model's pixels are lifted through it).
    camera: Option<Camera>,
    /// The episode's first frame, for a keyframe model that reads it
    /// ([`llarva_keyframe::KeyframeConfig::first_frame`]).
    first_frame: Option<Arc<llarva_sim::Frame>>,
    /// The camera's rays, for a keyframe model that reads heights along them
    /// ([`crate::keyframe::ray_depths`]); made on the first prediction after a reset.
    rays: Option<Arc<Vec<f32>>>,
    stats: ModelEpisodeStats,
}

impl std::fmt::Debug for ModelPolicy {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ModelPolicy")
            .field("spec", &self.spec)
            .field("steps_seen", &self.history.len())
            .field("stats", &self.stats)
            .finish_non_exhaustive()
    }
}

/// Why an answer was not usable.
#[derive(Debug)]
enum Unusable {
    /// Counted as a parse failure; the episode goes on with a hold action.
    Parse(String),
    /// Ends the evaluation.
    Fatal(BoxError),
}

impl ModelPolicy {
    /// A policy from a loaded model and the prompt it was trained with.
    pub fn new(model: Llarva, spec: PromptSpec) -> Self {
        ModelPolicy::with(Predictor::Llarva(Box::new(model)), spec)
    }

    /// The image-only behaviour-cloning baseline as a policy: one action per call from the
    /// frame and the current joint state.
    pub fn image_bc(model: ImageBc) -> Self {
        let spec = PromptSpec {
            history: 1,
            steps: 1,
            trace: false,
            ..PromptSpec::default()
        };
        ModelPolicy::with(Predictor::ImageBc(Box::new(model)), spec)
    }

    /// The keyframe model as a policy (keyframe control only): one keyframe per call, from
    /// the frame, its depth, the task's words and the number of keyframes taken so far.
    pub fn keyframe(model: KeyframeNet) -> Self {
        // One model is an ensemble of one, which answers exactly as the model does.
        ModelPolicy::keyframe_ensemble(KeyframeEnsemble::from(model))
    }

    /// Keyframe models that answer as one ([`KeyframeEnsemble`]) as a policy, as
    /// [`ModelPolicy::keyframe`].
    pub fn keyframe_ensemble(model: KeyframeEnsemble) -> Self {
        let spec = PromptSpec {
            history: 1,
            steps: 1,
            trace: true,
            ..PromptSpec::default()
        };
        ModelPolicy::with(Predictor::Keyframe(Arc::new(model)), spec)
    }

    fn with(model: Predictor, spec: PromptSpec) -> Self {
        ModelPolicy {
            model,
            spec,
            // A model that writes the actions first need not write the trace to act; a
            // trace-first answer is unaffected.
            generation: GenerationConfig {
                stop_after_actions: true,
                ..GenerationConfig::default()
            },
            history: Vec::new(),
            scene_seed: 0,
            camera: None,
            first_frame: None,
            rays: None,
            stats: ModelEpisodeStats::default(),
        }
    }

    /// A policy for another worker: the same model (weights shared, not copied), prompt and
    /// generation settings, with a fresh episode state.
    pub fn duplicate(&self) -> Self {
        let mut policy = ModelPolicy::with(self.model.clone(), self.spec.clone());
        policy.generation = self.generation;
        policy
    }

    /// Whether answers are written to the end, trace included, even by a model that writes
    /// the actions first (the episode pictures draw the predicted trace). Off by default.
    pub fn keep_traces(&mut self, keep: bool) {
        self.generation.stop_after_actions = !keep;
    }

    /// What the current episode did so far.
    pub fn stats(&self) -> &ModelEpisodeStats {
        &self.stats
    }

    fn options(&self) -> RecordOptions {
        RecordOptions {
            history: self.spec.history,
            steps: self.spec.steps,
            trace: self.spec.trace,
            ..RecordOptions::default()
        }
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

    fn predict(&mut self, observation: &Observation) -> Result<Vec<Action>, Unusable> {
        let frame = observation.frame.as_ref().ok_or_else(|| {
            Unusable::Fatal(
                "the model policy needs camera frames, but the environment renders none".into(),
            )
        })?;
        let image: &RgbImage = &frame.rgb;
        if let Predictor::Keyframe(model) = &self.model {
            let model = Arc::clone(model);
            return self.predict_keyframe(&model, observation, frame);
        }
        let instruction = instruction_at(
            observation.robot.name(),
            observation.control,
            &observation.description,
            &self.history,
            observation.step,
            &self.options(),
        );
        let started = Instant::now();
        let predicted = match &self.model {
            Predictor::Llarva(model) => model.predict_with(image, &instruction, &self.generation),
            Predictor::ImageBc(model) => model.predict(image, &instruction),
            Predictor::Keyframe(_) => unreachable!("answered above"),
        };
        self.stats
            .call_ms
            .push(1e3 * started.elapsed().as_secs_f64());
        self.stats.predictions += 1;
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
        if self.stats.predictions == 1 {
            self.stats.first_trace = response.trace.clone();
        }
        self.actions_of(
            &response,
            observation.control,
            observation.joint_positions.len(),
        )
    }
}

impl ModelPolicy {
    fn predict_keyframe(
        &mut self,
        model: &KeyframeEnsemble,
        observation: &Observation,
        frame: &llarva_sim::Frame,
    ) -> Result<Vec<Action>, Unusable> {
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
        if model.reads_first_frame() && self.first_frame.is_none() {
            // Asked first after the reset: this is the episode's first frame.
            self.first_frame = Some(Arc::new(frame.clone()));
        }
        let first = self.first_frame.clone();
        if model.reads_rays() && self.rays.is_none() {
            self.rays = Some(Arc::new(crate::keyframe::ray_depths(
                &camera,
                model.config(),
            )));
        }
        let rays = self.rays.clone();
        let query = KeyframeQuery {
            rgb: &frame.rgb,
            depth_m: Some(&frame.depth_m),
            description: &observation.description,
            keyframe: observation.step,
            first_rgb: first.as_deref().map(|f| &f.rgb),
            first_depth_m: first.as_deref().map(|f| f.depth_m.as_slice()),
            ray_depths_m: rays.as_deref().map(Vec::as_slice),
        };
        let started = Instant::now();
        let readout = model.predict(&query);
        self.stats
            .call_ms
            .push(1e3 * started.elapsed().as_secs_f64());
        self.stats.predictions += 1;
        let readout = readout.map_err(|e| {
            Unusable::Fatal(
                anyhow::Error::new(e)
                    .context("the keyframe model could not predict")
                    .into(),
            )
        })?;
        if self.stats.predictions == 1 {
            self.stats.first_trace = Some(vec![Point {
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

impl Policy for ModelPolicy {
    fn name(&self) -> &str {
        match self.model {
            Predictor::Llarva(_) => "model",
            Predictor::ImageBc(_) => "image-bc",
            Predictor::Keyframe(_) => "model",
        }
    }

    fn reset(&mut self, env: &Env) -> Result<(), SimError> {
        self.history.clear();
        self.stats = ModelEpisodeStats::default();
        self.scene_seed = env.scene().map_or(0, |s| s.seed);
        self.camera = Some(*env.camera());
        self.first_frame = None;
        self.rays = None;
        Ok(())
    }

    fn act(&mut self, observation: &Observation) -> Result<Vec<Action>, SimError> {
        self.observe(observation);
        match self.predict(observation) {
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
                policy: self.name().to_owned(),
                source,
            }),
        }
    }

    /// Records the state of an observation the policy was not asked to act on (the steps
    /// inside a chunk), so that the next instruction's history holds every step, as the
    /// training records did. Calling it for an observation already seen does nothing.
    fn observe(&mut self, observation: &Observation) {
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

    fn counts(&self) -> PolicyCounts {
        PolicyCounts {
            predictions: self.stats.predictions,
            parse_failures: self.stats.parse_failures,
        }
    }
}

/// Loads the model for `llarva eval --policy model|image-bc` (`model` and `adapter` as given
/// with `--model` and `--adapter`) and the prompt spec found for them, and warns once when the
/// evaluation's robot or control mode is not among the ones the model was trained on. Returns
/// the policy, the model folder and the adapter folder.
pub fn load_model_policy(
    image_bc: bool,
    model: Option<&Path>,
    adapter: Option<&Path>,
    keep_traces: bool,
    config: &EnvConfig,
) -> anyhow::Result<(ModelPolicy, PathBuf, Option<PathBuf>)> {
    if image_bc {
        let Some(dir) = model else {
            anyhow::bail!("--policy image-bc needs --model DIR (a folder from `llarva image-bc`)");
        };
        if adapter.is_some() {
            anyhow::bail!("--adapter is read only with --policy model");
        }
        let model = llarva_model::ImageBc::load(dir, false)
            .with_context(|| format!("cannot load the image-BC model in {}", dir.display()))?;
        if model.config().action_dim == 0 {
            anyhow::bail!(
                "{} regresses no action (it was trained with --trace-only): it cannot act",
                dir.display()
            );
        }
        return Ok((ModelPolicy::image_bc(model), dir.to_path_buf(), None));
    }
    if let Some((policy, model_dir, adapter)) = open_keyframe(model, adapter, config)? {
        return Ok((policy, model_dir, adapter));
    }
    let ModelFolder {
        model,
        dir: model_dir,
        adapter,
        spec,
    } = crate::models::open(model, adapter)?;
    if spec.steps == 0 {
        anyhow::bail!(
            "the prompt spec of {} asks for n = 0 actions per answer; it must be at least 1",
            adapter.as_deref().unwrap_or(&model_dir).display()
        );
    }
    let control = phrase(config.control).to_string();
    if !spec.controls.is_empty() && !spec.controls.contains_key(&control) {
        let known: Vec<&str> = spec.controls.keys().map(String::as_str).collect();
        tracing::warn!(
            "the model was trained on {} control, not {control:?}: expect poor actions",
            known.join(", ")
        );
    }
    let robot = config.robot.name();
    if !spec.robots.is_empty() && !spec.robots.contains_key(robot) {
        let known: Vec<&str> = spec.robots.keys().map(String::as_str).collect();
        tracing::warn!(
            "the model was trained on the {} robot(s), not the {robot}: expect poor actions",
            known.join(", ")
        );
    }
    tracing::info!(
        history = spec.history,
        steps = spec.steps,
        trace = spec.trace,
        adapter = ?adapter,
        "model loaded from {}",
        model_dir.display()
    );
    let mut policy = ModelPolicy::new(model, spec);
    policy.keep_traces(keep_traces);
    Ok((policy, model_dir, adapter))
}

/// The keyframe model `--model` (a keyframe folder itself) or its adapter names, if either
/// does. Keyframe control only: any other control mode is an error that says so.
fn open_keyframe(
    model: Option<&Path>,
    adapter: Option<&Path>,
    config: &EnvConfig,
) -> anyhow::Result<Option<(ModelPolicy, PathBuf, Option<PathBuf>)>> {
    let Some(dir) = crate::models::keyframe_folder(model, adapter)? else {
        return Ok(None);
    };
    let model_dir = crate::models::resolve(model)?;
    let adapter_dir = (dir != model_dir).then(|| dir.clone());
    if !config.control.is_keyframe() {
        anyhow::bail!(
            "{} is a keyframe model: it drives keyframe control, not {} (pass --control keyframe, or --adapter rlbench for the per-step model)",
            dir.display(),
            config.control
        );
    }
    let net = KeyframeEnsemble::load(&dir, &candle_core::Device::Cpu)
        .with_context(|| format!("cannot load the keyframe model in {}", dir.display()))?;
    tracing::info!(
        "keyframe model loaded from {} ({} member(s))",
        dir.display(),
        net.members().len()
    );
    Ok(Some((
        ModelPolicy::keyframe_ensemble(net),
        model_dir,
        adapter_dir,
    )))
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
}
