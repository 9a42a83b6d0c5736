//! One camera frame and one instruction in, the answer out: [`Predictor`], whatever kind of
//! model the folder holds. `llarva predict` and the Python package's `Model.predict` ask
//! through it, so that both read a folder, and refuse a question, the same way.
//!
//! ```no_run
//! use std::path::Path;
//!
//! use llarva_bridge::predict::{Predictor, Question};
//!
//! // Run from a checkout's root: the shipped default with its default adapter.
//! let predictor = Predictor::open(Path::new("models/llarva-tiny"), None)?;
//! let image = llarva_model::read_rgb(Path::new("samples/open_drawer.png"))?;
//! let depth = llarva_sim::read_depth_png(
//!     Path::new("samples/open_drawer_depth.png"),
//!     image.width(),
//!     image.height(),
//! )?;
//! let question = Question {
//!     depth_m: Some(&depth),
//!     ..Question::new(&image, "open the top drawer")
//! };
//! let answer = predictor.predict(&question)?;
//! println!("{} actions, trace {:?}", answer.actions.len(), answer.trace);
//! # Ok::<(), anyhow::Error>(())
//! ```

use std::path::Path;

use anyhow::Context;
use image::RgbImage;
use llarva_keyframe::KeyframeEnsemble;
use llarva_model::ModelFolder;
use llarva_prompt::{ControlPhrase, Instruction, Response};

use crate::keyframe::{pose_of_history, KeyframeQuestion};
use crate::models::check_history;
use crate::{ModelKind, ModelSource, PolicyChoice};

/// What a [`Predictor`] is asked: the frame, the task, and what the instruction says besides
/// (each optional part as the model was trained when left out).
#[derive(Debug, Clone)]
pub struct Question<'a> {
    /// The camera frame, any size (the LLaVA-style model resizes it; a keyframe model reads
    /// the size it was trained on).
    pub image: &'a RgbImage,
    /// The task in words, e.g. "open the top drawer".
    pub task: &'a str,
    /// The robot's name, as the instruction writes it.
    pub robot: &'a str,
    /// The control mode, as the instruction writes it; `None`: the one the model was trained
    /// for, when it names one, else "joint velocity".
    pub control: Option<&'a str>,
    /// The previous states, oldest first; `None`: `h` states of 7 zeros (the start of an
    /// episode), `h` as the model was trained.
    pub history: Option<Vec<Vec<f64>>>,
    /// How many actions to predict (n); `None`: as the model was trained.
    pub steps: Option<usize>,
    /// Whether to ask for the visual trace.
    pub trace: bool,
    /// The frame's depth, metres, row-major (`f32::INFINITY` where nothing is hit), for a
    /// keyframe model that reads depth ([`Predictor::reads_depth`]).
    pub depth_m: Option<&'a [f32]>,
    /// With a keyframe model: keyframes the episode has taken so far.
    pub keyframe: usize,
    /// With a keyframe model that reads the episode's first frame: that frame and its depth;
    /// `None`: the frame itself, as at the first keyframe.
    pub first: Option<(&'a RgbImage, Option<&'a [f32]>)>,
}

impl<'a> Question<'a> {
    /// The question a Franka asks at the start of an episode: `task` on `image`, with the
    /// trace, everything else as the model was trained.
    pub fn new(image: &'a RgbImage, task: &'a str) -> Self {
        Question {
            image,
            task,
            robot: "Franka",
            control: None,
            history: None,
            steps: None,
            trace: true,
            depth_m: None,
            keyframe: 0,
            first: None,
        }
    }
}

/// The model a folder holds, loaded for prediction.
enum Loaded {
    Keyframe(Box<KeyframeEnsemble>),
    Llarva(Box<ModelFolder>),
}

/// A model folder opened for [`Predictor::predict`]: the LLaVA-style model with its adapter,
/// or the keyframe model the folder (or its adapter) holds.
pub struct Predictor {
    source: ModelSource,
    loaded: Loaded,
}

impl std::fmt::Debug for Predictor {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Predictor")
            .field("source", &self.source)
            .finish_non_exhaustive()
    }
}

impl Predictor {
    /// Opens the model folder `model` with the adapter `adapter` names (a folder, the name of
    /// one under the model's `adapters/`, `none`, or by default the one its `default_adapter`
    /// file names), as [`ModelSource::resolve`] reads it.
    ///
    /// # Errors
    /// As [`ModelSource::resolve`]; weights that do not load, naming the folder.
    pub fn open(model: &Path, adapter: Option<&Path>) -> anyhow::Result<Self> {
        let source = ModelSource::resolve(PolicyChoice::Model, Some(model), adapter)?;
        let loaded = match source.kind {
            ModelKind::KeyframeEnsemble => {
                let dir = source.weights_dir();
                let net =
                    KeyframeEnsemble::load(dir, &candle_core::Device::Cpu).with_context(|| {
                        format!("cannot load the keyframe model in {}", dir.display())
                    })?;
                Loaded::Keyframe(Box::new(net))
            }
            _ => Loaded::Llarva(Box::new(crate::models::open(Some(model), adapter)?)),
        };
        Ok(Predictor { source, loaded })
    }

