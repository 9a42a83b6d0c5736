//! The keyframe model ([`KeyframeNet`]) in the simulator: its vocabulary, its training data
//! from the scripted expert, its answer lifted to a keyframe action, and its training run.
//!
//! **Data.** [`expert_examples`] plays the expert in keyframe control and keeps, before each
//! keyframe, the frame the policy would see (colour and depth), the task's words, the
//! keyframe's index, and the keyframe: the pixel and camera depth its TCP position projects
//! to, its yaw, whether it holds the TCP in place (a gripper-only keyframe: within 1 mm and
//! 0.01 rad of the pose before it) and the gripper. Scenes come from seeds far from the
//! evaluation's (1 000 000 up): training from 0, the held-out check from 2 000 000.
//!
//! **Acting** ([`lift`]): the heat map's pixel and the depth map's depth at it, through the
//! camera's inverse projection, give the position; the yaw map's value the yaw (the gripper
//! points down, roll and pitch 0, as every expert keyframe does); a hold keeps the measured
//! TCP pose. The keyframe index is the number of keyframes the episode has taken
//! (`Observation::step`), the policy's own clock. [`answer`] asks a model one
//! [`KeyframeQuestion`] outside the simulator (a frame from a file) and lifts the answer.

use std::ops::Range;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

use anyhow::Context;
use image::RgbImage;
use llarva_keyframe::{
    EpisodeFrame, KeyframeConfig, KeyframeEnsemble, KeyframeExample, KeyframeNet, KeyframeQuery,
    KeyframeReadout, KeyframeTarget,
};
use llarva_model::{LrSchedule, SplitMix64, TrainConfig, Trainer};
use llarva_prompt::{Point, Response};
use llarva_sim::{
    Action, Camera, ControlMode, Env, EnvConfig, ExpertPolicy, Observation, Policy, RobotKind,
    SimError, Task, PALETTE, TABLE_TOP_Z_M,
};
use llarva_trace::Pixel;
use serde::{Deserialize, Serialize};

/// Words of the drawer tasks read into slots, like the colours.
pub const DRAWER_WORDS: [&str; 3] = ["bottom", "middle", "top"];

/// Seed of the first held-out scene of [`expert_examples`] checks (training uses seeds from 0,
/// the evaluation from 1 000 000).
pub const HELD_OUT_FIRST_SEED: u64 = 2_000_000;

/// The keyframe model's vocabulary for the simulator's tasks: the words of their descriptions
/// as a bag (colours and drawer names excluded), the palette's colours and the drawer names as
/// slot words, and the palette's RGB for the colour-match inputs.
///
/// # Errors
/// When a scene cannot be built.
pub fn sim_config() -> Result<KeyframeConfig, SimError> {
    let slot_words: Vec<String> = PALETTE
        .iter()
        .map(|(name, _)| name.to_string())
        .chain(DRAWER_WORDS.iter().map(|w| w.to_string()))
        .collect();
    let word_colours = PALETTE
        .iter()
        .map(|(name, rgb)| (name.to_string(), *rgb))
        .collect();
    let mut env = Env::new(EnvConfig {
        render_images: false,
        ..EnvConfig::default()
    })?;
    let mut bag = std::collections::BTreeSet::new();
    for task in Task::ALL {
        // A few scenes per task say every phrasing (push_buttons names one to three buttons).
        for seed in 0..12 {
            env.reset(task, seed)?;
            let Some(scene) = env.scene() else { continue };
            for w in scene
                .description()
                .split(|c: char| !c.is_alphanumeric())
                .filter(|w| !w.is_empty())
            {
                let w = w.to_lowercase();
                if !slot_words.contains(&w) && w.parse::<f64>().is_err() {
                    bag.insert(w);
                }
            }
        }
    }
    Ok(KeyframeConfig::new(
        bag.into_iter().collect(),
        slot_words,
        word_colours,
    ))
}

