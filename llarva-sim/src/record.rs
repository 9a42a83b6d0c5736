//! Episodes on disk, in the simulator's own terms: PNG frames and a JSON file with joint
//! positions, gripper state, end-effector poses, actions, the camera and the task text.
//! Turning episodes into LLaVA records (instructions, answers) is the CLI's job.
//!
//! Layout of one episode folder:
//!
//! ```text
//! <folder>/
//!   episode.json        Episode without the images (format_version, task, seed, descriptions,
//!                       robot, control, camera, success, steps[])
//!   front_rgb/000000.png frame of step 0 (before the first action), 000001.png, ...
//! ```
//!
//! `steps[i]` is the state observed at frame `i` and the action applied after it; the last step
//! has no action (the state the last action led to), so an episode of n actions has n + 1 steps
//! and n + 1 frames. An episode is written into a temporary sibling folder and renamed into
//! place, so a reader never sees half an episode.

use std::collections::VecDeque;
use std::fs;
use std::path::{Path, PathBuf};

use image::RgbImage;
use llarva_trace::{Camera, Trace};
use serde::{Deserialize, Serialize};

use crate::{play_episode, EpisodeEvent};
use crate::{
    Action, ControlMode, Env, EpisodeOutcome, Observation, Policy, RobotKind, SimError, SimRng,
    Task, VisibleObject,
};

/// The version of `episode.json` this crate writes.
pub const EPISODE_FORMAT_VERSION: u32 = 1;

/// The state at one frame and the action applied after it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StepRecord {
    /// Measured joint positions, radians.
    pub joint_positions: Vec<f64>,
    /// Measured joint velocities, radians per second.
    pub joint_velocities: Vec<f64>,
    /// Gripper state, 1.0 open, 0.0 closed.
    pub gripper_open: f64,
    /// Opening of each finger, metres.
    pub finger_positions_m: [f64; 2],
    /// Tool-centre-point position, world frame, metres.
    pub tcp_position_m: [f64; 3],
    /// Tool-centre-point orientation, a unit quaternion `[x, y, z, w]`, world frame.
    pub tcp_orientation_xyzw: [f64; 4],
    /// The action applied after this frame (arm values then gripper); `None` on the last step.
    pub action: Option<Vec<f64>>,
    /// The named objects the frame shows, each at the centre of its visible pixels (absent in
    /// episodes written before it was recorded).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub objects: Vec<VisibleObject>,
}

/// A recorded episode.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Episode {
    /// [`EPISODE_FORMAT_VERSION`] when written.
    pub format_version: u32,
    /// The task.
    pub task: Task,
    /// The scene seed.
    pub seed: u64,
    /// The task's variation index.
    pub variation: usize,
    /// Phrasings of the instruction, the training one first.
    pub descriptions: Vec<String>,
    /// The robot.
    pub robot: RobotKind,
    /// How the actions are read.
    pub control: ControlMode,
    /// The camera the frames were rendered through.
    pub camera: Camera,
    /// Whether the task's success condition held at the end.
    pub success: bool,
    /// One per frame.
    pub steps: Vec<StepRecord>,
    /// The frames, one per step; stored as PNG files, not in the JSON.
    #[serde(skip)]
    pub frames: Vec<RgbImage>,
}

impl Episode {
    /// The ground-truth 2-D trace: the TCP of every step projected through the episode's camera
    /// (frames where it leaves the image are skipped, as `llarva-trace` documents).
    pub fn trace(&self) -> Result<Trace, SimError> {
        let positions: Vec<[f64; 3]> = self.steps.iter().map(|s| s.tcp_position_m).collect();
        Ok(Trace::from_positions(&self.camera, &positions)?)
    }

