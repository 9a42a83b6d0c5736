//! The native half of the `llarva` Python package (`python/llarva/`): a model folder's
//! predictions (`Model`), the prompt grammar (`parse_instruction` and the rest), the
//! simulator with its scripted expert (`Sim`) and LeRobot datasets (`LeRobotDataset`).
//!
//! Images cross as bytes with their shape (the Python half makes numpy arrays of them), and
//! instructions and answers as JSON text (it makes dicts of them), so that this module depends
//! on no numpy binding. Every error is a Python `ValueError` whose message is the Rust error's
//! chain, as the `llarva` binary prints it. The GIL is released while a model predicts, while
//! the simulator steps and while a dataset is read.

use std::path::PathBuf;

use image::RgbImage;
use llarva_bridge::predict::{Predictor, Question};
use llarva_prompt::{Format, Instruction, Response};
use llarva_sim::{Action, ControlMode, Env, EnvConfig, ExpertPolicy, Observation, Policy};
use pyo3::exceptions::PyValueError;
use pyo3::prelude::*;
use pyo3::types::{PyBytes, PyDict};

/// A Rust error as a Python `ValueError` with the whole chain of causes.
fn py_err(err: impl Into<anyhow::Error>) -> PyErr {
    PyValueError::new_err(format!("{:#}", err.into()))
}

/// An RGB image from `height * width * 3` bytes, row-major.
fn rgb_from(bytes: &[u8], height: u32, width: u32) -> PyResult<RgbImage> {
    let expected = height as usize * width as usize * 3;
    if bytes.len() != expected || height == 0 || width == 0 {
        return Err(PyValueError::new_err(format!(
            "the image has {} bytes, not {height} x {width} x 3 = {expected} (an RGB uint8 array of shape (H, W, 3))",
            bytes.len()
        )));
    }
    RgbImage::from_raw(width, height, bytes.to_vec())
        .ok_or_else(|| PyValueError::new_err("the image bytes do not fill the image"))
}

/// Floats from native-endian `f32` bytes, `count` of them.
fn floats_from(bytes: &[u8], count: usize, what: &str) -> PyResult<Vec<f32>> {
    if bytes.len() != count * 4 {
        return Err(PyValueError::new_err(format!(
            "{what} has {} bytes, not the {count} float32 values of the image's size",
            bytes.len()
        )));
    }
    Ok(bytes
        .chunks_exact(4)
        .map(|c| f32::from_ne_bytes([c[0], c[1], c[2], c[3]]))
        .collect())
}

/// An answer as the Python half reads it: its text, its actions and its trace points.
type Answer = (String, Vec<Vec<f64>>, Option<Vec<(i32, i32)>>);

/// A model folder opened for prediction: the LLaVA-style model with its adapter, or the
/// keyframe model the folder (or its adapter) holds.
#[pyclass(frozen, module = "llarva._native")]
struct Model {
    predictor: Predictor,
}

#[pymethods]
impl Model {
    /// Opens a model folder with an adapter (a folder, a name under `adapters/`, "none", or
    /// by default the folder's `default_adapter`).
    #[staticmethod]
    #[pyo3(signature = (path, adapter = None))]
    fn open(py: Python<'_>, path: PathBuf, adapter: Option<PathBuf>) -> PyResult<Model> {
        let predictor = py
            .detach(|| Predictor::open(&path, adapter.as_deref()))
            .map_err(py_err)?;
        Ok(Model { predictor })
    }

    /// What kind of model the folder holds: "llarva" or "keyframe".
    #[getter]
    fn kind(&self) -> &'static str {
        match self.predictor.source().kind {
            llarva_bridge::ModelKind::KeyframeEnsemble => "keyframe",
            llarva_bridge::ModelKind::ImageBc => "image-bc",
            llarva_bridge::ModelKind::Llarva { .. } => "llarva",
        }
    }

    /// Whether the model reads the frame's depth.
    #[getter]
    fn reads_depth(&self) -> bool {
        self.predictor.reads_depth()
    }

    /// The answer for one frame: `(text, actions, trace)`, the trace a list of `(x, y)` or
    /// `None`. `history` is a list of states; `depth` float32 bytes in metres.
    #[pyo3(signature = (image, height, width, task, robot, control, history, steps, trace, depth, keyframe))]
    #[allow(clippy::too_many_arguments)]
    fn predict(
        &self,
        py: Python<'_>,
        image: &[u8],
        height: u32,
        width: u32,
        task: &str,
        robot: &str,
        control: Option<&str>,
        history: Option<Vec<Vec<f64>>>,
        steps: Option<usize>,
        trace: bool,
        depth: Option<&[u8]>,
        keyframe: usize,
    ) -> PyResult<Answer> {
        let image = rgb_from(image, height, width)?;
        let depth = depth
            .map(|d| floats_from(d, height as usize * width as usize, "depth"))
            .transpose()?;
        let question = Question {
            robot,
            control,
            history,
            steps,
            trace,
            depth_m: depth.as_deref(),
            keyframe,
            ..Question::new(&image, task)
        };
        let predictor = &self.predictor;
        let response = py.detach(|| predictor.predict(&question)).map_err(py_err)?;
        let text = response.to_text(&Format::default());
        let points = response
            .trace
            .map(|t| t.iter().map(|p| (p.x, p.y)).collect());
        Ok((text, response.actions, points))
    }
}