    /// The folder read, its adapter and what kind of model it holds.
    pub fn source(&self) -> &ModelSource {
        &self.source
    }

    /// Whether the model reads the frame's depth ([`Question::depth_m`]).
    pub fn reads_depth(&self) -> bool {
        matches!(&self.loaded, Loaded::Keyframe(net) if net.reads_depth())
    }

    /// Whether the model reads the episode's first frame ([`Question::first`]).
    pub fn reads_first_frame(&self) -> bool {
        matches!(&self.loaded, Loaded::Keyframe(net) if net.reads_first_frame())
    }

    /// How many previous states the model was trained on, where its folder records it.
    pub fn trained_history(&self) -> Option<usize> {
        match &self.loaded {
            Loaded::Llarva(folder) => folder.trained_history(),
            Loaded::Keyframe(_) => None,
        }
    }

    /// The answer to `question`: the trace (where asked) and the next actions. A keyframe model
    /// writes one action, the next keyframe lifted through the simulator's default camera, and
    /// a trace of its one pixel ([`crate::keyframe::answer`]); the LLaVA-style model writes
    /// the answer by constrained decoding, its keyframes placed at the points it wrote where it
    /// was trained so.
    ///
    /// # Errors
    /// A depth or first frame the model needs and was not given; `steps` of 0; a history of
    /// another length than the model was trained on, or with a value out of range
    /// ([`check_history`]); a prediction that fails.
    pub fn predict(&self, question: &Question<'_>) -> anyhow::Result<Response> {
        let camera = llarva_sim::EnvConfig::default().camera.camera()?;
        let folder = match &self.loaded {
            Loaded::Keyframe(net) => return self.ask_keyframe(net, question, &camera),
            Loaded::Llarva(folder) => folder,
        };
        let spec = &folder.spec;
        let steps = question.steps.unwrap_or(spec.steps);
        if steps == 0 {
            anyhow::bail!("the number of actions to predict (steps) must be at least 1");
        }
        let history = match &question.history {
            Some(states) => {
                check_history(states, folder.trained_history(), "the history")?;
                states.clone()
            }
            None => vec![vec![0.0; 7]; spec.history],
        };
        let instruction = Instruction {
            robot: question.robot.to_string(),
            control: match (question.control, self.source.trained_control()) {
                (Some(text), _) => ControlPhrase::from_text(text),
                (None, Some(mode)) => crate::control::phrase(mode),
                (None, None) => ControlPhrase::JointVelocity,
            },
            task: question.task.to_string(),
            history,
            horizon: Some(steps),
            ask_trace: question.trace,
        };
        instruction
            .check()
            .context("the previous states (--history, or history=) are malformed")?;
        let model = folder.model_for(&instruction.task);
        let response = model
            .predict(question.image, &instruction)
            .context("prediction failed")?;
        match model.actions_sit_at_points(&instruction) {
            true => {
                crate::keyframe::answer_at_points(&response, &camera, question.image.dimensions())
            }
            false => Ok(response),
        }
    }

    /// [`Predictor::predict`] with a keyframe model.
    fn ask_keyframe(
        &self,
        net: &KeyframeEnsemble,
        question: &Question<'_>,
        camera: &llarva_sim::Camera,
    ) -> anyhow::Result<Response> {
        let dir = self.source.weights_dir().display();
        if net.reads_depth() && question.depth_m.is_none() {
            anyhow::bail!(
                "{dir} is a keyframe model, which reads the frame's depth too: pass --depth FILE (a 16-bit PNG in millimetres, as samples/open_drawer_depth.png), or --adapter rlbench for the per-step model"
            );
        }
        if let Some((_, None)) = question.first {
            if net.reads_first_frame() && net.reads_depth() {
                anyhow::bail!(
                    "{dir} reads the first frame's depth too: pass --first-depth FILE with --first-image"
                );
            }
        }
        if let Some(states) = &question.history {
            check_history(states, None, "the history")?;
        }
        let asked = KeyframeQuestion {
            rgb: question.image,
            depth_m: question.depth_m,
            task: question.task,
            keyframe: question.keyframe,
            first: question.first,
            now: question.history.as_deref().and_then(pose_of_history),
        };
        let answer = crate::keyframe::answer(net, &asked, camera)?;
        Ok(answer.response(question.trace))
    }
}