    /// Writes the episode into `folder` (created; replaced if it exists) through a temporary
    /// sibling folder and a rename.
    pub fn save(&self, folder: impl AsRef<Path>) -> Result<(), SimError> {
        let folder = folder.as_ref();
        if self.frames.len() != self.steps.len() {
            return Err(SimError::BadEpisode {
                path: folder.to_path_buf(),
                reason: format!(
                    "{} frames for {} steps; they must match",
                    self.frames.len(),
                    self.steps.len()
                ),
            });
        }
        let name = folder
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_else(|| String::from("episode"));
        let parent = folder.parent().unwrap_or_else(|| Path::new("."));
        fs::create_dir_all(parent).map_err(io("create", parent))?;
        let tmp = parent.join(format!(".{name}.tmp-{}", std::process::id()));
        if tmp.exists() {
            fs::remove_dir_all(&tmp).map_err(io("remove", &tmp))?;
        }
        let written = self.write_into(&tmp).and_then(|()| {
            if folder.exists() {
                fs::remove_dir_all(folder).map_err(io("remove", folder))?;
            }
            fs::rename(&tmp, folder).map_err(io("rename", &tmp))
        });
        if written.is_err() {
            // A failed save (a full disk, a file-size limit) leaves no temporary folder.
            let _ = fs::remove_dir_all(&tmp);
        }
        written
    }

    /// The frames and `episode.json` into the folder `tmp`.
    fn write_into(&self, tmp: &Path) -> Result<(), SimError> {
        let images = tmp.join("front_rgb");
        fs::create_dir_all(&images).map_err(io("create", &images))?;
        for (i, frame) in self.frames.iter().enumerate() {
            let path = images.join(frame_name(i));
            frame.save(&path).map_err(|source| SimError::Png {
                action: "encode",
                path: path.clone(),
                source,
            })?;
        }
        let json_path = tmp.join("episode.json");
        let json = serde_json::to_vec_pretty(self).map_err(|source| SimError::Json {
            path: json_path.clone(),
            source,
        })?;
        fs::write(&json_path, json).map_err(io("write", &json_path))
    }

    /// Reads an episode written by [`Episode::save`], frames included.
    pub fn load(folder: impl AsRef<Path>) -> Result<Episode, SimError> {
        let folder = folder.as_ref();
        let json_path = folder.join("episode.json");
        let bytes = fs::read(&json_path).map_err(io("read", &json_path))?;
        let mut episode: Episode =
            serde_json::from_slice(&bytes).map_err(|source| SimError::Json {
                path: json_path.clone(),
                source,
            })?;
        if episode.format_version != EPISODE_FORMAT_VERSION {
            return Err(SimError::BadEpisode {
                path: folder.to_path_buf(),
                reason: format!(
                    "format version {} (this crate reads {EPISODE_FORMAT_VERSION})",
                    episode.format_version
                ),
            });
        }
        for i in 0..episode.steps.len() {
            let path = folder.join("front_rgb").join(frame_name(i));
            let image = image::open(&path).map_err(|source| SimError::Png {
                action: "decode",
                path: path.clone(),
                source,
            })?;
            episode.frames.push(image.to_rgb8());
        }
        Ok(episode)
    }
}

/// The file name of frame `i`: six digits and `.png`.
pub fn frame_name(i: usize) -> String {
    format!("{i:06}.png")
}

fn io(action: &'static str, path: &Path) -> impl FnOnce(std::io::Error) -> SimError {
    let path: PathBuf = path.to_path_buf();
    move |source| SimError::Io {
        action,
        path,
        source,
    }
}

/// Runs `policy` for one episode of `task` from `seed` and records every frame and action.
/// The environment must render images.
///
/// ```
/// use llarva_sim::{record_episode, CameraSpec, Env, EnvConfig, ExpertPolicy, Task};
///
/// let mut env = Env::new(EnvConfig { camera: CameraSpec::front().with_size(32, 32), ..EnvConfig::default() })?;
/// let (episode, outcome) = record_episode(&mut env, &mut ExpertPolicy::new(), Task::ReachTarget, 5)?;
/// assert!(outcome.success && episode.success);
/// assert_eq!(episode.frames.len(), outcome.steps + 1);
/// assert!(episode.steps.last().unwrap().action.is_none());
/// let trace = episode.trace()?;
/// assert!(!trace.is_empty());
/// # Ok::<(), llarva_sim::SimError>(())
/// ```
pub fn record_episode(
    env: &mut Env,
    policy: &mut dyn Policy,
    task: Task,
    seed: u64,
) -> Result<(Episode, EpisodeOutcome), SimError> {
    record_episode_with(env, policy, task, seed, None)
}