/// Parses an instruction's text; returns it as JSON.
#[pyfunction]
fn parse_instruction(text: &str) -> PyResult<String> {
    let parsed = Instruction::parse(text).map_err(py_err)?;
    serde_json::to_string(&parsed).map_err(py_err)
}

/// Writes an instruction (as JSON) as text.
#[pyfunction]
fn format_instruction(json: &str) -> PyResult<String> {
    let instruction: Instruction = serde_json::from_str(json).map_err(py_err)?;
    instruction.check().map_err(py_err)?;
    Ok(instruction.to_text(&Format::default()))
}

/// Parses an answer's text; returns it as JSON.
#[pyfunction]
fn parse_response(text: &str) -> PyResult<String> {
    let parsed = Response::parse(text).map_err(py_err)?;
    serde_json::to_string(&parsed).map_err(py_err)
}

/// Writes an answer (as JSON) as text.
#[pyfunction]
fn format_response(json: &str) -> PyResult<String> {
    let response: Response = serde_json::from_str(json).map_err(py_err)?;
    Ok(response.to_text(&Format::default()))
}

/// The simulator on one task, with the scripted expert planning beside it.
#[pyclass(module = "llarva._native")]
struct Sim {
    env: Env,
    task: llarva_sim::Task,
    expert: ExpertPolicy,
    /// The expert's next action for the last observation.
    expert_next: Option<Action>,
    last: Option<Observation>,
}

/// An observation as the Python half reads it.
fn observation_dict<'py>(
    py: Python<'py>,
    observation: &Observation,
) -> PyResult<Bound<'py, PyDict>> {
    let dict = PyDict::new(py);
    if let Some(frame) = &observation.frame {
        let (width, height) = frame.rgb.dimensions();
        dict.set_item("image", PyBytes::new(py, frame.rgb.as_raw()))?;
        dict.set_item("height", height)?;
        dict.set_item("width", width)?;
        let depth: Vec<u8> = frame.depth_m.iter().flat_map(|d| d.to_ne_bytes()).collect();
        dict.set_item("depth", PyBytes::new(py, &depth))?;
    }
    let state = llarva_bridge::records::state_of(
        observation.control,
        &observation.joint_positions,
        &observation.tcp,
        observation.gripper_open,
    );
    dict.set_item("state", state)?;
    dict.set_item("joint_positions", observation.joint_positions.clone())?;
    dict.set_item("gripper_open", observation.gripper_open)?;
    dict.set_item("step", observation.step)?;
    dict.set_item("description", observation.description.clone())?;
    Ok(dict)
}

impl Sim {
    /// Asks the expert for its next action on the last observation; `None` where it has none
    /// (an episode that is over, a state it cannot plan from), which the step itself is not.
    fn plan_expert(&mut self) {
        self.expert_next = self
            .last
            .as_ref()
            .and_then(|obs| self.expert.act(obs).ok())
            .and_then(|chunk| chunk.into_iter().next());
    }
}

#[pymethods]
impl Sim {
    /// A simulator: task, robot and control mode by name; `render` false for physics only.
    #[new]
    #[pyo3(signature = (task, robot, control, render))]
    fn new(task: &str, robot: &str, control: &str, render: bool) -> PyResult<Sim> {
        let config = EnvConfig {
            robot: robot.parse().map_err(py_err)?,
            control: control.parse().map_err(py_err)?,
            render_images: render,
            ..EnvConfig::default()
        };
        Ok(Sim {
            env: Env::new(config).map_err(py_err)?,
            task: task.parse().map_err(py_err)?,
            expert: ExpertPolicy::new().with_feedback(),
            expert_next: None,
            last: None,
        })
    }