/// The camera's rays over the `config.map_size`² grid of its image, as
/// [`KeyframeQuery::ray_depths_m`](llarva_keyframe::KeyframeQuery::ray_depths_m) reads them: for
/// each cell (row-major) the depth along the optical axis at which the ray through the cell's
/// centre meets the table's top (z = [`TABLE_TOP_Z_M`]), then for each cell the change of that
/// depth per metre above the table. A ray that does not go down (above the horizon) reads
/// `config.depth_far_m` and 0.
///
/// ```
/// # fn main() -> anyhow::Result<()> {
/// let camera = llarva_sim::EnvConfig::default().camera.camera()?;
/// let config = llarva_bridge::keyframe::sim_config()?; // a 64 x 64 map
/// let rays = llarva_bridge::keyframe::ray_depths(&camera, &config);
/// assert_eq!(rays.len(), 2 * 64 * 64);
/// // The front camera looks down at the table: a point higher up on a ray is nearer.
/// assert!(rays[32 * 64 + 32] > 0.5 && rays[64 * 64 + 32 * 64 + 32] < 0.0);
/// # Ok(())
/// # }
/// ```
pub fn ray_depths(camera: &Camera, config: &KeyframeConfig) -> Vec<f32> {
    let (map, far_m) = (config.map_size, config.depth_far_m);
    let intrinsics = camera.intrinsics();
    let (sx, sy) = (
        f64::from(intrinsics.width) / map as f64,
        f64::from(intrinsics.height) / map as f64,
    );
    let eye_z = camera.eye()[2];
    let cells = map * map;
    let mut out = vec![0f32; 2 * cells];
    for i in 0..cells {
        let pixel = Pixel::new(sx * ((i % map) as f64 + 0.5), sy * ((i / map) as f64 + 0.5));
        // World z gained per metre of depth along this ray (negative when it goes down).
        let dz = camera.unproject(pixel, 1.0).map_or(0.0, |p| p[2] - eye_z);
        let (plane, per_m) = if dz < -1e-3 {
            ((TABLE_TOP_Z_M - eye_z) / dz, 1.0 / dz)
        } else {
            (far_m, 0.0)
        };
        out[i] = plane as f32;
        out[cells + i] = per_m as f32;
    }
    out
}

/// What [`expert_examples`] made.
#[derive(Debug, Default)]
pub struct ExpertData {
    /// The examples, in scene order.
    pub examples: Vec<KeyframeExample>,
    /// Scenes played.
    pub scenes: usize,
    /// Keyframes the expert asked for after the episode had ended (success before its last
    /// holds), not kept.
    pub after_end: usize,
}

/// The expert's keyframes of `task` on the scenes `seeds` (or, with `keyframes`, from the
/// first seed until that many are kept), each with the frame seen before it. `config` is the
/// environment's (its control mode is set to keyframe control and rendering on).
///
/// # Errors
/// What the environment or the expert return; a keyframe behind the camera.
pub fn expert_examples(
    task: Task,
    config: &EnvConfig,
    seeds: Range<u64>,
    keyframes: Option<usize>,
) -> Result<ExpertData, SimError> {
    let mut env = Env::new(EnvConfig {
        control: ControlMode::EndEffectorKeyframe,
        render_images: true,
        ..config.clone()
    })?;
    let mut data = ExpertData::default();
    // The default model's map and far depth (the vocabulary does not matter here).
    let model = KeyframeConfig::new(Vec::new(), Vec::new(), Default::default());
    let mut rays: Option<Arc<Vec<f32>>> = None;
    for seed in seeds {
        if keyframes.is_some_and(|n| data.examples.len() >= n) {
            break;
        }
        let mut obs = env.reset(task, seed)?;
        let camera = *env.camera();
        // The camera is the configuration's, the same in every scene: its rays once.
        let rays = rays
            .get_or_insert_with(|| Arc::new(ray_depths(&camera, &model)))
            .clone();
        let mut expert = ExpertPolicy::new();
        expert.reset(&env)?;
        data.scenes += 1;
        let description: Arc<str> = obs.description.as_str().into();
        // The episode's first frame, which models with `first_frame` read beside each one.
        let first = obs.frame.as_ref().map(|f| EpisodeFrame {
            rgb: Arc::new(f.rgb.clone()),
            depth_m: Some(Arc::new(f.depth_m.clone())),
        });
        'episode: while !env.is_done() {
            for action in expert.act(&obs)? {
                if env.is_done() {
                    data.after_end += 1;
                    break 'episode;
                }
                let frame = obs.frame.as_ref().ok_or(SimError::EpisodeState(
                    "keyframe data needs rendered frames",
                ))?;
                let target = target_of(&action, &obs, &camera)?;
                data.examples.push(KeyframeExample {
                    rgb: Arc::new(frame.rgb.clone()),
                    depth_m: Some(Arc::new(frame.depth_m.clone())),
                    description: description.clone(),
                    keyframe: obs.step,
                    first: first.clone(),
                    ray_depths_m: Some(rays.clone()),
                    target,
                });
                obs = env.step(&action)?.observation;
            }
        }
    }
    Ok(data)
}