/// Random perturbations of the executed arm commands while recording, in the manner of DART
/// (Laskey et al., 2017): the environment executes the policy's command plus noise, the
/// episode records the policy's own command. An expert that corrects from the measured state
/// (as [`crate::ExpertPolicy`] does) then labels states off its plan with the way back, which
/// a cloned policy needs once its own errors take it there.
///
/// The noise is an AR(1) process per arm value, `e[t] = rho e[t-1] + sqrt(1 - rho^2) std w[t]`
/// with standard normal `w`, so a perturbation lasts about `1 / (1 - rho)` steps. `std` is in
/// the command's units per second (rad/s for joint commands) and is multiplied by the control
/// period for position and delta modes. The gripper command is left alone.
///
/// End-effector deltas are the exception: the environment adds them to a commanded pose the
/// expert does not observe, so a perturbation of the delta would stay in that pose for good.
/// There the commanded pose is offset by `e * dt` (m and rad) instead, which the expert's
/// labels do not correct: noise in that mode varies the states, not the lesson.
///
/// In keyframe control each keyframe's position and orientation values move by `e * dt`
/// (metres and radians): `std` 0.2 is about 1 cm per axis at 20 Hz.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ActionNoise {
    /// Standard deviation of the stationary noise, per second.
    pub std: f64,
    /// Correlation between consecutive steps, in [0, 1).
    pub rho: f64,
    /// Seed of the noise (combined with the scene seed, so episodes differ).
    pub seed: u64,
}

impl ActionNoise {
    /// Noise of standard deviation `std` per second, correlation 0.9 between steps.
    pub fn new(std: f64) -> Self {
        Self {
            std,
            rho: 0.9,
            seed: 0,
        }
    }

    fn check(&self) -> Result<(), SimError> {
        if !(self.std.is_finite() && self.std >= 0.0) {
            return Err(SimError::OutOfRange {
                what: "the action noise's std",
                range: "[0, inf)",
                value: self.std,
            });
        }
        if !(0.0..1.0).contains(&self.rho) {
            return Err(SimError::OutOfRange {
                what: "the action noise's rho",
                range: "[0, 1)",
                value: self.rho,
            });
        }
        Ok(())
    }
}

/// A policy whose commands are executed with noise; the clean commands wait in `clean` until
/// the recorder takes them.
struct Perturbed<'a> {
    inner: &'a mut dyn Policy,
    noise: ActionNoise,
    rng: SimRng,
    state: Vec<f64>,
    dt: f64,
    clean: VecDeque<Action>,
}

impl Policy for Perturbed<'_> {
    fn name(&self) -> &str {
        self.inner.name()
    }

    fn reset(&mut self, env: &Env) -> Result<(), SimError> {
        self.state.clear();
        self.clean.clear();
        if let Some(world) = env.world() {
            self.dt = world.settings().control_dt_s;
        }
        self.inner.reset(env)
    }

    fn act(&mut self, observation: &Observation) -> Result<Vec<Action>, SimError> {
        let chunk = self.inner.act(observation)?;
        let mut executed = Vec::with_capacity(chunk.len());
        let (rho, std) = (self.noise.rho, self.noise.std);
        for action in chunk {
            // The first command of an episode draws from the stationary distribution.
            let fresh = self.state.len() != action.values.len();
            if fresh {
                self.state = vec![0.0; action.values.len()];
            }
            let previous = self.state.clone();
            for k in 0..self.state.len() {
                let w = std * self.rng.normal();
                self.state[k] = if fresh {
                    w
                } else {
                    rho * self.state[k] + (1.0 - rho * rho).sqrt() * w
                };
            }
            let mut noisy = action.clone();
            for ((value, e), e0) in noisy.values.iter_mut().zip(&self.state).zip(&previous) {
                *value += match action.mode {
                    ControlMode::JointVelocity => *e,
                    // The environment adds end-effector deltas to its own commanded pose,
                    // which the expert does not see: the noise moves that pose by the
                    // offset e (its change per step), so the offset stays bounded.
                    ControlMode::DeltaEndEffector => (e - e0) * self.dt,
                    // Keyframes: metres and radians, as the joint positions (std 0.2 moves
                    // a keyframe by 1 cm per axis at 20 Hz).
                    ControlMode::DeltaJointPosition
                    | ControlMode::JointPosition
                    | ControlMode::EndEffectorKeyframe => e * self.dt,
                };
            }
            self.clean.push_back(action);
            executed.push(noisy);
        }
        Ok(executed)
    }
}