    /// Values per action, the gripper last.
    #[getter]
    fn action_len(&self) -> usize {
        let config = self.env.config();
        config.control.action_len(config.robot.robot().dof())
    }

    /// The action space's `(low, high)`, the gripper last (0 closed, 1 open): the joint
    /// speed or position limits in the joint modes (a delta per 20 Hz tick), 5 cm and 0.2 rad
    /// per tick in delta end-effector control, and in keyframe control a box around the
    /// workspace (metres, world frame) with rotations within ±pi.
    #[getter]
    fn action_bounds(&self) -> (Vec<f64>, Vec<f64>) {
        let config = self.env.config();
        let joints = config.robot.robot().joints;
        let (mut low, mut high): (Vec<f64>, Vec<f64>) = match config.control {
            ControlMode::JointVelocity => joints
                .iter()
                .map(|j| (-j.max_speed_rad_s, j.max_speed_rad_s))
                .unzip(),
            ControlMode::DeltaJointPosition => joints
                .iter()
                .map(|j| (-j.max_speed_rad_s / 20.0, j.max_speed_rad_s / 20.0))
                .unzip(),
            ControlMode::JointPosition => joints.iter().map(|j| (j.lower_rad, j.upper_rad)).unzip(),
            ControlMode::DeltaEndEffector => (
                vec![-0.05, -0.05, -0.05, -0.2, -0.2, -0.2],
                vec![0.05, 0.05, 0.05, 0.2, 0.2, 0.2],
            ),
            ControlMode::EndEffectorKeyframe => {
                let pi = std::f64::consts::PI;
                (
                    vec![-0.2, -0.6, 0.75, -pi, -pi, -pi],
                    vec![0.8, 0.6, 1.5, pi, pi, pi],
                )
            }
        };
        low.push(0.0);
        high.push(1.0);
        (low, high)
    }

    /// The control mode's name, as the instruction writes it.
    #[getter]
    fn control(&self) -> &'static str {
        self.env.config().control.name()
    }

    /// Whether an action is a whole keyframe.
    #[getter]
    fn is_keyframe(&self) -> bool {
        self.env.config().control.is_keyframe()
    }

    /// The episode's limit on actions.
    #[getter]
    fn action_limit(&self) -> Option<usize> {
        self.env.action_limit()
    }

    /// Starts an episode on the scene of `seed`; returns the observation.
    fn reset<'py>(&mut self, py: Python<'py>, seed: u64) -> PyResult<Bound<'py, PyDict>> {
        let task = self.task;
        let env = &mut self.env;
        let observation = py.detach(|| env.reset(task, seed)).map_err(py_err)?;
        self.expert.reset(&self.env).map_err(py_err)?;
        let dict = observation_dict(py, &observation)?;
        self.last = Some(observation);
        self.plan_expert();
        Ok(dict)
    }

    /// Applies one action (the values, the gripper last); returns `(observation, success,
    /// done)`.
    fn step<'py>(
        &mut self,
        py: Python<'py>,
        values: Vec<f64>,
    ) -> PyResult<(Bound<'py, PyDict>, bool, bool)> {
        let config = self.env.config();
        let dof = config.robot.robot().dof();
        let action = Action::from_values(config.control, &values, dof).map_err(py_err)?;
        let env = &mut self.env;
        let outcome = py.detach(|| env.step(&action)).map_err(py_err)?;
        self.expert.observe(&outcome.observation);
        let dict = observation_dict(py, &outcome.observation)?;
        self.last = Some(outcome.observation);
        self.plan_expert();
        Ok((dict, outcome.success, outcome.done))
    }

    /// The expert's next action for the last observation (values, the gripper last).
    fn expert_action(&self) -> Option<Vec<f64>> {
        self.expert_next.as_ref().map(Action::to_values)
    }

    /// The camera frame of the last observation as `(bytes, height, width)`.
    fn render<'py>(&self, py: Python<'py>) -> Option<(Bound<'py, PyBytes>, u32, u32)> {
        let frame = self.last.as_ref()?.frame.as_ref()?;
        let (width, height) = frame.rgb.dimensions();
        Some((PyBytes::new(py, frame.rgb.as_raw()), height, width))
    }
}

/// A LeRobot dataset folder (v3.0 or v2.1, image mode).
#[pyclass(frozen, module = "llarva._native")]
struct LeRobotDataset {
    dataset: llarva_lerobot::Dataset,
}

#[pymethods]
impl LeRobotDataset {
    /// Opens the dataset in `path`.
    #[new]
    fn new(py: Python<'_>, path: PathBuf) -> PyResult<LeRobotDataset> {
        let dataset = py
            .detach(|| llarva_lerobot::Dataset::open(&path))
            .map_err(py_err)?;
        Ok(LeRobotDataset { dataset })
    }

