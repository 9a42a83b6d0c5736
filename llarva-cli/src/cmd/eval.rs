//! `llarva eval --sim` and `llarva report merge`: the command line around llarva-sim's
//! evaluation grid.
//!
//! The grid, its seed scheme (episode `e` of seed index `s` plays scene
//! `--first-seed + 10 000 s + e`), the shards, the workers, the episode loop and the report
//! with its tables are `llarva_sim::{EvalGrid, evaluate_grid_with, EvalReport, merge}`. This
//! module parses the arguments, builds the policy (a scripted one per seed index, or the model
//! loaded once and duplicated per episode, its weights shared), shows progress, has the
//! episode media written (`llarva_bridge::media`), and prints or writes the report.

use std::path::PathBuf;

use anyhow::Context;
use clap::{Args, ValueEnum};
// With fsync before the rename: a report is never half written, even after a crash.
use llarva_model::write_atomic;
use llarva_sim::{
    evaluate_grid_with, probe_keyframes_with, ControlMode, Env, EnvConfig, EvalGrid, EvalOptions,
    EvalReport, ExpertPolicy, PlayedEpisode, Policy, ProbeOptions, RandomPolicy, Shard, SimError,
    Task, EVAL_SEED_BASE,
};

use crate::cmd::sim_args::{progress, SceneArgs};
use llarva_bridge::media::save_episode_media;
use llarva_bridge::runs::command_line;
use llarva_bridge::{ModelEpisodeStats, ModelKind, ModelSource, PolicyChoice};

/// Which policy acts.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum PolicyKind {
    /// The scripted keyframe expert (an upper bound).
    Expert,
    /// Uniformly random commands (a lower bound).
    Random,
    /// A LLARVA model (`--model DIR`, optionally `--adapter DIR|NAME`), greedy decoding.
    Model,
    /// The image-only behaviour-cloning baseline (`--model DIR` from `llarva image-bc`).
    ImageBc,
}

/// Evaluate a policy in the simulator: success rate per task, mean ± std over seeds.
#[derive(Debug, Args)]
pub struct EvalArgs {
    /// Evaluate in the simulator (the only backend).
    #[arg(long)]
    sim: bool,
    #[command(flatten)]
    scene: SceneArgs,
    /// The policy: the model (default: the shipped `models/llarva-tiny` with its default
    /// adapter), or a scripted reference.
    #[arg(long, value_enum, default_value = "model")]
    policy: PolicyKind,
    /// The model folder for `--policy model` (config.json, model.safetensors, tokenizer.json;
    /// llarva_prompt.json says how it was prompted).
    #[arg(long, value_name = "DIR")]
    model: Option<PathBuf>,
    /// A LoRA adapter (PEFT layout) to apply on top of `--model`: a folder, the name of one
    /// under the model's `adapters/`, `none`, or `by-task` (each task's own adapter); default:
    /// the one the model's `default_adapter` file names, if any.
    #[arg(long, value_name = "DIR|NAME")]
    adapter: Option<PathBuf>,
    /// Episodes per task and seed.
    #[arg(long, default_value_t = 25)]
    episodes: usize,
    /// Seeds; the table shows the mean and spread over them.
    #[arg(long, default_value_t = 5)]
    seeds: usize,
    /// The scene seed of the grid's first episode: episode e of seed index s plays scene
    /// S + 10000 s + e. The default, 1000000, keeps evaluation scenes apart from the demo
    /// seeds (which start at 0); another S evaluates on other scenes.
    #[arg(long, value_name = "S", default_value_t = EVAL_SEED_BASE)]
    first_seed: u64,
    /// End each episode after at most N actions: control steps, or keyframes with `--control
    /// keyframe` (default: the task's own limit, which also caps N).
    #[arg(long, value_name = "N")]
    max_steps: Option<usize>,
    /// Episodes played at once, each worker with its own simulator (and its own copy of the
    /// policy's state; model weights are shared). The report does not depend on it. Default:
    /// the machine's cores.
    #[arg(long, default_value_t = default_jobs())]
    jobs: usize,
    /// Run only shard i of n (`i/n`, from 0): every n-th episode, starting at the i-th.
    #[arg(long, value_name = "I/N")]
    shard: Option<String>,
    /// Write the report as JSON: to PATH, or to stdout instead of the table.
    #[arg(long, value_name = "PATH", num_args = 0..=1)]
    json: Option<Option<PathBuf>>,
    /// Also write the table as Markdown to PATH, with the command line that made it.
    #[arg(long, value_name = "PATH")]
    report: Option<PathBuf>,
    /// Write per episode an animated GIF of the frames and a PNG of the traces, as
    /// DIR/TASK/seedS_epE.gif and DIR/TASK/seedS_epE_trace.png (S the seed, E the episode).
    #[arg(long, value_name = "DIR")]
    save_episodes: Option<PathBuf>,
    /// A LLaVA model samples its answers after each episode's first at temperature T, not greedily.
    #[arg(long, value_name = "T")]
    retry_temperature: Option<f64>,
    /// Instead of playing closed loop, probe the policy's keyframes (needs `--control
    /// keyframe`): the expert plays --episodes scenes per task from --first-seed, and before
    /// each of its keyframes the policy is asked for its own; the table gives the position
    /// error (cm, and its parts along the camera's axis and across it) and rotation error
    /// (degrees), median and p90, and how often the gripper command agrees. Says where a failure comes from, which success rates do not.
    #[arg(long)]
    probe: bool,
    /// With --probe: ask each question after an episode's first on a frame where the previous
    /// keyframe was executed displaced by Gaussian noise of this standard deviation per axis,
    /// centimetres (a replay beside the expert's path), so that a policy that follows the
    /// gripper instead of its target shows it. 0 asks on the expert's own frames.
    #[arg(long, value_name = "CM", default_value_t = 0.0, requires = "probe")]
    probe_displace: f64,
}