/// The target of an expert keyframe action seen from `camera`.
fn target_of(
    action: &Action,
    obs: &Observation,
    camera: &Camera,
) -> Result<KeyframeTarget, SimError> {
    let v = &action.values;
    let position = [v[0], v[1], v[2]];
    let pixel = camera.project(position).ok_or(SimError::EpisodeState(
        "an expert keyframe behind the camera",
    ))?;
    let now = llarva_sim::keyframe_values(&obs.tcp);
    let moved = (0..3).map(|i| (v[i] - now[i]).powi(2)).sum::<f64>().sqrt();
    Ok(KeyframeTarget {
        pixel: [pixel.x, pixel.y],
        depth_m: camera.world_to_camera(position)[2],
        yaw: v[5],
        hold: moved < 1e-3 && (v[5] - now[5]).abs() < 0.01,
        gripper_open: action.gripper_open > 0.5,
    })
}

/// The keyframe action a readout names, seen from `camera`. `now` is the TCP pose as keyframe
/// values ([`llarva_sim::keyframe_values`]), which a hold keeps; without it a hold goes where
/// the heat map points (at the gripper, in a hold).
///
/// # Errors
/// A depth that is not positive and finite.
pub fn lift(
    readout: &KeyframeReadout,
    now: Option<[f64; 6]>,
    camera: &Camera,
) -> Result<Action, llarva_trace::TraceError> {
    let values = match now {
        Some(now) if readout.hold > 0.5 => now.to_vec(),
        _ => {
            let p = camera.unproject(
                Pixel::new(readout.pixel[0], readout.pixel[1]),
                readout.depth_m,
            )?;
            vec![p[0], p[1], p[2], 0.0, 0.0, readout.yaw]
        }
    };
    let gripper = if readout.gripper_open > 0.5 { 1.0 } else { 0.0 };
    Ok(Action::new(
        ControlMode::EndEffectorKeyframe,
        values,
        gripper,
    ))
}

/// [`KeyframeTraining::task_weights`] from a list of `name=weight` items, comma-separated, as
/// `llarva train-keyframes --task-weights` takes it (`reach_target=0.5,push_buttons=1.5`):
/// one weight per task of `tasks`, in its order, 1 for those not named.
///
/// # Errors
/// An item that is not `task=weight`, a weight that is not a positive number, or a name that
/// is not one of `tasks`, each said with the item (the messages name `--task-weights`).
pub fn task_weights(list: &str, tasks: &[Task]) -> anyhow::Result<Vec<f64>> {
    let mut weights = vec![1.0; tasks.len()];
    for item in list.split(',').map(str::trim).filter(|i| !i.is_empty()) {
        let (name, weight) = item
            .split_once('=')
            .ok_or_else(|| anyhow::anyhow!("--task-weights: `{item}` is not `task=weight`"))?;
        let weight: f64 = weight
            .trim()
            .parse()
            .ok()
            .filter(|w: &f64| w.is_finite() && *w > 0.0)
            .ok_or_else(|| {
                anyhow::anyhow!(
                    "--task-weights: the weight of `{name}` must be a positive number, not `{}`",
                    weight.trim()
                )
            })?;
        let i = tasks
            .iter()
            .position(|t| t.name() == name.trim())
            .ok_or_else(|| {
                anyhow::anyhow!(
                    "--task-weights: `{}` is not one of this run's tasks ({})",
                    name.trim(),
                    tasks
                        .iter()
                        .map(|t| t.name())
                        .collect::<Vec<_>>()
                        .join(", ")
                )
            })?;
        weights[i] = weight;
    }
    Ok(weights)
}