    /// The codebase version, e.g. "v3.0".
    #[getter]
    fn version(&self) -> String {
        format!("{:?}", self.dataset.version())
    }

    /// The frame rate.
    #[getter]
    fn fps(&self) -> f64 {
        self.dataset.info().fps
    }

    /// The image features.
    #[getter]
    fn cameras(&self) -> Vec<String> {
        self.dataset
            .cameras()
            .into_iter()
            .map(String::from)
            .collect()
    }

    /// The episodes as `(index, task, length)`.
    #[getter]
    fn episodes(&self) -> Vec<(usize, String, usize)> {
        self.dataset
            .episodes()
            .iter()
            .map(|e| (e.index, e.task().to_string(), e.length))
            .collect()
    }

    /// One episode's frames: `(images, height, width, states, actions, timestamps)`, the
    /// images concatenated as bytes.
    #[allow(clippy::type_complexity)]
    #[pyo3(signature = (index, camera = None))]
    fn read_episode<'py>(
        &self,
        py: Python<'py>,
        index: usize,
        camera: Option<&str>,
    ) -> PyResult<(
        Bound<'py, PyBytes>,
        u32,
        u32,
        Vec<Vec<f64>>,
        Vec<Vec<f64>>,
        Vec<f64>,
    )> {
        let dataset = &self.dataset;
        let read = py.detach(|| -> anyhow::Result<_> {
            let camera = dataset.camera(camera)?.to_string();
            let frames = dataset.read_episode(index, Some(&camera))?;
            let mut bytes = Vec::new();
            let (mut height, mut width) = (0, 0);
            for (i, frame) in frames.iter().enumerate() {
                let Some(image) = &frame.image else {
                    anyhow::bail!("frame {i} of episode {index} has no image of {camera}");
                };
                let rgb = image
                    .decode_rgb(llarva_lerobot::Limits::default().image_side)
                    .map_err(|e| anyhow::anyhow!("frame {i} of episode {index}: {e}"))?;
                if i > 0 && rgb.dimensions() != (width, height) {
                    anyhow::bail!("frame {i} of episode {index} has another size than frame 0");
                }
                (width, height) = rgb.dimensions();
                bytes.extend_from_slice(rgb.as_raw());
            }
            Ok((bytes, height, width, frames))
        });
        let (bytes, height, width, frames) = read.map_err(py_err)?;
        let states = frames.iter().map(|f| f.state.clone()).collect();
        let actions = frames.iter().map(|f| f.action.clone()).collect();
        let times = frames.iter().map(|f| f.timestamp_s).collect();
        Ok((
            PyBytes::new(py, &bytes),
            height,
            width,
            states,
            actions,
            times,
        ))
    }
}

/// Reads an image file (PNG or JPEG, any bit depth) as RGB: `(bytes, height, width)`.
#[pyfunction]
fn read_image(py: Python<'_>, path: PathBuf) -> PyResult<(Bound<'_, PyBytes>, u32, u32)> {
    let image = py
        .detach(|| llarva_model::read_rgb(&path))
        .map_err(py_err)?;
    let (width, height) = image.dimensions();
    Ok((PyBytes::new(py, image.as_raw()), height, width))
}

/// Reads a depth PNG (16-bit grey, millimetres) of `height x width` as float32 metres bytes.
#[pyfunction]
fn read_depth(
    py: Python<'_>,
    path: PathBuf,
    height: u32,
    width: u32,
) -> PyResult<Bound<'_, PyBytes>> {
    let depth = py
        .detach(|| llarva_sim::read_depth_png(&path, width, height))
        .map_err(py_err)?;
    let bytes: Vec<u8> = depth.iter().flat_map(|d| d.to_ne_bytes()).collect();
    Ok(PyBytes::new(py, &bytes))
}

/// The `llarva._native` module.
#[pymodule]
fn _native(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<Model>()?;
    m.add_class::<Sim>()?;
    m.add_class::<LeRobotDataset>()?;
    m.add_function(wrap_pyfunction!(parse_instruction, m)?)?;
    m.add_function(wrap_pyfunction!(format_instruction, m)?)?;
    m.add_function(wrap_pyfunction!(parse_response, m)?)?;
    m.add_function(wrap_pyfunction!(format_response, m)?)?;
    m.add_function(wrap_pyfunction!(read_image, m)?)?;
    m.add_function(wrap_pyfunction!(read_depth, m)?)?;
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    Ok(())
}
