//! `llarva eval --sim` and `llarva report merge`: success rates in the paper's style.
//!
//! Episode `e` of seed `s` plays the scene with seed `EVAL_SEED_BASE + 10_000 s + e`, so that
//! evaluation scenes never overlap the demo seeds (which start at 0), and a policy's own
//! randomness is seeded with `s`: the same scenes for every policy, so tables compare. The
//! report's source of truth is the list of episode outcomes; the summary is computed from it,
//! so shards merge exactly.
//!
//! The episode loop is this module's own rather than `llarva_sim::evaluate`, for three things
//! the library loop does not offer: `--max-steps` (the simulator's step limit is the task's
//! and has no override), the frames and tool-centre-point positions for `--save-episodes`, and
//! showing a chunked model policy every observation inside a chunk. It keeps `evaluate`'s
//! semantics: reset, then ask the policy and apply its chunk one action per control step until
//! success or the limit.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use anyhow::Context;
use clap::{Args, ValueEnum};
use image::RgbImage;
use llarva_sim::{
    play_episode, Env, EnvConfig, EpisodeEvent, EpisodeOutcome, ExpertPolicy, Observation, Policy,
    RandomPolicy, SimError, Task,
};
use serde::{Deserialize, Serialize};

use crate::dataset::prompt_control;
use crate::media::{
    executed_trace, media_paths, predicted_trace, save_gif, save_trace_png, GIF_FPS, GIF_SCALE,
    TRACE_SCALE,
};
use crate::model_policy::{ModelEpisodeStats, ModelPolicy};
use crate::sim_args::{progress, SceneArgs};
use crate::spec::PromptSpec;

/// The first scene seed of evaluation episodes.
pub const EVAL_SEED_BASE: u64 = 1_000_000;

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
    /// under the model's `adapters/`, or `none`; default: the one the model's
    /// `default_adapter` file names, if any.
    #[arg(long, value_name = "DIR|NAME")]
    adapter: Option<PathBuf>,
    /// Episodes per task and seed.
    #[arg(long, default_value_t = 25)]
    episodes: usize,
    /// Seeds; the table shows the mean and spread over them.
    #[arg(long, default_value_t = 5)]
    seeds: usize,
    /// End each episode after at most N control steps (default: the task's own limit, which
    /// also caps N).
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
}

fn default_jobs() -> usize {
    std::thread::available_parallelism().map_or(1, usize::from)
}

/// One evaluated episode, placed in the grid of seeds and episodes.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Run {
    /// Which seed (from 0).
    pub seed_index: usize,
    /// Which episode of that seed (from 0).
    pub episode: usize,
    /// What happened.
    #[serde(flatten)]
    pub outcome: EpisodeOutcome,
    /// Calls to the model (0 for scripted policies and reports from before the field).
    #[serde(default)]
    pub predictions: usize,
    /// Answers that did not parse or had the wrong shape, each replaced by a hold action.
    #[serde(default)]
    pub parse_failures: usize,
}

/// One row of the table.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TaskSummary {
    /// The task.
    pub task: Task,
    /// Episodes evaluated.
    pub episodes: usize,
    /// Mean over seeds of the per-seed success rate, percent.
    pub success_mean_pct: f64,
    /// Sample standard deviation over seeds, percent (0 for one seed).
    pub success_std_pct: f64,
    /// Success rate of each seed, percent, by seed index.
    pub per_seed_pct: Vec<f64>,
    /// Mean control steps per episode.
    pub mean_steps: f64,
    /// Calls to the model over all episodes.
    #[serde(default)]
    pub predictions: usize,
    /// Answers that did not parse or had the wrong shape, over all episodes (must be 0).
    #[serde(default)]
    pub parse_failures: usize,
    /// Median over episodes of the policy's time per control step, milliseconds.
    pub policy_ms_per_step_p50: f64,
    /// 95th percentile of the same.
    pub policy_ms_per_step_p95: f64,
    /// Control steps per second of the environment alone (wall time less policy time;
    /// rendering included).
    pub env_steps_per_s: f64,
}

