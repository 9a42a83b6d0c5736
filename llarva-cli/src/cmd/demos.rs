//! `llarva demos`: scripted-expert episodes and the LLaVA dataset made from them
//! ([`llarva_bridge::demos::write_demos`]); this module parses the flags, shows progress and
//! prints the summary.

use std::path::PathBuf;

use anyhow::Context;
use clap::Args;
use llarva_bridge::demos::{write_demos, DemoEvent, DemoFormat, DemoOptions};
use llarva_bridge::records::RecordOptions;
use llarva_prompt::{AnswerOrder, Format};
use llarva_sim::{ActionNoise, CameraSpec, EnvConfig};

use crate::cmd::sim_args::{progress, SceneArgs};

/// Record expert demonstrations and write them as a LLaVA-format or a LeRobot dataset.
///
/// Writes `OUT/episodes/<task>/<seed>/` (frames and `episode.json`) for each successful
/// episode, `OUT/annotations.json`, the records, and `OUT/grounding.json`, where every named
/// object is seen in each frame (the targets of `llarva image-bc --grounding`); with
/// `--format lerobot`, a LeRobot v3.0 dataset at OUT instead. Failed demos are dropped.
#[derive(Debug, Args)]
pub struct DemosArgs {
    #[command(flatten)]
    scene: SceneArgs,
    /// Episodes per task.
    #[arg(long, default_value_t = 10)]
    episodes: u64,
    /// The first scene seed; episode e uses seed + e.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// The output folder.
    #[arg(long)]
    out: PathBuf,
    /// Previous states in each instruction (h): joint positions, or the gripper pose in
    /// keyframe control.
    #[arg(long, default_value_t = 5)]
    history: usize,
    /// Actions per answer (n): control steps, or keyframes in keyframe control.
    #[arg(long, default_value_t = 1)]
    steps: usize,
    /// Leave the visual trace out of the answers.
    #[arg(long)]
    no_trace: bool,
    /// The release's K: the trace is subsampled with stride floor(len / K).
    #[arg(long, default_value_t = 30)]
    trace_points: usize,
    /// Decimals of the numbers in the texts.
    #[arg(long, default_value_t = 4)]
    decimals: u8,
    /// Write the actions before the trace in each answer.
    #[arg(long)]
    actions_first: bool,
    /// Side of the square camera image, pixels.
    #[arg(long, default_value_t = 128)]
    image_size: u32,
    /// Execute the expert's arm commands with noise of this standard deviation per second
    /// (rad/s for joints), correlated over about ten steps, and record its clean commands: the
    /// demos then show how to get back on track (DART). 0 (the default) records the plain
    /// expert.
    #[arg(
        long,
        default_value_t = 0.0,
        value_name = "STD",
        allow_negative_numbers = true
    )]
    noise: f64,
    /// Record the expert that servoes to its keyframes from the measured gripper pose
    /// (`ExpertPolicy::with_feedback`) instead of following its plan's clock: its commands
    /// depend on the state and the scene only, which a policy can learn from an image and the
    /// joints.
    #[arg(long)]
    feedback_expert: bool,
    /// A model (folder, with its default adapter) that plays the episodes, the expert's
    /// actions recorded at the states it reaches (DAgger); its failed episodes are kept.
    #[arg(long, value_name = "MODEL", conflicts_with = "noise")]
    executor: Option<PathBuf>,
    /// The dataset written: `llava` (records, episode folders, grounding questions) or
    /// `lerobot` (a LeRobot v3.0 dataset, image mode, as LeRobot's LeRobotDataset loads it).
    #[arg(long, default_value = "llava")]
    format: DemoFormat,
    /// Print a JSON summary instead of text.
    #[arg(long)]
    json: bool,
}

/// Runs `llarva demos`.
pub fn run(args: DemosArgs) -> anyhow::Result<()> {
    let tasks = args.scene.tasks()?;
    if args.steps == 0 {
        anyhow::bail!("--steps must be at least 1");
    }
    if args.image_size == 0 || args.image_size > 4096 {
        anyhow::bail!(
            "--image-size {} must be between 1 and 4096",
            args.image_size
        );
    }
    if !(args.noise.is_finite() && args.noise >= 0.0) {
        anyhow::bail!("--noise {} must be a number >= 0", args.noise);
    }
    let noise = (args.noise > 0.0).then(|| ActionNoise::new(args.noise));
    let config = EnvConfig {
        robot: args.scene.robot()?,
        control: args.scene.control()?,
        camera: CameraSpec::front().with_size(args.image_size, args.image_size),
        ..EnvConfig::default()
    };
    let records = RecordOptions {
        history: args.history,
        steps: args.steps,
        trace: !args.no_trace,
        trace_points: args.trace_points.max(1),
        format: Format {
            decimals: args.decimals,
            order: if args.actions_first {
                AnswerOrder::ActionsFirst
            } else {
                AnswerOrder::TraceFirst
            },
        },
    };
    let options = DemoOptions {
        tasks,
        episodes: args.episodes,
        first_seed: args.seed,
        config,
        records,
        noise,
        feedback_expert: args.feedback_expert,
        executor: args.executor,
        format: args.format,
    };
    let bar = progress(
        options.tasks.len() as u64 * args.episodes,
        "demos",
        args.json,
    );
    let summary = write_demos(&args.out, &options, |event| match event {
        DemoEvent::Started { task, seed } => bar.set_message(format!("{task} seed {seed}")),
        DemoEvent::Recorded { .. } => bar.inc(1),
    });
    bar.finish_and_clear();
    let summary = summary?;
    crate::cmd::output::print(|out| {
        if args.json {
            serde_json::to_writer_pretty(&mut *out, &summary)?;
            writeln!(out)
        } else {
            let (count, place) = match &summary.annotations {
                Some(path) => (format!("{} records", summary.records), path),
                None => (format!("{} LeRobot frames", summary.frames), &summary.out),
            };
            writeln!(
                out,
                "{} episodes kept, {} dropped (expert failed); {count} in {}",
                summary.episodes_kept,
                summary.episodes_dropped,
                place.display()
            )
        }
    })
    .context("writing the summary")?;
    Ok(())
}