/// An executor that records other commands than it executes: [`Perturbed`] and [`Labelled`].
trait Relabel: Policy {
    /// The command to record for the step just executed.
    fn take_label(&mut self) -> Option<Action>;
}

impl Relabel for Perturbed<'_> {
    fn take_label(&mut self) -> Option<Action> {
        self.clean.pop_front()
    }
}

/// `executor` acts; `labeller` is asked at the same observations, and its commands are the
/// ones recorded (DAgger).
struct Labelled<'a> {
    executor: &'a mut dyn Policy,
    labeller: &'a mut dyn Policy,
    labels: VecDeque<Action>,
}

impl Policy for Labelled<'_> {
    fn name(&self) -> &str {
        self.executor.name()
    }

    fn reset(&mut self, env: &Env) -> Result<(), SimError> {
        self.labels.clear();
        self.labeller.reset(env)?;
        self.executor.reset(env)
    }

    fn act(&mut self, observation: &Observation) -> Result<Vec<Action>, SimError> {
        let labels = self.labeller.act(observation)?;
        let mut chunk = self.executor.act(observation)?;
        // One label per executed command: the shorter chunk sets the length.
        let n = labels.len().min(chunk.len());
        chunk.truncate(n);
        self.labels.extend(labels.into_iter().take(n));
        Ok(chunk)
    }

    fn observe(&mut self, observation: &Observation) {
        self.labeller.observe(observation);
        self.executor.observe(observation);
    }

    fn counts(&self) -> crate::PolicyCounts {
        self.executor.counts()
    }
}

impl Relabel for Labelled<'_> {
    fn take_label(&mut self) -> Option<Action> {
        self.labels.pop_front()
    }
}

/// [`record_episode`], optionally executing the policy's commands with [`ActionNoise`]; the
/// episode holds the policy's clean commands and the states the noisy ones led to.
///
/// ```
/// use llarva_sim::{record_episode_with, ActionNoise, CameraSpec, Env, EnvConfig, ExpertPolicy, Task};
///
/// let mut env = Env::new(EnvConfig { camera: CameraSpec::front().with_size(32, 32), ..EnvConfig::default() })?;
/// let noise = ActionNoise::new(0.2);
/// let (episode, outcome) =
///     record_episode_with(&mut env, &mut ExpertPolicy::new(), Task::ReachTarget, 5, Some(noise))?;
/// assert!(outcome.success, "the expert corrects what the noise does");
/// assert_eq!(episode.frames.len(), outcome.steps + 1);
/// # Ok::<(), llarva_sim::SimError>(())
/// ```
///
/// # Errors
/// As [`record_episode`], and [`SimError::OutOfRange`] for a negative or non-finite `std`
/// or a `rho` outside [0, 1).
pub fn record_episode_with(
    env: &mut Env,
    policy: &mut dyn Policy,
    task: Task,
    seed: u64,
    noise: Option<ActionNoise>,
) -> Result<(Episode, EpisodeOutcome), SimError> {
    match noise {
        None => record_relabelled(env, policy, task, seed, |_| None),
        Some(noise) => {
            noise.check()?;
            let mut perturbed = Perturbed {
                inner: policy,
                noise,
                rng: SimRng::new(noise.seed ^ seed.wrapping_mul(0x9E37_79B9_7F4A_7C15)),
                state: Vec::new(),
                dt: 0.05,
                clean: VecDeque::new(),
            };
            record_relabelled(env, &mut perturbed, task, seed, Relabel::take_label)
        }
    }
}

