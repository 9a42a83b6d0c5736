//! The keyframe model's training run ([`KeyframeTraining`]): the expert's data made on two
//! threads, then the steps through the one training loop of every model
//! ([`llarva_nn::run_steps`]), with its checkpoints and resume check.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::Context;
use llarva_keyframe::{KeyframeExample, KeyframeNet};
use llarva_model::{LrSchedule, SplitMix64, TrainConfig, Trainer};
use llarva_nn::{check_resume, run_steps, Batches, LoopSettings, RunData, RunEvent};
use llarva_sim::{ControlMode, EnvConfig, RobotKind, Task};
use serde::{Deserialize, Serialize};

use super::{expert_examples, sim_config, ExpertData};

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
    /// Steps between checkpoints (`None`: a resumed run's own, else
    /// [`KeyframeTraining::DEFAULT_CHECKPOINT_EVERY`]).
    pub checkpoint_every: Option<usize>,
    /// Whether the model reads the episode's first frame beside the current one
    /// ([`llarva_keyframe::KeyframeConfig::first_frame`]); off in runs saved before it existed.
    #[serde(default)]
    pub first_frame: bool,
    /// Whether the depth map's absolute reading is a height above the table carried along
    /// the camera's rays ([`llarva_keyframe::KeyframeConfig::height_reading`]); off in runs saved before it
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
            checkpoint_every: None,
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
    /// What the one training loop reports (the start, each step), as every run reports it.
    Run(RunEvent),
    /// The loss parts of a step's batch (every 50th step, after its [`RunEvent::Step`]): its
    /// index (from 0), then heat-map cross-entropy, depth error in cm, yaw error in rad, and
    /// the heads' binary cross-entropy.
    Parts(usize, [f32; 4]),
}

/// The run's step log in its output folder (the [`Trainer`]'s JSON Lines, as
/// `train_log.jsonl` of the other runs).
pub const KEYFRAME_LOG: &str = "keyframe_log.jsonl";

/// The file in the output folder that says how the model was trained.
pub const TRAINING_FILE: &str = "keyframe_training.json";