/// One question to a keyframe model outside the simulator, as `llarva predict` asks it: a
/// frame (with its depth where the model reads depth), the task, and where the episode is.
#[derive(Debug, Clone, Copy)]
pub struct KeyframeQuestion<'a> {
    /// The camera frame.
    pub rgb: &'a RgbImage,
    /// Its depth, metres, row-major (`f32::INFINITY` where nothing is hit), as
    /// [`llarva_sim::read_depth_png`] reads it; needed when the model reads depth.
    pub depth_m: Option<&'a [f32]>,
    /// The task as said.
    pub task: &'a str,
    /// Keyframes the episode has taken so far.
    pub keyframe: usize,
    /// The episode's first frame and its depth, for a model that reads the first frame;
    /// `None` at the first keyframe, where it is `rgb` and `depth_m` themselves.
    pub first: Option<(&'a RgbImage, Option<&'a [f32]>)>,
    /// The gripper's pose now as keyframe values, which a hold keeps (see [`lift`]).
    pub now: Option<[f64; 6]>,
}

/// A keyframe model's answer to a [`KeyframeQuestion`].
#[derive(Debug, Clone, PartialEq)]
pub struct KeyframeAnswer {
    /// What the model read out, in pixels and depths.
    pub readout: KeyframeReadout,
    /// The readout lifted through the camera to the next keyframe.
    pub action: Action,
}

impl KeyframeAnswer {
    /// The answer written as a LLARVA answer: one action (the keyframe's values, then the
    /// gripper), and with `trace` a trace of one point, the keyframe's pixel.
    pub fn response(&self, trace: bool) -> Response {
        let mut values = self.action.values.clone();
        values.push(self.action.gripper_open);
        let point = Point {
            x: self.readout.pixel[0].floor() as i32,
            y: self.readout.pixel[1].floor() as i32,
        };
        Response {
            trace: trace.then(|| vec![point]),
            actions: vec![values],
        }
    }
}

/// The gripper's pose in a keyframe history (the last state: x, y, z, roll, pitch, yaw, then
/// the gripper), for [`KeyframeQuestion::now`]; `None` for an empty history or a state too
/// short to hold a pose.
pub fn pose_of_history(history: &[Vec<f64>]) -> Option<[f64; 6]> {
    history
        .last()
        .filter(|s| s.len() >= 6)
        .map(|s| [s[0], s[1], s[2], s[3], s[4], s[5]])
}

/// Asks `net` for the next keyframe and lifts its readout through `camera` (the simulator's
/// default camera, `EnvConfig::default().camera.camera()`, for frames rendered as the
/// training frames were), with the camera's rays where the model reads them.
///
/// # Errors
/// When the model cannot read the question (a missing depth or first frame, a frame of the
/// wrong size) or its readout cannot be lifted.
pub fn answer(
    net: &KeyframeEnsemble,
    question: &KeyframeQuestion<'_>,
    camera: &Camera,
) -> anyhow::Result<KeyframeAnswer> {
    let rays = net.reads_rays().then(|| ray_depths(camera, net.config()));
    let (first_rgb, first_depth_m) = question.first.unwrap_or((question.rgb, question.depth_m));
    let readout = net
        .predict(&KeyframeQuery {
            rgb: question.rgb,
            depth_m: question.depth_m,
            description: question.task,
            keyframe: question.keyframe,
            first_rgb: Some(first_rgb),
            first_depth_m,
            ray_depths_m: rays.as_deref(),
        })
        .context("prediction failed")?;
    let action = lift(&readout, question.now, camera)?;
    Ok(KeyframeAnswer { readout, action })
}

/// A training run of the keyframe model on the expert's keyframes.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct KeyframeTraining {
    /// The tasks, each sampled equally often unless `task_weights` says otherwise.
    pub tasks: Vec<Task>,
    /// How often each of `tasks` is drawn, relative to the others (same order and length);
    /// empty draws them uniformly. Tasks that the model already solves can give their share
    /// to those it does not.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub task_weights: Vec<f64>,
    /// The robot.
    pub robot: RobotKind,
    /// Training keyframes per task (scenes from seed 0 until there are this many).
    pub keyframes_per_task: usize,
    /// Optimizer steps.
    pub steps: usize,
    /// Examples per step.
    pub batch_size: usize,
    /// Peak learning rate (linear warm-up, cosine decay to 2 %).
    pub lr: f64,
    /// Seed of the weights and of the sampling.
    pub seed: u64,
    /// Steps between checkpoints.
    pub checkpoint_every: usize,
    /// Whether the model reads the episode's first frame beside the current one
    /// ([`KeyframeConfig::first_frame`]); off in runs saved before it existed.
    #[serde(default)]
    pub first_frame: bool,
    /// Whether the depth map's absolute reading is a height above the table carried along
    /// the camera's rays ([`KeyframeConfig::height_reading`]); off in runs saved before it
    /// existed.
    #[serde(default)]
    pub height_reading: bool,
}

