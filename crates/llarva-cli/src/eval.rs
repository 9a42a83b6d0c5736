//! `llarva eval --sim` and `llarva report merge`: success rates in the paper's style.
//!
//! Episode `e` of seed `s` plays the scene with seed `EVAL_SEED_BASE + 10_000 s + e`, so that
//! evaluation scenes never overlap the demo seeds (which start at 0), and a policy's own
//! randomness is seeded with `s`. The report's source of truth is the list of episode
//! outcomes; the summary is computed from it, so shards merge exactly.

use std::collections::BTreeMap;
use std::path::PathBuf;

use anyhow::Context;
use clap::{Args, ValueEnum};
use llarva_sim::{evaluate, EnvConfig, EpisodeOutcome, ExpertPolicy, Policy, RandomPolicy, Task};
use serde::{Deserialize, Serialize};

use crate::sim_args::{progress, SceneArgs};

/// The first scene seed of evaluation episodes.
pub const EVAL_SEED_BASE: u64 = 1_000_000;

/// Which policy acts.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum PolicyKind {
    /// The scripted keyframe expert (an upper bound).
    Expert,
    /// Uniformly random commands (a lower bound).
    Random,
}

/// Evaluate a policy in the simulator: success rate per task, mean ± std over seeds.
#[derive(Debug, Args)]
pub struct EvalArgs {
    /// Evaluate in the simulator (the only backend).
    #[arg(long)]
    sim: bool,
    #[command(flatten)]
    scene: SceneArgs,
    /// The policy.
    #[arg(long, value_enum, default_value = "expert")]
    policy: PolicyKind,
    /// Episodes per task and seed.
    #[arg(long, default_value_t = 25)]
    episodes: usize,
    /// Seeds; the table shows the mean and spread over them.
    #[arg(long, default_value_t = 5)]
    seeds: usize,
    /// Run only shard i of n (`i/n`, from 0): every n-th episode, starting at the i-th.
    #[arg(long, value_name = "I/N")]
    shard: Option<String>,
    /// Write the report as JSON: to PATH, or to stdout instead of the table.
    #[arg(long, value_name = "PATH", num_args = 0..=1)]
    json: Option<Option<PathBuf>>,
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
    /// Median over episodes of the policy's time per control step, milliseconds.
    pub policy_ms_per_step_p50: f64,
    /// 95th percentile of the same.
    pub policy_ms_per_step_p95: f64,
    /// Control steps per second of the environment alone (wall time less policy time).
    pub env_steps_per_s: f64,
}

/// What `llarva eval --sim` writes with `--json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EvalReport {
    /// The policy's name.
    pub policy: String,
    /// The robot.
    pub robot: String,
    /// The control mode.
    pub control: String,
    /// Episodes per task and seed asked for.
    pub episodes: usize,
    /// Seeds asked for.
    pub seeds: usize,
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

fn make_policy(kind: PolicyKind, seed_index: usize) -> Box<dyn Policy> {
    match kind {
        PolicyKind::Expert => Box::new(ExpertPolicy::new()),
        PolicyKind::Random => Box::new(RandomPolicy::new(seed_index as u64, 0.5)),
    }
}

/// Runs `llarva eval`.
pub fn run(args: EvalArgs) -> anyhow::Result<()> {
    if !args.sim {
        anyhow::bail!("only simulated evaluation exists: add --sim");
    }
    let tasks = args.scene.tasks()?;
    let shard = args.shard.as_deref().map(parse_shard).transpose()?;
    let config = EnvConfig {
        robot: args.scene.robot()?,
        control: args.scene.control()?,
        // Neither scripted policy looks at images.
        render_images: false,
        ..EnvConfig::default()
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
    let mut runs = Vec::with_capacity(jobs.len());
    let mut policy_name = String::new();
    for (task, s, e) in jobs {
        let mut policy = make_policy(args.policy, s);
        policy_name = policy.name().to_string();
        bar.set_message(format!("{task} seed {s} episode {e}"));
        let scene_seed = EVAL_SEED_BASE + 10_000 * s as u64 + e as u64;
        let mut outcomes = evaluate(policy.as_mut(), &config, task, &[scene_seed])
            .with_context(|| format!("evaluating {task} (scene seed {scene_seed})"))?;
        if let Some(outcome) = outcomes.pop() {
            runs.push(Run {
                seed_index: s,
                episode: e,
                outcome,
            });
        }
        bar.inc(1);
    }
    bar.finish_and_clear();
    if policy_name.is_empty() {
        policy_name = format!("{:?}", args.policy).to_lowercase();
    }
    let report = EvalReport {
        policy: policy_name,
        robot: config.robot.name().to_string(),
        control: config.control.name().to_string(),
        episodes: args.episodes,
        seeds: args.seeds,
        shards: args.shard.into_iter().collect(),
        summary: summarize(&runs),
        runs,
    };
    emit(&report, args.json)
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

fn print_table(report: &EvalReport) -> anyhow::Result<()> {
    crate::output::print(|out| {
        writeln!(
            out,
            "policy {} on {} ({} control), {} episodes x {} seeds per task{}",
            report.policy,
            report.robot,
            report.control,
            report.episodes,
            report.seeds,
            if report.shards.is_empty() {
                String::new()
            } else {
                format!(", shards {}", report.shards.join(" "))
            }
        )?;
        writeln!(
            out,
            "{:<15} {:>16} {:>9} {:>11} {:>21} {:>12}",
            "task", "success %", "episodes", "mean steps", "policy ms/step p50/95", "env steps/s"
        )?;
        for row in &report.summary {
            writeln!(
                out,
                "{:<15} {:>16} {:>9} {:>11.1} {:>21} {:>12.0}",
                row.task.name(),
                format!("{:.1} ± {:.1}", row.success_mean_pct, row.success_std_pct),
                row.episodes,
                row.mean_steps,
                format!(
                    "{:.3} / {:.3}",
                    row.policy_ms_per_step_p50, row.policy_ms_per_step_p95
                ),
                row.env_steps_per_s
            )?;
        }
        if report.summary.len() > 1 {
            let n = report.summary.len() as f64;
            let mean = report
                .summary
                .iter()
                .map(|r| r.success_mean_pct)
                .sum::<f64>()
                / n;
            writeln!(out, "{:<15} {:>16}", "mean", format!("{mean:.1}"))?;
        }
        Ok(())
    })
    .context("writing the table")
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
                    && acc.robot == report.robot
                    && acc.control == report.control
                    && acc.episodes == report.episodes
                    && acc.seeds == report.seeds;
                if !same {
                    anyhow::bail!(
                        "{} comes from another evaluation (policy, robot, control, episodes or \
                         seeds differ from the first report)",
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
