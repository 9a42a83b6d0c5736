//! A dataset of scripted-expert demonstrations, as `llarva demos` writes it: LLaVA records
//! (the default), or a LeRobot dataset ([`DemoFormat::LeRobot`], the mapping in [`lerobot`]).
//!
//! The LLaVA layout under the output folder: `episodes/<task>/<seed:06>/` for each episode the expert
//! solved (its frames and `episode.json`, [`llarva_sim::Episode::save`]), `annotations.json`
//! (the records of [`crate::records::episode_records`], a JSON array; images are named
//! relative to the output folder) and `grounding.json` (where every named object is seen in
//! each frame, [`llarva_model::run::write_grounding`]). Episodes the expert fails are dropped,
//! unless a model played them ([`DemoOptions::executor`]).
//! llarva-model's training run reads this layout back (the episode of a record is its
//! `episodes/<task>/<seed>` folder, which keeps the validation split by whole episodes).

pub mod lerobot;

use std::path::{Path, PathBuf};

use anyhow::Context;
use llarva_prompt::{write_dataset, Layout};
use llarva_sim::{
    frame_name, record_episode_labelled, record_episode_with, ActionNoise, Env, EnvConfig,
    ExpertPolicy, Policy, Task,
};
use serde::Serialize;

use crate::records::{episode_records, RecordCounts, RecordOptions};
use crate::{ModelSource, PolicyChoice};
use llarva_model::run::{GroundingFrame, SeenObject};

/// The dataset [`write_demos`] writes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum DemoFormat {
    /// LLaVA records: the episode folders, `annotations.json` and `grounding.json`.
    #[default]
    Llava,
    /// A LeRobot dataset (codebase v3.0, image mode) that LeRobot's `LeRobotDataset` loads;
    /// no records or grounding file.
    LeRobot,
}

/// What [`write_demos`] records.
#[derive(Debug, Clone)]
pub struct DemoOptions {
    /// The tasks, in this order.
    pub tasks: Vec<Task>,
    /// Episodes per task.
    pub episodes: u64,
    /// The first scene seed; episode e plays seed `first_seed + e`.
    pub first_seed: u64,
    /// The simulator: robot, control mode, camera (it must render images).
    pub config: EnvConfig,
    /// How episodes become records.
    pub records: RecordOptions,
    /// Noise on the expert's executed arm commands (DART); the clean commands are recorded.
    pub noise: Option<ActionNoise>,
    /// Record the expert that servoes from the measured pose
    /// ([`ExpertPolicy::with_feedback`]) instead of following its plan's clock.
    pub feedback_expert: bool,
    /// A model that plays the episodes instead of the expert, whose keyframes or commands are
    /// recorded at the states the model reaches (DAgger,
    /// [`llarva_sim::record_episode_labelled`]). Its episodes are kept whether the model
    /// succeeds or not. The folder is read with its default adapter. Not with `noise`.
    pub executor: Option<PathBuf>,
    /// The dataset written.
    pub format: DemoFormat,
}

/// One event of [`write_demos`], for a progress display.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DemoEvent {
    /// Recording of `task` with scene `seed` begins.
    Started {
        /// The task.
        task: Task,
        /// The scene seed.
        seed: u64,
    },
    /// The episode is recorded; `kept` is false when the expert failed and it was dropped.
    Recorded {
        /// The task.
        task: Task,
        /// The scene seed.
        seed: u64,
        /// Whether the episode is in the dataset.
        kept: bool,
    },
}

/// What [`write_demos`] wrote (`llarva demos --json` prints it).
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
pub struct DemoSummary {
    /// The output folder.
    pub out: PathBuf,
    /// The format written.
    #[serde(serialize_with = "format_name")]
    pub format: DemoFormat,
    /// The records file, `OUT/annotations.json` (none in a LeRobot dataset).
    pub annotations: Option<PathBuf>,
    /// The grounding file, `OUT/grounding.json` (none in a LeRobot dataset).
    pub grounding: Option<PathBuf>,
    /// Frames written to a LeRobot dataset (0 for LLaVA records).
    pub frames: usize,
    /// Episodes the expert solved, in the dataset.
    pub episodes_kept: usize,
    /// Episodes the expert failed, left out.
    pub episodes_dropped: usize,
    /// Records written (0 for a LeRobot dataset).
    pub records: usize,
    /// Frames with fewer than n actions after them, which make no record.
    pub frames_skipped_short_tail: usize,
    /// Frames left out because the tool centre point was out of view for the rest of the
    /// episode.
    pub frames_skipped_no_trace: usize,
}

fn format_name<S: serde::Serializer>(format: &DemoFormat, s: S) -> Result<S::Ok, S::Error> {
    s.serialize_str(&format.to_string())
}

impl std::fmt::Display for DemoFormat {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            DemoFormat::Llava => "llava",
            DemoFormat::LeRobot => "lerobot",
        })
    }
}

impl std::str::FromStr for DemoFormat {
    type Err = String;