/// What `llarva eval --sim` writes with `--json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EvalReport {
    /// The policy's name.
    pub policy: String,
    /// The model folder, for `--policy model`, as given on the command line.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub model: Option<String>,
    /// The adapter folder, as given on the command line.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub adapter: Option<String>,
    /// The robot.
    pub robot: String,
    /// The control mode.
    pub control: String,
    /// Episodes per task and seed asked for.
    pub episodes: usize,
    /// Seeds asked for.
    pub seeds: usize,
    /// `--max-steps`, when given.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub max_steps: Option<usize>,
    /// The shards this report covers (`i/n`), empty for a whole run.
    pub shards: Vec<String>,
    /// Every episode.
    pub runs: Vec<Run>,
    /// The table, computed from `runs`.
    pub summary: Vec<TaskSummary>,
}

fn parse_shard(text: &str) -> anyhow::Result<(usize, usize)> {
    let parsed = text.split_once('/').and_then(|(i, n)| {
        let i: usize = i.trim().parse().ok()?;
        let n: usize = n.trim().parse().ok()?;
        (n > 0 && i < n).then_some((i, n))
    });
    parsed.with_context(|| format!("--shard {text:?} must be i/n with 0 <= i < n, e.g. 0/4"))
}

/// A scripted policy; the model policy is built once by [`load_model_policy`].
fn make_policy(kind: PolicyKind, seed_index: usize) -> Box<dyn Policy> {
    match kind {
        PolicyKind::Random => Box::new(RandomPolicy::new(seed_index as u64, 0.5)),
        PolicyKind::Expert | PolicyKind::Model | PolicyKind::ImageBc => {
            Box::new(ExpertPolicy::new())
        }
    }
}