fn default_jobs() -> usize {
    std::thread::available_parallelism().map_or(1, usize::from)
}

/// The model folder of `--policy model`: `--model`, else the binary's default
/// ([`crate::cmd::model_dir::resolve`]); `--model` as given for the others.
fn model_dir(args: &EvalArgs) -> anyhow::Result<Option<PathBuf>> {
    match args.policy {
        PolicyKind::Model => crate::cmd::model_dir::resolve(args.model.as_deref()).map(Some),
        _ => Ok(args.model.clone()),
    }
}

/// A scripted policy; the model policy is loaded once by [`ModelSource::load`] and duplicated.
fn make_policy(kind: PolicyKind, seed_index: usize) -> Box<dyn Policy> {
    match kind {
        PolicyKind::Random => Box::new(RandomPolicy::new(seed_index as u64, 0.5)),
        PolicyKind::Expert | PolicyKind::Model | PolicyKind::ImageBc => {
            Box::new(ExpertPolicy::new())
        }
    }
}

/// What the command does after each episode, on the worker that played it: log it, write its
/// media when asked for, and count it on the progress bar.
fn finish_episode(
    args: &EvalArgs,
    played: &PlayedEpisode,
    stats: Option<&ModelEpisodeStats>,
    env: &Env,
    bar: &indicatif::ProgressBar,
) -> Result<(), SimError> {
    let job = &played.job;
    tracing::info!(
        task = %job.task,
        scene_seed = job.scene_seed,
        success = played.run.outcome.success,
        steps = played.run.outcome.steps,
        "episode done"
    );
    if let Some(root) = &args.save_episodes {
        let media = save_episode_media(root, env.camera(), played, stats).map_err(|err| {
            SimError::Callback {
                what: format!(
                    "writing the media of {} seed {} episode {}",
                    job.task, job.seed_index, job.episode
                ),
                source: err.into(),
            }
        })?;
        tracing::debug!("episode media written to {}", media.gif.display());
    }
    bar.set_message(format!(
        "{} seed {} episode {}",
        job.task, job.seed_index, job.episode
    ));
    bar.inc(1);
    Ok(())
}