impl Default for KeyframeTraining {
    fn default() -> Self {
        KeyframeTraining {
            tasks: Task::ALL.to_vec(),
            task_weights: Vec::new(),
            robot: RobotKind::Franka,
            keyframes_per_task: 3000,
            steps: 5000,
            batch_size: 16,
            lr: 2e-3,
            seed: 0,
            checkpoint_every: 250,
            first_frame: false,
            height_reading: false,
        }
    }
}

/// What a training run reports as it goes.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum KeyframeProgress {
    /// The data of one task is ready: its index among the run's tasks, keyframes, scenes.
    Data(usize, usize, usize),
    /// A step is done: its index (from 0), loss, and the loss parts (heat-map cross-entropy,
    /// depth error in cm, yaw error in rad, heads' binary cross-entropy).
    Step(usize, f32, [f32; 4]),
}

/// The file in the output folder that says how the model was trained.
pub const TRAINING_FILE: &str = "keyframe_training.json";

impl KeyframeTraining {
    /// Where the run's checkpoint is, under its output folder.
    pub fn checkpoint_dir(out: &Path) -> PathBuf {
        out.join("checkpoints").join("last")
    }

    /// Runs the training into `out`: the data, then the steps (from the checkpoint in `out`
    /// when `resume` is set and there is one), checkpoints every `checkpoint_every` steps, and
    /// the final model in `out` itself (with [`TRAINING_FILE`] and the prompt spec). Resuming
    /// a finished run makes no data and trains nothing; it returns the model.
    ///
    /// # Errors
    /// When the data cannot be made, the checkpoint cannot be read or written, or a resumed
    /// checkpoint was trained with other settings.
    pub fn run(
        &self,
        out: &Path,
        resume: bool,
        mut progress: impl FnMut(KeyframeProgress),
    ) -> anyhow::Result<KeyframeNet> {
        if self.tasks.is_empty()
            || self.batch_size == 0
            || self.steps == 0
            || self.keyframes_per_task == 0
        {
            anyhow::bail!(
                "a keyframe training run needs at least one task, step, example per batch and keyframe per task"
            );
        }
        if !self.task_weights.is_empty() {
            if self.task_weights.len() != self.tasks.len() {
                anyhow::bail!(
                    "{} task weights for {} tasks: give one per task",
                    self.task_weights.len(),
                    self.tasks.len()
                );
            }
            if let Some((task, w)) = self
                .tasks
                .iter()
                .zip(&self.task_weights)
                .find(|(_, w)| !(w.is_finite() && **w > 0.0))
            {
                anyhow::bail!(
                    "the weight of {} is {w}: task weights must be positive",
                    task.name()
                );
            }
        }
        std::fs::create_dir_all(out).with_context(|| format!("cannot create {}", out.display()))?;
        let settings_path = out.join(TRAINING_FILE);
        let checkpoint = KeyframeTraining::checkpoint_dir(out);
        let device = candle_core::Device::Cpu;
        let resumed = if resume {
            KeyframeNet::resume(&checkpoint, &device)?
        } else {
            None
        };
        if resumed.is_some() {
            let text = std::fs::read_to_string(&settings_path)
                .with_context(|| format!("cannot read {}", settings_path.display()))?;
            let before: KeyframeTraining = serde_json::from_str(&text)
                .with_context(|| format!("{} is not a training file", settings_path.display()))?;
            if &before != self {
                anyhow::bail!(
                    "--resume: {} was trained with other settings ({before:?}); use the same ones or another --out",
                    out.display()
                );
            }
        }
        // A finished run resumed: its model and prompt spec are in `out` already, and making
        // the data again would change nothing.
        if let Some((net, trainer)) = &resumed {
            if trainer.steps() >= self.steps
                && KeyframeNet::is_saved_in(out)
                && out.join(llarva_model::PROMPT_SPEC_FILE).is_file()
            {
                net.save(out)?;
                return Ok(KeyframeNet::load(out, false, &device)?);
            }
        }
        llarva_nn::write_atomic(
            &settings_path,
            serde_json::to_string_pretty(self)?.as_bytes(),
        )?;

        let data = self.data(&mut progress)?;
        let (net, mut trainer) = if let Some((net, trainer)) = resumed {
            tracing::info!(
                step = trainer.steps(),
                "resumed from {}",
                checkpoint.display()
            );
            (net, trainer)
        } else {
            // A fresh run's log starts empty (the trainer appends to it).
            let log = out.join("keyframe_log.jsonl");
            if log.exists() {
                std::fs::remove_file(&log)
                    .with_context(|| format!("cannot replace {}", log.display()))?;
            }
            let mut config = sim_config()?;
            config.first_frame = self.first_frame;
            config.height_reading = self
                .height_reading
                .then(llarva_keyframe::HeightReading::default);
            let net = KeyframeNet::new(config, self.seed, &device)?;
            let trainer = Trainer::new(&net, self.train_config(out))?;
            (net, trainer)
        };
        while trainer.steps() < self.steps {
            let step = trainer.steps();
            let batch = self.batch(&data, step);
            let report = trainer.step(&net, &batch)?;
            let parts = if step % 50 == 0 {
                llarva_model::Trainable::set_training(&net, 0, false);
                net.loss_parts(&batch)?.1
            } else {
                [f32::NAN; 4]
            };
            progress(KeyframeProgress::Step(step, report.loss, parts));
            if trainer.steps() % self.checkpoint_every.max(1) == 0 || trainer.steps() == self.steps
            {
                trainer.save_checkpoint(&net, &checkpoint)?;
            }
        }
        net.save(out)?;
        let mut spec = llarva_model::PromptSpec {
            history: 1,
            steps: 1,
            trace: true,
            ..llarva_model::PromptSpec::default()
        };
        spec.robots.insert(
            self.robot.name().to_string(),
            data.iter().map(Vec::len).sum(),
        );
        spec.controls.insert(
            crate::control::phrase(ControlMode::EndEffectorKeyframe).to_string(),
            data.iter().map(Vec::len).sum(),
        );
        spec.write(out)?;
        Ok(net)
    }