/// Loads `--model` (and `--adapter`) and the prompt spec found for them, and warns once when
/// the evaluation's robot or control mode is not among the ones the model was trained on.
fn load_model_policy(
    args: &EvalArgs,
    config: &EnvConfig,
) -> anyhow::Result<(ModelPolicy, PathBuf, Option<PathBuf>)> {
    if args.policy == PolicyKind::ImageBc {
        let Some(dir) = &args.model else {
            anyhow::bail!("--policy image-bc needs --model DIR (a folder from `llarva image-bc`)");
        };
        if args.adapter.is_some() {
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
        return Ok((ModelPolicy::image_bc(model), dir.clone(), None));
    }
    let model_dir = &crate::models::resolve(args.model.as_deref())?;
    let adapter = crate::models::resolve_adapter(model_dir, args.adapter.as_deref())?;
    let spec = PromptSpec::find(model_dir, adapter.as_deref())?;
    if spec.steps == 0 {
        anyhow::bail!(
            "the prompt spec of {} asks for n = 0 actions per answer; it must be at least 1",
            adapter.as_deref().unwrap_or(model_dir).display()
        );
    }
    let model = crate::models::load(model_dir, adapter.as_deref())?;
    let control = prompt_control(config.control).to_string();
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
    policy.keep_traces(args.save_episodes.is_some());
    Ok((policy, model_dir.clone(), adapter))
}

/// One played episode and, when asked for, what it looked like.
struct Played {
    outcome: EpisodeOutcome,
    /// The frames, one per observation (the first before any action); empty unless kept.
    frames: Vec<RgbImage>,
    /// The tool-centre-point position at each observation, metres, world frame.
    tcp_positions_m: Vec<[f64; 3]>,
}

/// Plays one episode of `task` from `seed`: reset, then ask the policy and apply its chunk one
/// action per control step until success, the task's step limit, or `max_steps`. `watch` sees
/// every observation inside a chunk (the policy was not asked about those).
fn play<P: Policy + ?Sized>(
    env: &mut Env,
    policy: &mut P,
    task: Task,
    seed: u64,
    max_steps: Option<usize>,
    keep_media: bool,
    mut watch: impl FnMut(&mut P, &Observation),
) -> Result<Played, SimError> {
    let mut frames = Vec::new();
    let mut tcp_positions_m = Vec::new();
    let mut keep = |observation: &Observation| {
        if keep_media {
            if let Some(frame) = &observation.frame {
                frames.push(frame.rgb.clone());
            }
            tcp_positions_m.push(observation.tcp.translation.to_array());
        }
    };
    let outcome = play_episode(policy, env, task, seed, max_steps, |policy, event| {
        match event {
            EpisodeEvent::Start(observation) => keep(observation),
            EpisodeEvent::Step { after, .. } => {
                keep(after);
                watch(policy, after);
            }
        }
        Ok(())
    })?;
    Ok(Played {
        outcome,
        frames,
        tcp_positions_m,
    })
}

/// Writes the GIF and the trace PNG of one played episode.
fn save_media(
    root: &Path,
    camera: &llarva_sim::Camera,
    seed_index: usize,
    episode: usize,
    played: &Played,
    stats: Option<&ModelEpisodeStats>,
) -> anyhow::Result<()> {
    let paths = media_paths(root, played.outcome.task.name(), seed_index, episode);
    save_gif(&played.frames, &paths.gif, GIF_SCALE, GIF_FPS)?;
    let Some(first) = played.frames.first() else {
        return Ok(());
    };
    let executed = executed_trace(camera, &played.tcp_positions_m)?;
    let predicted = stats
        .and_then(|s| s.first_trace.as_deref())
        .map(predicted_trace);
    save_trace_png(
        first,
        &executed,
        predicted.as_ref(),
        &paths.trace_png,
        TRACE_SCALE,
    )?;
    tracing::debug!("episode media written to {}", paths.gif.display());
    Ok(())
}

/// Runs `llarva eval`.
pub fn run(args: EvalArgs) -> anyhow::Result<()> {
    if !args.sim {
        anyhow::bail!("only simulated evaluation exists: add --sim");
    }
    let tasks = args.scene.tasks()?;
    let shard = args.shard.as_deref().map(parse_shard).transpose()?;
    if args.max_steps == Some(0) {
        anyhow::bail!("--max-steps must be at least 1");
    }
    let is_model = matches!(args.policy, PolicyKind::Model | PolicyKind::ImageBc);
    if !is_model && (args.model.is_some() || args.adapter.is_some()) {
        anyhow::bail!("--model and --adapter are read only with --policy model or image-bc");
    }
    let config = EnvConfig {
        robot: args.scene.robot()?,
        control: args.scene.control()?,
        // The model looks at frames and the media are made of them; the scripted policies
        // need neither, and physics alone is many times faster.
        render_images: is_model || args.save_episodes.is_some(),
        ..EnvConfig::default()
    };
    if let Some(max) = args.max_steps {
        for task in tasks.iter().filter(|t| t.step_limit() < max) {
            tracing::warn!(
                "--max-steps {max} is above {task}'s own limit of {} steps, which the simulator \
                 keeps",
                task.step_limit()
            );
        }
    }
    if args.jobs == 0 {
        anyhow::bail!("--jobs must be at least 1");
    }
    let (model_policy, model_dir, adapter_dir) = if is_model {
        let (policy, model, adapter) = load_model_policy(&args, &config)?;
        (Some(policy), Some(model), adapter)
    } else {
        (None, None, None)
    };
    // The grid of (task, seed, episode), in a fixed order that shards slice.
    let mut jobs = Vec::new();
    for &task in &tasks {
        for s in 0..args.seeds {
            for e in 0..args.episodes {
                jobs.push((task, s, e));
            }
        }
    }
    let jobs: Vec<_> = match shard {
        Some((i, n)) => jobs.into_iter().skip(i).step_by(n).collect(),
        None => jobs,
    };
    let to_stdout = matches!(args.json, Some(None));
    let bar = progress(jobs.len() as u64, "eval", to_stdout);
    let workers = args.jobs.min(jobs.len()).max(1);
    let mut runs = Vec::with_capacity(jobs.len());
    let mut policy_name = String::new();
    if workers == 1 {
        let (mut done, name) = play_jobs(&args, &config, model_policy, &jobs, &bar)?;
        runs.append(&mut done);
        policy_name = name;
    } else {
        // Worker w plays jobs w, w + workers, ...; the runs are put back in grid order.
        let results: Vec<anyhow::Result<(Vec<Run>, String)>> = std::thread::scope(|scope| {
            let handles: Vec<_> = (0..workers)
                .map(|w| {
                    let mine: Vec<_> = jobs.iter().copied().skip(w).step_by(workers).collect();
                    let policy = model_policy.as_ref().map(ModelPolicy::duplicate);
                    let (args, config, bar) = (&args, &config, &bar);
                    scope.spawn(move || play_jobs(args, config, policy, &mine, bar))
                })
                .collect();
            handles
                .into_iter()
                .map(|h| {
                    h.join()
                        .unwrap_or_else(|_| Err(anyhow::anyhow!("an evaluation worker panicked")))
                })
                .collect()
        });
        for result in results {
            let (mut done, name) = result?;
            runs.append(&mut done);
            policy_name = name;
        }
        let order = |r: &Run| {
            let task = Task::ALL
                .iter()
                .position(|t| *t == r.outcome.task)
                .unwrap_or(usize::MAX);
            (task, r.seed_index, r.episode)
        };
        runs.sort_by_key(order);
    }
    bar.finish_and_clear();
    if policy_name.is_empty() {
        policy_name = format!("{:?}", args.policy).to_lowercase();
    }
    let report = EvalReport {
        policy: policy_name,
        model: model_dir.as_ref().map(|m| m.display().to_string()),
        adapter: adapter_dir.as_ref().map(|a| a.display().to_string()),
        robot: config.robot.name().to_string(),
        control: config.control.name().to_string(),
        episodes: args.episodes,
        seeds: args.seeds,
        max_steps: args.max_steps,
        shards: args.shard.into_iter().collect(),
        summary: summarize(&runs),
        runs,
    };
    if let Some(path) = &args.report {
        write_markdown(&report, path)?;
    }
    if let Some(root) = &args.save_episodes {
        eprintln!("episode media written under {}", root.display());
    }
    emit(&report, args.json)
}

/// Plays `jobs` in order with one simulator and one policy; returns the runs and the policy's
/// name.
fn play_jobs(
    args: &EvalArgs,
    config: &EnvConfig,
    mut model_policy: Option<ModelPolicy>,
    jobs: &[(Task, usize, usize)],
    bar: &indicatif::ProgressBar,
) -> anyhow::Result<(Vec<Run>, String)> {
    let mut env = Env::new(config.clone()).context("building the simulator")?;
    let keep_media = args.save_episodes.is_some();
    let mut runs = Vec::with_capacity(jobs.len());
    let mut policy_name = String::new();
    for &(task, s, e) in jobs {
        bar.set_message(format!("{task} seed {s} episode {e}"));
        let scene_seed = EVAL_SEED_BASE + 10_000 * s as u64 + e as u64;
        let failed = || format!("evaluating {task} (scene seed {scene_seed})");
        let (played, stats) = match model_policy.as_mut() {
            Some(policy) => {
                policy_name = policy.name().to_string();
                let played = play(
                    &mut env,
                    policy,
                    task,
                    scene_seed,
                    args.max_steps,
                    keep_media,
                    |p, observation| p.observe(observation),
                );
                let played = match played {
                    Ok(played) => played,
                    Err(err) => {
                        let cause = policy.take_fatal().unwrap_or_else(|| err.into());
                        return Err(cause.context(failed()));
                    }
                };
                (played, Some(policy.stats().clone()))
            }
            None => {
                let mut policy = make_policy(args.policy, s);
                policy_name = policy.name().to_string();
                let played = play(
                    &mut env,
                    policy.as_mut(),
                    task,
                    scene_seed,
                    args.max_steps,
                    keep_media,
                    |_, _| {},
                )
                .with_context(failed)?;
                (played, None)
            }
        };
        tracing::info!(
            task = %task,
            scene_seed,
            success = played.outcome.success,
            steps = played.outcome.steps,
            "episode done"
        );
        if let Some(root) = &args.save_episodes {
            save_media(root, env.camera(), s, e, &played, stats.as_ref())?;
        }
        runs.push(Run {
            seed_index: s,
            episode: e,
            outcome: played.outcome,
            predictions: stats.as_ref().map_or(0, |s| s.predictions),
            parse_failures: stats.as_ref().map_or(0, |s| s.parse_failures),
        });
        bar.inc(1);
    }
    Ok((runs, policy_name))
}

/// Prints the table, or the JSON report to stdout or a file.
fn emit(report: &EvalReport, json: Option<Option<PathBuf>>) -> anyhow::Result<()> {
    match json {
        Some(Some(path)) => {
            let text = serde_json::to_string_pretty(report)?;
            write_atomic(&path, text.as_bytes())?;
            print_table(report)?;
            eprintln!("report written to {}", path.display());
        }
        Some(None) => crate::output::print(|out| {
            serde_json::to_writer_pretty(&mut *out, report)?;
            writeln!(out)
        })?,
        None => print_table(report)?,
    }
    Ok(())
}

fn write_atomic(path: &std::path::Path, bytes: &[u8]) -> anyhow::Result<()> {
    let name = path
        .file_name()
        .map_or_else(|| "report".into(), |n| n.to_string_lossy().into_owned());
    let temp = path.with_file_name(format!(".{name}.tmp-{}", std::process::id()));
    std::fs::write(&temp, bytes).with_context(|| format!("cannot write {}", temp.display()))?;
    std::fs::rename(&temp, path).with_context(|| format!("cannot write {}", path.display()))
}

fn percentile(sorted: &[f64], q: f64) -> f64 {
    if sorted.is_empty() {
        return 0.0;
    }
    let rank = (q * (sorted.len() - 1) as f64).round() as usize;
    sorted[rank.min(sorted.len() - 1)]
}

/// The table rows, in suite order, from the runs.
pub fn summarize(runs: &[Run]) -> Vec<TaskSummary> {
    let mut by_task: BTreeMap<usize, Vec<&Run>> = BTreeMap::new();
    for run in runs {
        let order = Task::ALL
            .iter()
            .position(|t| *t == run.outcome.task)
            .unwrap_or(usize::MAX);
        by_task.entry(order).or_default().push(run);
    }
    by_task
        .into_values()
        .filter_map(|runs| {
            let task = runs.first()?.outcome.task;
            let mut per_seed: BTreeMap<usize, (usize, usize)> = BTreeMap::new();
            for run in &runs {
                let entry = per_seed.entry(run.seed_index).or_default();
                entry.0 += usize::from(run.outcome.success);
                entry.1 += 1;
            }
            let per_seed_pct: Vec<f64> = per_seed
                .values()
                .map(|(ok, n)| 100.0 * *ok as f64 / *n as f64)
                .collect();
            let k = per_seed_pct.len() as f64;
            let mean = per_seed_pct.iter().sum::<f64>() / k;
            let std = if per_seed_pct.len() > 1 {
                (per_seed_pct.iter().map(|p| (p - mean).powi(2)).sum::<f64>() / (k - 1.0)).sqrt()
            } else {
                0.0
            };
            let steps: usize = runs.iter().map(|r| r.outcome.steps).sum();
            let mut per_step_ms: Vec<f64> = runs
                .iter()
                .map(|r| 1e3 * r.outcome.policy_time_s / r.outcome.steps.max(1) as f64)
                .collect();
            per_step_ms.sort_by(f64::total_cmp);
            let env_time: f64 = runs
                .iter()
                .map(|r| (r.outcome.wall_time_s - r.outcome.policy_time_s).max(0.0))
                .sum();
            Some(TaskSummary {
                task,
                episodes: runs.len(),
                success_mean_pct: mean,
                success_std_pct: std,
                per_seed_pct,
                mean_steps: steps as f64 / runs.len() as f64,
                predictions: runs.iter().map(|r| r.predictions).sum(),
                parse_failures: runs.iter().map(|r| r.parse_failures).sum(),
                policy_ms_per_step_p50: percentile(&per_step_ms, 0.5),
                policy_ms_per_step_p95: percentile(&per_step_ms, 0.95),
                env_steps_per_s: if env_time > 0.0 {
                    steps as f64 / env_time
                } else {
                    0.0
                },
            })
        })
        .collect()
}

/// The table's header cells.
const COLUMNS: [&str; 7] = [
    "task",
    "success %",
    "episodes",
    "mean steps",
    "parse fails",
    "policy ms/step p50/95",
    "env steps/s",
];

/// The line above the table: what was evaluated.
fn title(report: &EvalReport) -> String {
    format!(
        "policy {}{} on {} ({} control), {} episodes x {} seeds per task{}{}",
        report.policy,
        match (&report.model, &report.adapter) {
            (Some(m), Some(a)) => format!(" ({m} + adapter {a})"),
            (Some(m), None) => format!(" ({m})"),
            _ => String::new(),
        },
        report.robot,
        report.control,
        report.episodes,
        report.seeds,
        report
            .max_steps
            .map_or_else(String::new, |n| format!(", at most {n} steps")),
        if report.shards.is_empty() {
            String::new()
        } else {
            format!(", shards {}", report.shards.join(" "))
        }
    )
}

/// The table's cells, one row per task, then a mean row when there are several tasks. Parse
/// failures read `failures/predictions`, `-` for a policy that makes no predictions.
fn table_rows(report: &EvalReport) -> Vec<[String; 7]> {
    let mut rows: Vec<[String; 7]> = report
        .summary
        .iter()
        .map(|row| {
            [
                row.task.name().to_string(),
                format!("{:.1} ± {:.1}", row.success_mean_pct, row.success_std_pct),
                row.episodes.to_string(),
                format!("{:.1}", row.mean_steps),
                if row.predictions == 0 && row.parse_failures == 0 {
                    "-".to_string()
                } else {
                    format!("{}/{}", row.parse_failures, row.predictions)
                },
                format!(
                    "{:.3} / {:.3}",
                    row.policy_ms_per_step_p50, row.policy_ms_per_step_p95
                ),
                format!("{:.0}", row.env_steps_per_s),
            ]
        })
        .collect();
    if report.summary.len() > 1 {
        let n = report.summary.len() as f64;
        let mean = report
            .summary
            .iter()
            .map(|r| r.success_mean_pct)
            .sum::<f64>()
            / n;
        let mut last: [String; 7] = Default::default();
        last[0] = "mean".into();
        last[1] = format!("{mean:.1}");
        last[2] = report
            .summary
            .iter()
            .map(|r| r.episodes)
            .sum::<usize>()
            .to_string();
        let (fails, predictions) = report.summary.iter().fold((0, 0), |(f, p), r| {
            (f + r.parse_failures, p + r.predictions)
        });
        if predictions > 0 || fails > 0 {
            last[4] = format!("{fails}/{predictions}");
        }
        rows.push(last);
    }
    rows
}

fn print_table(report: &EvalReport) -> anyhow::Result<()> {
    const WIDTHS: [usize; 7] = [15, 16, 9, 11, 12, 21, 12];
    let line = |cells: &[String]| -> String {
        let mut text = String::new();
        for (i, (cell, width)) in cells.iter().zip(WIDTHS).enumerate() {
            if i == 0 {
                text.push_str(&format!("{cell:<width$}"));
            } else {
                text.push_str(&format!(" {cell:>width$}"));
            }
        }
        text.trim_end().to_string()
    };
    crate::output::print(|out| {
        writeln!(out, "{}", title(report))?;
        writeln!(out, "{}", line(&COLUMNS.map(String::from)))?;
        for row in table_rows(report) {
            writeln!(out, "{}", line(&row))?;
        }
        Ok(())
    })
    .context("writing the table")
}

/// The command line of this process, shell-quoted where needed, the program as `llarva`.
fn command_line() -> String {
    let quote = |arg: String| {
        let plain = !arg.is_empty()
            && arg
                .chars()
                .all(|c| c.is_ascii_alphanumeric() || "-_./=:,+@%".contains(c));
        if plain {
            arg
        } else {
            format!("'{}'", arg.replace('\'', r"'\''"))
        }
    };
    std::iter::once("llarva".to_string())
        .chain(std::env::args().skip(1).map(quote))
        .collect::<Vec<_>>()
        .join(" ")
}

/// The report as Markdown: a title, the command in a code block, then the table.
pub fn markdown(report: &EvalReport, command: &str) -> String {
    let escape = |cell: &str| cell.replace('|', "\\|");
    let mut text = format!("## {}\n\n```sh\n{command}\n```\n\n", title(report));
    text.push_str(&format!("| {} |\n", COLUMNS.join(" | ")));
    text.push_str("|:--|");
    text.push_str(&"--:|".repeat(COLUMNS.len() - 1));
    text.push('\n');
    for row in table_rows(report) {
        let cells: Vec<String> = row.iter().map(|c| escape(c)).collect();
        text.push_str(&format!("| {} |\n", cells.join(" | ")));
    }
    text
}

fn write_markdown(report: &EvalReport, path: &Path) -> anyhow::Result<()> {
    write_atomic(path, markdown(report, &command_line()).as_bytes())?;
    eprintln!("table written to {}", path.display());
    Ok(())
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
}

/// Whether two reports name the same model (or adapter) folder: the same last path component,
/// so that shards run from different working directories or machines still merge.
fn same_folder(a: &Option<String>, b: &Option<String>) -> bool {
    let name = |p: &Option<String>| {
        p.as_deref()
            .map(|p| Path::new(p).file_name().map(|n| n.to_os_string()))
    };
    name(a) == name(b)
}

/// Runs `llarva report merge`.
pub fn merge(args: MergeArgs) -> anyhow::Result<()> {
    let mut merged: Option<EvalReport> = None;
    for path in &args.reports {
        let text = std::fs::read_to_string(path)
            .with_context(|| format!("cannot read report {}", path.display()))?;
        let report: EvalReport = serde_json::from_str(&text)
            .with_context(|| format!("{} is not an eval report", path.display()))?;
        merged = Some(match merged {
            None => report,
            Some(mut acc) => {
                let same = acc.policy == report.policy
                    && same_folder(&acc.model, &report.model)
                    && same_folder(&acc.adapter, &report.adapter)
                    && acc.max_steps == report.max_steps
                    && acc.robot == report.robot
                    && acc.control == report.control
                    && acc.episodes == report.episodes
                    && acc.seeds == report.seeds;
                if !same {
                    anyhow::bail!(
                        "{} comes from another evaluation (policy, model, robot, control, episodes, \
                         seeds or step limit differ from the first report)",
                        path.display()
                    );
                }
                acc.shards.extend(report.shards);
                acc.runs.extend(report.runs);
                acc
            }
        });
    }
    let mut report = merged.context("no reports given")?;
    let mut seen = std::collections::HashSet::new();
    for run in &report.runs {
        if !seen.insert((run.outcome.task, run.seed_index, run.episode)) {
            anyhow::bail!(
                "episode {} of seed {} of {} appears in two reports: were shards given twice?",
                run.episode,
                run.seed_index,
                run.outcome.task
            );
        }
    }
    report.summary = summarize(&report.runs);
    emit(&report, args.json)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn run(seed_index: usize, episode: usize, success: bool, policy_ms: f64) -> Run {
        Run {
            seed_index,
            episode,
            outcome: EpisodeOutcome {
                task: Task::ReachTarget,
                seed: EVAL_SEED_BASE + episode as u64,
                success,
                steps: 10,
                wall_time_s: 1.0,
                policy_time_s: policy_ms * 10.0 / 1e3,
                render_time_s: 0.0,
            },
            predictions: 10,
            parse_failures: usize::from(!success),
        }
    }

    fn report(runs: Vec<Run>) -> EvalReport {
        EvalReport {
            policy: "model".into(),
            model: Some("m".into()),
            adapter: None,
            robot: "Franka".into(),
            control: "joint velocity".into(),
            episodes: 2,
            seeds: 2,
            max_steps: Some(10),
            shards: Vec::new(),
            summary: summarize(&runs),
            runs,
        }
    }

    #[test]
    fn shards_name_the_same_folder_by_its_last_component() {
        let some = |p: &str| Some(p.to_string());
        assert!(same_folder(&some("/a/b/tiny"), &some("tiny")));
        assert!(same_folder(&some("runs/tiny/"), &some("/x/tiny")));
        assert!(!same_folder(&some("tiny"), &some("small")));
        assert!(!same_folder(&some("tiny"), &None));
        assert!(same_folder(&None, &None));
    }

    #[test]
    fn the_episode_loop_matches_the_library_loop() -> anyhow::Result<()> {
        let config = EnvConfig {
            render_images: false,
            ..EnvConfig::default()
        };
        let mut env = Env::new(config.clone())?;
        for kind in [PolicyKind::Expert, PolicyKind::Random] {
            for seed in [EVAL_SEED_BASE, EVAL_SEED_BASE + 10_001] {
                let ours = play(
                    &mut env,
                    make_policy(kind, 1).as_mut(),
                    Task::ReachTarget,
                    seed,
                    None,
                    false,
                    |_, _| {},
                )?
                .outcome;
                let library = llarva_sim::evaluate(
                    make_policy(kind, 1).as_mut(),
                    &config,
                    Task::ReachTarget,
                    &[seed],
                )?;
                assert_eq!(ours.steps, library[0].steps, "{kind:?} {seed}");
                assert_eq!(ours.success, library[0].success, "{kind:?} {seed}");
            }
        }
        // --max-steps ends the episode early.
        let short = play(
            &mut env,
            make_policy(PolicyKind::Random, 0).as_mut(),
            Task::ReachTarget,
            EVAL_SEED_BASE,
            Some(3),
            true,
            |_, _| {},
        )?;
        assert_eq!(short.outcome.steps, 3);
        assert_eq!(short.tcp_positions_m.len(), 4);
        assert!(short.frames.is_empty(), "no frames without rendering");
        Ok(())
    }

    #[test]
    fn percentiles_take_the_nearest_rank() {
        let sorted: Vec<f64> = (1..=20).map(f64::from).collect();
        assert_eq!(percentile(&sorted, 0.5), 11.0);
        assert_eq!(percentile(&sorted, 0.95), 19.0);
        assert_eq!(percentile(&sorted, 0.0), 1.0);
        assert_eq!(percentile(&sorted, 1.0), 20.0);
        assert_eq!(percentile(&[], 0.5), 0.0);
        assert_eq!(percentile(&[3.0], 0.95), 3.0);
    }

    #[test]
    fn the_summary_counts_predictions_and_parse_failures() {
        let report = report(vec![
            run(0, 0, true, 1.0),
            run(0, 1, false, 2.0),
            run(1, 0, true, 3.0),
            run(1, 1, true, 4.0),
        ]);
        let row = &report.summary[0];
        assert_eq!(row.predictions, 40);
        assert_eq!(row.parse_failures, 1);
        assert_eq!(row.per_seed_pct, vec![50.0, 100.0]);
        assert_eq!(row.success_mean_pct, 75.0);
        assert!((row.policy_ms_per_step_p50 - 3.0).abs() < 1e-9);
        assert!((row.policy_ms_per_step_p95 - 4.0).abs() < 1e-9);
    }

    #[test]
    fn markdown_holds_the_command_and_the_table() {
        let report = report(vec![run(0, 0, true, 1.0), run(1, 0, false, 1.0)]);
        let text = markdown(&report, "llarva eval --sim --policy model");
        let lines: Vec<&str> = text.lines().collect();
        assert!(
            lines[0].starts_with("## policy model (m) on Franka"),
            "{text}"
        );
        assert_eq!(lines[2], "```sh");
        assert_eq!(lines[3], "llarva eval --sim --policy model");
        assert_eq!(lines[4], "```");
        assert!(lines[6].starts_with("| task | success % |"), "{text}");
        assert_eq!(lines[7], "|:--|--:|--:|--:|--:|--:|--:|");
        assert!(
            lines[8].starts_with("| reach_target | 50.0 ± 70.7 | 2 | 10.0 | 1/20 |"),
            "{text}"
        );
        assert_eq!(lines.len(), 9);
    }

    #[test]
    fn old_reports_without_the_new_fields_still_read() -> anyhow::Result<()> {
        let old = r#"{"policy": "expert", "robot": "Franka", "control": "joint velocity",
            "episodes": 1, "seeds": 1, "shards": [],
            "runs": [{"seed_index": 0, "episode": 0, "task": "reach_target", "seed": 1000000,
                      "success": true, "steps": 40, "wall_time_s": 0.1, "policy_time_s": 0.01,
                      "render_time_s": 0.0}],
            "summary": [{"task": "reach_target", "episodes": 1, "success_mean_pct": 100.0,
                         "success_std_pct": 0.0, "per_seed_pct": [100.0], "mean_steps": 40.0,
                         "policy_ms_per_step_p50": 0.25, "policy_ms_per_step_p95": 0.25,
                         "env_steps_per_s": 444.0}]}"#;
        let report: EvalReport = serde_json::from_str(old)?;
        assert_eq!(report.runs[0].parse_failures, 0);
        assert_eq!(report.summary[0].predictions, 0);
        assert_eq!(report.max_steps, None);
        assert_eq!(table_rows(&report)[0][4], "-");
        Ok(())
    }
}