/// Records an episode that `executor` plays, with `labeller`'s commands at the same
/// observations as its actions (DAgger): the states are those the executor reaches, the
/// lessons the labeller's. With the scripted expert as the labeller and a model as the
/// executor, the records show the expert's way from the states the model gets itself into,
/// such as the frames after its own missed keyframes. The outcome is the executor's; the
/// chunk each step executes is as long as the shorter of the two policies' chunks.
///
/// ```
/// use llarva_sim::{record_episode_labelled, CameraSpec, Env, EnvConfig, ExpertPolicy, RandomPolicy, Task};
///
/// let mut env = Env::new(EnvConfig { camera: CameraSpec::front().with_size(32, 32), ..EnvConfig::default() })?;
/// let (mut random, mut expert) = (RandomPolicy::new(3, 0.5), ExpertPolicy::new());
/// let (episode, outcome) =
///     record_episode_labelled(&mut env, &mut random, &mut expert, Task::ReachTarget, 5)?;
/// assert_eq!(episode.steps.len(), outcome.steps + 1);
/// # Ok::<(), llarva_sim::SimError>(())
/// ```
///
/// # Errors
/// As [`record_episode`], and either policy's error.
pub fn record_episode_labelled(
    env: &mut Env,
    executor: &mut dyn Policy,
    labeller: &mut dyn Policy,
    task: Task,
    seed: u64,
) -> Result<(Episode, EpisodeOutcome), SimError> {
    let mut labelled = Labelled {
        executor,
        labeller,
        labels: VecDeque::new(),
    };
    record_relabelled(env, &mut labelled, task, seed, Relabel::take_label)
}

/// Plays `policy` and records each step with the command `label` gives for it (`None`: the
/// command executed).
fn record_relabelled<P: Policy + ?Sized>(
    env: &mut Env,
    policy: &mut P,
    task: Task,
    seed: u64,
    mut label: impl FnMut(&mut P) -> Option<Action>,
) -> Result<(Episode, EpisodeOutcome), SimError> {
    if !env.config().render_images {
        return Err(SimError::EpisodeState(
            "recording needs an environment that renders images (render_images = true)",
        ));
    }
    let mut steps = Vec::new();
    let mut frames = Vec::new();
    let mut last = None;
    let mut visit = |clean: Option<Action>, event: EpisodeEvent<'_>| {
        if let EpisodeEvent::Step { before, action, .. } = event {
            let label = clean.as_ref().unwrap_or(action);
            steps.push(step_record(before, Some(label.to_values())));
            if let Some(frame) = &before.frame {
                frames.push(frame.rgb.clone());
            }
        }
    };
    let outcome = play_episode(policy, env, task, seed, None, |p, event| {
        let clean = match event {
            EpisodeEvent::Step { .. } => label(p),
            EpisodeEvent::Start(_) => None,
        };
        visit(clean, event);
        Ok(())
    })?;
    if let Ok(observation) = env.observe() {
        last = Some(observation);
    }
    if let Some(observation) = last {
        steps.push(step_record(&observation, None));
        if let Some(frame) = observation.frame {
            frames.push(frame.rgb);
        }
    }
    let scene = env
        .scene()
        .ok_or(SimError::EpisodeState("the environment lost its scene"))?;
    let episode = Episode {
        format_version: EPISODE_FORMAT_VERSION,
        task,
        seed,
        variation: scene.variation,
        descriptions: scene.descriptions.clone(),
        robot: env.config().robot,
        control: env.config().control,
        camera: *env.camera(),
        success: outcome.success,
        steps,
        frames,
    };
    Ok((episode, outcome))
}

fn step_record(observation: &crate::Observation, action: Option<Vec<f64>>) -> StepRecord {
    let q = observation.tcp.rotation;
    StepRecord {
        joint_positions: observation.joint_positions.clone(),
        joint_velocities: observation.joint_velocities.clone(),
        gripper_open: observation.gripper_open,
        finger_positions_m: observation.finger_positions_m,
        tcp_position_m: observation.tcp.translation.to_array(),
        tcp_orientation_xyzw: [q.x, q.y, q.z, q.w],
        action,
        objects: observation.objects.clone(),
    }
}