impl KeyframeTraining {
    /// Steps between checkpoints when a fresh run gives none.
    pub const DEFAULT_CHECKPOINT_EVERY: usize = 250;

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
        if !(self.lr.is_finite() && self.lr > 0.0) {
            // A NaN rate would train to `null` losses that the log cannot read back.
            anyhow::bail!("--lr {} must be a finite number above 0", self.lr);
        }
        if self.checkpoint_every == Some(0) {
            anyhow::bail!("--checkpoint-every must be at least 1");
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
        // One writer per output folder, for the whole run (issue 42).
        let _lock = llarva_nn::OutLock::acquire(out)?;
        std::fs::create_dir_all(out).with_context(|| format!("cannot create {}", out.display()))?;
        let settings_path = out.join(TRAINING_FILE);
        let checkpoint = KeyframeTraining::checkpoint_dir(out);
        let device = candle_core::Device::Cpu;
        let resumed = if resume {
            // As every run resumes: a checkpoint that an interrupted commit left aside is put
            // back, and the log loses a torn last line.
            llarva_nn::recover_checkpoint(&checkpoint)?;
            llarva_nn::repair_log(&out.join(KEYFRAME_LOG))?;
            KeyframeNet::resume(&checkpoint, &device)?
        } else {
            None
        };
        let every = self.checkpoint_every;
        let mut settled = KeyframeTraining {
            checkpoint_every: Some(every.unwrap_or(KeyframeTraining::DEFAULT_CHECKPOINT_EVERY)),
            ..self.clone()
        };
        if resumed.is_some() {
            let text = llarva_nn::read_text_capped(&settings_path, llarva_nn::MAX_JSON_BYTES)
                .with_context(|| format!("cannot read {}", settings_path.display()))?;
            let before: KeyframeTraining = serde_json::from_str(&text)
                .with_context(|| format!("{} is not a training file", settings_path.display()))?;
            // Left out, the run's own checkpoint cadence; given, it must be the run's.
            match (every, before.checkpoint_every) {
                (Some(given), Some(kept)) if given != kept => anyhow::bail!(
                    "--resume continues the checkpoint's settings, but --checkpoint-every is \
                     {given} where the checkpoint's is {kept}; resume with {kept} (or leave it \
                     out), or use another --out"
                ),
                (_, kept) => settled.checkpoint_every = kept.or(settled.checkpoint_every),
            }
            if before != settled {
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
            serde_json::to_string_pretty(&settled)?.as_bytes(),
        )?;

        let data = self.data(&mut progress)?;
        let batches = KeyframeBatches {
            training: self,
            data: &data,
        };
        let (net, mut trainer) = if let Some((net, mut trainer)) = resumed {
            // The log is this run's, wherever the folder was when the checkpoint was written.
            trainer.set_log(Some(out.join(KEYFRAME_LOG)));
            // Checkpoints written before the one loop carry no data record.
            if checkpoint.join(llarva_nn::RUN_DATA_FILE).is_file() {
                check_resume(&batches, &checkpoint)?;
            }
            tracing::info!(
                step = trainer.steps(),
                "resumed from {}",
                checkpoint.display()
            );
            (net, trainer)
        } else {
            // A fresh run's log starts empty (the trainer appends to it).
            let log = out.join(KEYFRAME_LOG);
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
        let settings = LoopSettings {
            checkpoint_dir: checkpoint,
            val_log: None,
            checkpoint_every: settled
                .checkpoint_every
                .unwrap_or(KeyframeTraining::DEFAULT_CHECKPOINT_EVERY),
            stop_after: None,
            validate_at_stop: false,
        };
        let mut parts_failed = None;
        run_steps(&mut trainer, &net, &batches, &settings, &mut |event| {
            progress(KeyframeProgress::Run(*event));
            // Every 50th step, the loss parts of the step's batch (drawn again: the same).
            let RunEvent::Step(report) = event else {
                return;
            };
            if report.step % 50 == 0 {
                llarva_model::Trainable::set_training(&net, 0, false);
                match net.loss_parts(&self.batch(&data, report.step)) {
                    Ok((_, parts)) => progress(KeyframeProgress::Parts(report.step, parts)),
                    Err(e) => {
                        parts_failed.get_or_insert(e);
                    }
                }
            }
        })?;
        if let Some(e) = parts_failed {
            return Err(e.into());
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
            log: Some(out.join(KEYFRAME_LOG)),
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

/// The keyframe run's data as the one loop draws it: [`KeyframeTraining`]'s weighted task
/// sampling, seeded by the step.
struct KeyframeBatches<'a> {
    training: &'a KeyframeTraining,
    data: &'a [Vec<KeyframeExample>],
}

impl Batches<KeyframeNet> for KeyframeBatches<'_> {
    fn train_len(&self) -> usize {
        self.data.iter().map(Vec::len).sum()
    }

    fn batch(&self, _model: &KeyframeNet, step: usize) -> llarva_nn::Result<Vec<KeyframeExample>> {
        Ok(self.training.batch(self.data, step))
    }

    fn record(&self) -> RunData {
        RunData {
            datasets: Vec::new(),
            train_records: self.train_len(),
            val_records: 0,
            grounding_records: 0,
            // The keyframe run's settings are in its `keyframe_training.json`.
            val_fraction: None,
            checkpoint_every: None,
            // The keyframe run renders its scenes from seeds its settings file records.
            content: None,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use llarva_keyframe::KeyframeTarget;
    use std::sync::Arc;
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

    /// Issue 42: `train-keyframes --lr NaN` trained to `null` losses that its log could not
    /// read back; such a rate, and a checkpoint interval of 0, are refused by name before any
    /// data is made.
    #[test]
    fn a_learning_rate_out_of_its_domain_is_refused_before_any_data_is_made() {
        let dir = std::env::temp_dir().join("llarva-keyframe-lr-refused");
        for lr in [f64::NAN, f64::INFINITY, -1.0, 0.0] {
            let err = KeyframeTraining {
                lr,
                ..KeyframeTraining::default()
            }
            .run(&dir, false, |_| panic!("no data is made"))
            .unwrap_err()
            .to_string();
            assert!(err.contains("--lr") && err.contains("finite"), "{err}");
        }
        let err = KeyframeTraining {
            checkpoint_every: Some(0),
            ..KeyframeTraining::default()
        }
        .run(&dir, false, |_| panic!("no data is made"))
        .unwrap_err()
        .to_string();
        assert!(err.contains("--checkpoint-every"), "{err}");
        assert!(!dir.exists());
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