    fn train_config(&self, out: &Path) -> TrainConfig {
        TrainConfig {
            schedule: LrSchedule {
                peak: self.lr,
                warmup_steps: 50.min(self.steps / 10).max(1),
                total_steps: self.steps,
                min_ratio: 0.02,
            },
            weight_decay: 1e-4,
            max_grad_norm: None,
            batch_size: self.batch_size,
            seed: self.seed,
            augment: None,
            log: Some(out.join("keyframe_log.jsonl")),
            ..TrainConfig::default()
        }
    }

    /// The examples of every task, made on two threads.
    fn data(
        &self,
        progress: &mut impl FnMut(KeyframeProgress),
    ) -> anyhow::Result<Vec<Vec<KeyframeExample>>> {
        let config = EnvConfig {
            robot: self.robot,
            ..EnvConfig::default()
        };
        let started = Instant::now();
        let threads = std::thread::available_parallelism()
            .map_or(1, usize::from)
            .clamp(1, self.tasks.len());
        let mut out: Vec<Option<ExpertData>> = (0..self.tasks.len()).map(|_| None).collect();
        let next = std::sync::atomic::AtomicUsize::new(0);
        let (sender, receiver) = std::sync::mpsc::channel();
        std::thread::scope(|scope| -> anyhow::Result<()> {
            for _ in 0..threads {
                let sender = sender.clone();
                let (next, config) = (&next, &config);
                scope.spawn(move || loop {
                    let i = next.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                    let Some(&task) = self.tasks.get(i) else {
                        break;
                    };
                    let made =
                        expert_examples(task, config, 0..u64::MAX, Some(self.keyframes_per_task));
                    if sender.send((i, made)).is_err() {
                        break;
                    }
                });
            }
            drop(sender);
            for (i, made) in receiver {
                let made = made.with_context(|| {
                    format!("cannot make the keyframes of {}", self.tasks[i].name())
                })?;
                progress(KeyframeProgress::Data(i, made.examples.len(), made.scenes));
                out[i] = Some(made);
            }
            Ok(())
        })?;
        tracing::info!(
            seconds = started.elapsed().as_secs_f64(),
            "keyframe data ready"
        );
        Ok(out
            .into_iter()
            .map(|d| d.map(|d| d.examples).unwrap_or_default())
            .collect())
    }

