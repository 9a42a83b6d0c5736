//! `llarva train-keyframes`: trains the keyframe model ([`llarva_keyframe::KeyframeNet`]) on the
//! scripted expert's keyframes, rendered in the simulator
//! ([`llarva_bridge::keyframe::KeyframeTraining`]).
//!
//! The run writes `OUT/checkpoints/last` every `--checkpoint-every` steps (`--resume`
//! continues from it, with the same settings), `keyframe_log.jsonl` (one line per step), and
//! at the end the model itself in OUT, which `llarva eval --sim --control keyframe --model OUT`
//! runs and `--probe` measures.

use std::path::PathBuf;

use clap::Args;
use llarva_bridge::keyframe::{task_weights, KeyframeProgress, KeyframeTraining};

use crate::cmd::sim_args::{progress, SceneArgs};
use crate::cmd::train::Progress;

/// Train the keyframe model on the expert's keyframes in the simulator.
#[derive(Debug, Args)]
pub struct TrainKeyframesArgs {
    /// Output folder: the model, its checkpoints and its log.
    #[arg(long)]
    out: PathBuf,
    /// Task name, a comma-separated list, or `all`.
    #[arg(long, default_value = "all")]
    task: String,
    /// How often each task is drawn against the others, `name=weight` comma-separated (for
    /// example `reach_target=0.5,push_buttons=1.5`); tasks not named weigh 1.
    #[arg(long)]
    task_weights: Option<String>,
    /// The robot: franka or sawyer.
    #[arg(long, default_value = "franka")]
    robot: String,
    /// Training keyframes per task (expert scenes from seed 0 until there are this many).
    #[arg(long, default_value_t = 3000)]
    keyframes_per_task: usize,
    /// Optimizer steps.
    #[arg(long, default_value_t = 5000)]
    steps: usize,
    /// Examples per step (a task drawn uniformly, then one of its keyframes).
    #[arg(long, default_value_t = 16)]
    batch_size: usize,
    /// Peak learning rate (linear warm-up, cosine decay).
    #[arg(long, default_value_t = 2e-3)]
    lr: f64,
    /// Seed of the weights and of the sampling.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Steps between checkpoints [default: 250; on resume, the run's]
    #[arg(long)]
    checkpoint_every: Option<usize>,
    /// Give the model the episode's first frame beside the current one (what the scene looked
    /// like before the arm moved in front of it).
    #[arg(long)]
    first_frame: bool,
    /// Read the depth map's absolute part as a height above the table, carried along the
    /// camera's rays to a depth: keyframes in mid-air sit at heights the task fixes, where
    /// their depth changes with the scene.
    #[arg(long)]
    height_reading: bool,
    /// Continue from OUT's checkpoint (the settings given must be the run's).
    #[arg(long)]
    resume: bool,
}

/// Runs `llarva train-keyframes`.
pub fn run(args: TrainKeyframesArgs) -> anyhow::Result<()> {
    let scene = SceneArgs {
        task: args.task.clone(),
        robot: args.robot.clone(),
        control: Some("keyframe".into()),
    };
    let tasks = scene.tasks()?;
    let weights = args.task_weights.as_deref();
    let task_weights = weights.map(|w| task_weights(w, &tasks)).transpose()?;
    let training = KeyframeTraining {
        tasks,
        task_weights: task_weights.unwrap_or_default(),
        robot: scene.robot()?,
        keyframes_per_task: args.keyframes_per_task,
        steps: args.steps,
        batch_size: args.batch_size,
        lr: args.lr,
        seed: args.seed,
        checkpoint_every: args.checkpoint_every,
        first_frame: args.first_frame,
        height_reading: args.height_reading,
    };
    let data_bar = progress(training.tasks.len() as u64, "keyframe data (tasks)", false);
    let mut bar = Progress::new("train", false);
    let done = training.run(&args.out, args.resume, |event| match event {
        KeyframeProgress::Data(i, keyframes, scenes) => {
            data_bar.inc(1);
            let task = training.tasks[i].name();
            let line = format!("{task}: {keyframes} keyframes from {scenes} scenes");
            say(&data_bar, line);
        }
        KeyframeProgress::Run(event) => {
            data_bar.finish_and_clear();
            bar.observe(&event);
        }
        KeyframeProgress::Parts(step, parts) if step % 500 == 0 => bar.say(format!(
            "step {step}: heat map {:.3}, depth {:.2} cm, yaw {:.3} rad, heads {:.3}",
            parts[0], parts[1], parts[2], parts[3]
        )),
        KeyframeProgress::Parts(..) => {}
    });
    bar.finish();
    done?;
    let curve = llarva_bridge::plot::draw_keyframe_loss_curve(
        &args.out,
        &format!("llarva train-keyframes: {}", args.out.display()),
    )?;
    eprintln!("loss curve {}", curve.display());
    eprintln!(
        "keyframe model written to {0}; measure it with `llarva eval --sim --control keyframe --model {0} --probe`",
        args.out.display()
    );
    Ok(())
}

/// A line above the bar, or on stderr when the bar is hidden (not a terminal), so that a log
/// file of the run still has it.
pub(crate) fn say(bar: &indicatif::ProgressBar, line: String) {
    if bar.is_hidden() {
        eprintln!("{line}");
    } else {
        bar.println(line);
    }
}