    /// `llava` or `lerobot`, in any case.
    fn from_str(s: &str) -> Result<Self, String> {
        match s.to_ascii_lowercase().as_str() {
            "llava" => Ok(DemoFormat::Llava),
            "lerobot" => Ok(DemoFormat::LeRobot),
            _ => Err(format!("unknown format {s:?}: llava or lerobot")),
        }
    }
}

/// Records `options.episodes` expert episodes of each task and writes them under `out` as
/// the module's layout says, calling `progress` before and after each episode.
///
/// # Errors
/// When the simulator cannot be built or an episode fails to play (naming its task and
/// seed), or a file cannot be written.
pub fn write_demos(
    out: &Path,
    options: &DemoOptions,
    mut progress: impl FnMut(DemoEvent),
) -> anyhow::Result<DemoSummary> {
    if options.executor.is_some() && options.noise.is_some() {
        anyhow::bail!("a model that plays the demos (--executor) takes no --noise");
    }
    let mut executor = match &options.executor {
        Some(dir) => Some(
            ModelSource::resolve(PolicyChoice::Model, Some(dir), None)
                .and_then(|source| source.load(&options.config))
                .with_context(|| format!("loading the executor {}", dir.display()))?,
        ),
        None => None,
    };
    // One writer per output folder: two runs' annotations would drop each other's records.
    let _lock = llarva_nn::OutLock::acquire(out)?;
    let mut lerobot = match options.format {
        // Refuses an `out` that holds files before any episode is played.
        DemoFormat::LeRobot => Some(lerobot::LeRobotSink::create(out, &options.config)?),
        DemoFormat::Llava => {
            std::fs::create_dir_all(out)
                .with_context(|| format!("cannot create the output folder {}", out.display()))?;
            None
        }
    };
    let mut frames = 0;
    let mut env = Env::new(options.config.clone())?;
    let mut records = Vec::new();
    let mut grounding = Vec::new();
    let mut totals = RecordCounts::default();
    let (mut kept, mut dropped) = (0, 0);
    for &task in &options.tasks {
        for e in 0..options.episodes {
            let seed = options.first_seed + e;
            progress(DemoEvent::Started { task, seed });
            let mut expert = ExpertPolicy::new();
            if options.feedback_expert {
                expert = expert.with_feedback();
            }
            let (episode, outcome) = match executor.as_mut() {
                Some(model) => {
                    let model: &mut dyn Policy = model;
                    record_episode_labelled(&mut env, model, &mut expert, task, seed)
                }
                None => record_episode_with(&mut env, &mut expert, task, seed, options.noise),
            }
            .with_context(|| format!("recording {task} with seed {seed}"))?;
            // The expert's lessons hold whether the model that played succeeded or not.
            let keep = outcome.success || executor.is_some();
            progress(DemoEvent::Recorded {
                task,
                seed,
                kept: keep,
            });
            if !keep {
                dropped += 1;
                tracing::warn!(%task, seed, "the expert failed; demo dropped");
                continue;
            }
            kept += 1;
            if let Some(sink) = lerobot.as_mut() {
                frames += sink
                    .add(&episode)
                    .with_context(|| format!("writing {task} with seed {seed}"))?;
                continue;
            }
            let folder = format!("episodes/{task}/{seed:06}");
            episode.save(out.join(&folder))?;
            let (mut new, counts) = episode_records(
                &episode,
                &folder,
                &format!("{task}_{seed}"),
                &options.records,
            )?;
            records.append(&mut new);
            grounding.extend(episode.steps.iter().enumerate().map(|(i, step)| {
                GroundingFrame {
                    image: format!("{folder}/front_rgb/{}", frame_name(i)),
                    objects: step
                        .objects
                        .iter()
                        .map(|o| SeenObject {
                            name: o.name.clone(),
                            x: o.x,
                            y: o.y,
                            pixels: o.pixels,
                            position: o.position,
                        })
                        .collect(),
                }
            }));
            totals.records += counts.records;
            totals.short_tail += counts.short_tail;
            totals.no_trace += counts.no_trace;
        }
    }
    if let Some(sink) = lerobot {
        sink.finish()?;
        return Ok(DemoSummary {
            out: out.to_path_buf(),
            format: DemoFormat::LeRobot,
            annotations: None,
            grounding: None,
            frames,
            episodes_kept: kept,
            episodes_dropped: dropped,
            records: 0,
            frames_skipped_short_tail: 0,
            frames_skipped_no_trace: 0,
        });
    }
    let annotations = out.join("annotations.json");
    write_dataset(&annotations, &records, Layout::Array)?;
    let grounding_path = out.join("grounding.json");
    llarva_model::run::write_grounding(&grounding_path, &grounding)
        .with_context(|| format!("cannot write {}", grounding_path.display()))?;
    Ok(DemoSummary {
        out: out.to_path_buf(),
        format: DemoFormat::Llava,
        annotations: Some(annotations),
        grounding: Some(grounding_path),
        frames: 0,
        episodes_kept: kept,
        episodes_dropped: dropped,
        records: totals.records,
        frames_skipped_short_tail: totals.short_tail,
        frames_skipped_no_trace: totals.no_trace,
    })
}