    /// The batch of step `step`: a task (uniformly, or by `task_weights`), then one of its
    /// keyframes, seeded by the step (so a resumed run draws what the uninterrupted one would
    /// have).
    fn batch(&self, data: &[Vec<KeyframeExample>], step: usize) -> Vec<KeyframeExample> {
        let mut rng =
            SplitMix64::new(self.seed ^ (step as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15));
        let tasks: Vec<(&Vec<KeyframeExample>, f64)> = data
            .iter()
            .enumerate()
            .filter(|(_, d)| !d.is_empty())
            .map(|(i, d)| (d, self.task_weights.get(i).copied().unwrap_or(1.0)))
            .collect();
        let total: f64 = tasks.iter().map(|(_, w)| w).sum();
        (0..self.batch_size)
            .map(|_| {
                let of = if self.task_weights.is_empty() {
                    // The uniform draw of runs saved before weights existed, kept so that
                    // they resume as they began.
                    tasks[(rng.next_u64() % tasks.len() as u64) as usize].0
                } else {
                    let mut left = rng.next_f64() * total;
                    tasks
                        .iter()
                        .find(|(_, w)| {
                            left -= w;
                            left < 0.0
                        })
                        .unwrap_or(&tasks[tasks.len() - 1])
                        .0
                };
                of[(rng.next_u64() % of.len() as u64) as usize].clone()
            })
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn expert_keyframes_project_into_the_frame_and_holds_are_marked() -> anyhow::Result<()> {
        let data = expert_examples(Task::PickAndLift, &EnvConfig::default(), 0..2, None)?;
        assert_eq!(data.scenes, 2);
        assert!(data.examples.len() >= 6, "{}", data.examples.len());
        // A pick closes the gripper in place: one hold per scene at least.
        assert!(data.examples.iter().filter(|e| e.target.hold).count() >= 2);
        for e in &data.examples {
            let [x, y] = e.target.pixel;
            assert!(
                (0.0..128.0).contains(&x) && (0.0..128.0).contains(&y),
                "{x}, {y}"
            );
            assert!(e.target.depth_m > 0.3 && e.target.depth_m < 3.0);
            assert_eq!(e.depth_m.as_ref().map(|d| d.len()), Some(128 * 128));
        }
        Ok(())
    }

    #[test]
    fn a_perfect_readout_lifts_back_to_the_expert_keyframe() -> anyhow::Result<()> {
        let mut env = Env::new(EnvConfig {
            control: ControlMode::EndEffectorKeyframe,
            ..EnvConfig::default()
        })?;
        let obs = env.reset(Task::Destack, 5)?;
        let camera = *env.camera();
        let mut expert = ExpertPolicy::new();
        expert.reset(&env)?;
        let action = expert.act(&obs)?.remove(0);
        let t = target_of(&action, &obs, &camera)?;
        let readout = KeyframeReadout {
            pixel: t.pixel,
            depth_m: t.depth_m,
            yaw: t.yaw,
            hold: 0.0,
            gripper_open: 1.0,
        };
        let now = llarva_sim::keyframe_values(&obs.tcp);
        let lifted = lift(&readout, Some(now), &camera)?;
        for (a, b) in lifted.values.iter().zip(&action.values) {
            assert!(
                (a - b).abs() < 1e-6,
                "{:?} against {:?}",
                lifted.values,
                action.values
            );
        }
        assert_eq!(lifted.gripper_open, action.gripper_open);
        // A hold keeps the measured pose.
        let held = lift(
            &KeyframeReadout {
                hold: 0.9,
                ..readout
            },
            Some(now),
            &camera,
        )?;
        assert_eq!(held.values, now.to_vec());
        Ok(())
    }

    #[test]
    fn a_height_along_a_ray_lifts_to_that_height_above_the_table() -> anyhow::Result<()> {
        let camera = EnvConfig::default().camera.camera()?;
        let config = KeyframeConfig::new(Vec::new(), Vec::new(), Default::default());
        let map = config.map_size;
        let rays = ray_depths(&camera, &config);
        let width = f64::from(camera.intrinsics().width);
        for (cell, height) in [
            (40 * map + 20, 0.0),
            (50 * map + 32, 0.12),
            (45 * map + 50, 0.3),
        ] {
            let depth = f64::from(rays[cell]) + f64::from(rays[map * map + cell]) * height;
            let scale = width / map as f64;
            let pixel = Pixel::new(
                scale * ((cell % map) as f64 + 0.5),
                scale * ((cell / map) as f64 + 0.5),
            );
            let p = camera.unproject(pixel, depth)?;
            assert!(
                (p[2] - (TABLE_TOP_Z_M + height)).abs() < 1e-4,
                "cell {cell}: z {} for height {height}",
                p[2]
            );
        }
        // The expert's examples carry them.
        let data = expert_examples(Task::ReachTarget, &EnvConfig::default(), 0..1, None)?;
        assert_eq!(
            data.examples[0].ray_depths_m.as_deref().map(Vec::as_slice),
            Some(rays.as_slice())
        );
        Ok(())
    }

    #[test]
    fn task_weights_set_how_often_each_task_is_drawn() {
        let example = |task: Task| KeyframeExample {
            rgb: Arc::new(image::RgbImage::new(1, 1)),
            depth_m: None,
            description: task.name().into(),
            keyframe: 0,
            first: None,
            ray_depths_m: None,
            target: KeyframeTarget {
                pixel: [0.0; 2],
                depth_m: 1.0,
                yaw: 0.0,
                hold: false,
                gripper_open: true,
            },
        };
        let data = vec![
            vec![example(Task::ReachTarget)],
            vec![example(Task::PushButtons)],
        ];
        let training = KeyframeTraining {
            tasks: vec![Task::ReachTarget, Task::PushButtons],
            task_weights: vec![1.0, 3.0],
            batch_size: 400,
            ..KeyframeTraining::default()
        };
        let pushes = |t: &KeyframeTraining| {
            t.batch(&data, 7)
                .iter()
                .filter(|e| e.description.as_ref() == Task::PushButtons.name())
                .count()
        };
        // 3 in 4 expected: 300 of 400, binomial sd 8.7; uniformly 200.
        let weighted = pushes(&training);
        assert!((260..=340).contains(&weighted), "{weighted} of 400");
        let uniform = pushes(&KeyframeTraining {
            task_weights: Vec::new(),
            ..training.clone()
        });
        assert!((160..=240).contains(&uniform), "{uniform} of 400");
        // Weights that do not fit are refused before any data is made.
        let dir = std::env::temp_dir().join("llarva-task-weights-refused");
        for bad in [vec![1.0], vec![1.0, 0.0], vec![1.0, f64::NAN]] {
            let err = KeyframeTraining {
                task_weights: bad,
                ..training.clone()
            }
            .run(&dir, false, |_| {})
            .unwrap_err();
            assert!(err.to_string().contains("weight"), "{err}");
        }
    }

    #[test]
    fn the_vocabulary_has_the_task_verbs_and_every_colour() -> anyhow::Result<()> {
        let c = sim_config()?;
        for w in ["reach", "push", "stack", "drawer", "slide"] {
            assert!(
                c.task_words.iter().any(|t| t == w),
                "{w} missing from {:?}",
                c.task_words
            );
        }
        assert_eq!(c.slot_words.len(), PALETTE.len() + 3);
        assert_eq!(c.word_colours.len(), PALETTE.len());
        Ok(())
    }

    #[test]
    fn task_weights_are_read_in_the_runs_task_order() -> anyhow::Result<()> {
        let tasks = [Task::ReachTarget, Task::PushButtons, Task::Destack];
        assert_eq!(
            task_weights("destack=0.5, reach_target=2", &tasks)?,
            vec![2.0, 1.0, 0.5]
        );
        for (bad, says) in [
            ("slide_block=2", "not one of this run's tasks"),
            ("destack", "not `task=weight`"),
            ("destack=-1", "positive number"),
            ("destack=many", "positive number"),
        ] {
            let err = task_weights(bad, &tasks).unwrap_err().to_string();
            assert!(err.contains(says), "{bad}: {err}");
        }
        Ok(())
    }
}