/// Runs `llarva eval`.
pub fn run(args: EvalArgs) -> anyhow::Result<()> {
    if !args.sim {
        anyhow::bail!("only simulated evaluation exists: add --sim");
    }
    let tasks = args.scene.tasks()?;
    let shard = args
        .shard
        .as_deref()
        .map(|text| {
            text.parse::<Shard>()
                .with_context(|| format!("--shard {text:?}"))
        })
        .transpose()?;
    if args.max_steps == Some(0) {
        anyhow::bail!("--max-steps must be at least 1");
    }
    let is_model = matches!(args.policy, PolicyKind::Model | PolicyKind::ImageBc);
    if !is_model && (args.model.is_some() || args.adapter.is_some()) {
        anyhow::bail!("--model and --adapter are read only with --policy model or image-bc");
    }
    let source = match args.policy {
        PolicyKind::Model => Some(PolicyChoice::Model),
        PolicyKind::ImageBc => Some(PolicyChoice::ImageBc),
        PolicyKind::Expert | PolicyKind::Random => None,
    }
    .map(|choice| {
        ModelSource::resolve(
            choice,
            model_dir(&args)?.as_deref(),
            args.adapter.as_deref(),
        )
    })
    .transpose()?;
    let control = if args.policy == PolicyKind::Model && args.scene.control.is_none() {
        let trained = source.as_ref().and_then(ModelSource::trained_control);
        args.scene
            .control_or(trained.unwrap_or(ControlMode::JointVelocity))?
    } else {
        args.scene.control()?
    };
    let config = EnvConfig {
        robot: args.scene.robot()?,
        control,
        // The model looks at frames and the media are made of them; the scripted policies
        // need neither, and physics alone is many times faster.
        render_images: is_model || args.save_episodes.is_some(),
        ..EnvConfig::default()
    };
    if args.probe {
        return run_probe(&args, &tasks, &config, source.as_ref());
    }
    if let Some(max) = args.max_steps {
        let limit = |t: &Task| t.action_limit(config.control);
        for task in tasks.iter().filter(|t| limit(t) < max) {
            tracing::warn!(
                "--max-steps {max} is above {task}'s own limit of {} steps, which the simulator \
                 keeps",
                limit(task)
            );
        }
    }
    if args.jobs == 0 {
        anyhow::bail!("--jobs must be at least 1");
    }
    let _lock = llarva_nn::OutLock::acquire_some(args.save_episodes.as_deref())?;
    let grid = EvalGrid {
        tasks,
        episodes: args.episodes,
        seeds: args.seeds,
        first_seed: args.first_seed,
        shard,
    };
    let episodes = grid.len().with_context(|| {
        format!(
            "{} task(s) x --seeds {} x --episodes {} is not a grid to play",
            grid.tasks.len(),
            grid.seeds,
            grid.episodes
        )
    })?;
    let options = EvalOptions {
        max_steps: args.max_steps,
        workers: args.jobs,
        keep_media: args.save_episodes.is_some(),
    };
    let to_stdout = matches!(args.json, Some(None));
    let bar = progress(episodes as u64, "eval", to_stdout);
    let mut report = if let Some(source) = &source {
        let mut policy = source.load(&config)?;
        policy.keep_traces(args.save_episodes.is_some());
        policy.sample_retries(args.retry_temperature)?;
        let mut report = evaluate_grid_with(
            &grid,
            &config,
            |_| policy.duplicate(),
            &options,
            |played, policy, env| finish_episode(&args, played, Some(policy.stats()), env, &bar),
        )?;
        report.model = Some(source.dir.display().to_string());
        report.adapter = match &source.kind {
            ModelKind::Llarva { by_task: true, .. } => Some(llarva_model::BY_TASK.to_string()),
            _ => source.adapter.as_ref().map(|a| a.display().to_string()),
        };
        report
    } else {
        evaluate_grid_with(
            &grid,
            &config,
            |seed_index| make_policy(args.policy, seed_index),
            &options,
            |played, _, env| finish_episode(&args, played, None, env, &bar),
        )?
    };
    bar.finish_and_clear();
    // The report names the shard as given on the command line.
    report.shards = args.shard.iter().cloned().collect();
    if let Some(path) = &args.report {
        write_atomic(path, report.markdown(Some(&command_line())).as_bytes())
            .with_context(|| format!("cannot write {}", path.display()))?;
        eprintln!("table written to {}", path.display());
    }
    if let Some(root) = &args.save_episodes {
        eprintln!("episode media written under {}", root.display());
    }
    emit(&report, args.json)
}

/// `llarva eval --sim --probe`: the keyframe probe over the tasks, printed or as JSON.
fn run_probe(
    args: &EvalArgs,
    tasks: &[Task],
    config: &EnvConfig,
    source: Option<&ModelSource>,
) -> anyhow::Result<()> {
    if !config.control.is_keyframe() {
        anyhow::bail!("--probe asks for keyframes: add --control keyframe");
    }
    if args.shard.is_some() || args.save_episodes.is_some() || args.report.is_some() {
        anyhow::bail!("--probe runs in one process and writes only its table or --json");
    }
    let mut policy: Box<dyn Policy> = match source {
        Some(source) => Box::new(source.load(config)?),
        None => make_policy(args.policy, 0),
    };
    let to_stdout = matches!(args.json, Some(None));
    let bar = progress((tasks.len() * args.episodes) as u64, "probe", to_stdout);
    let options = ProbeOptions {
        displace_m: args.probe_displace / 100.0,
    };
    let report = probe_keyframes_with(
        &mut policy,
        config,
        tasks,
        args.episodes,
        args.first_seed,
        &options,
        || bar.inc(1),
    )?;
    bar.finish_and_clear();
    crate::cmd::output::emit(&report, &report.table(), args.json.clone(), "probe report")
}

/// Prints the table, or the JSON report to stdout or a file.
fn emit(report: &EvalReport, json: Option<Option<PathBuf>>) -> anyhow::Result<()> {
    crate::cmd::output::emit(report, &report.table(), json, "report")
}

/// Join shard reports.
#[derive(Debug, Args)]
pub struct MergeArgs {
    /// The shard reports (`llarva eval --sim --shard i/n --json FILE`).
    #[arg(required = true)]
    reports: Vec<PathBuf>,
    /// Write the merged report as JSON: to PATH, or to stdout instead of the table.
    #[arg(long, value_name = "PATH", num_args = 0..=1)]
    json: Option<Option<PathBuf>>,
    /// Merge shards that do not cover the whole grid (some still running); the table says
    /// it is partial. Without it, a missing episode is an error.
    #[arg(long)]
    allow_partial: bool,
}

/// Runs `llarva report merge`.
pub fn merge(args: MergeArgs) -> anyhow::Result<()> {
    let options = llarva_sim::MergeOptions {
        allow_partial: args.allow_partial,
    };
    let report = llarva_sim::merge_files(&args.reports, options)?;
    emit(&report, args.json)
}
