//! Evaluation reports: every episode ([`Run`]), the table computed from them
//! ([`TaskSummary`], [`summarize`]), the whole [`EvalReport`] with its plain-text and Markdown
//! tables, and [`merge`], which joins the reports of shards.
//!
//! The source of truth is the list of runs; the summary is computed from it, so shards merge
//! exactly. Reading and writing report files is the caller's business.

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

use super::grid::EVAL_SEED_BASE;
use crate::{EpisodeOutcome, Task};

fn default_first_seed() -> u64 {
    EVAL_SEED_BASE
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
    /// Answers decoded from text ([`PolicyCounts::decoded`](crate::PolicyCounts::decoded));
    /// `None` in reports from before the field.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub decoded: Option<usize>,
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
    /// Answers decoded from text over all episodes, out of which `parse_failures` failed;
    /// `None` in reports from before the field (then every prediction counts).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub decoded: Option<usize>,
    /// Keyframes that stopped short of their pose (out of reach or blocked), over all
    /// episodes; 0 outside keyframe control.
    #[serde(default)]
    pub short_keyframes: usize,
    /// Per [stage](Task::stages) of the task, in order, the percentage of episodes that
    /// reached it (a successful one reached them all), over the episodes that record their
    /// stages; empty for a task without stages or for reports from before the field.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub stages_pct: Vec<f64>,
    /// Median over episodes of the policy's time per control step, milliseconds.
    #[serde(deserialize_with = "super::episode::f64_or_null")]
    pub policy_ms_per_step_p50: f64,
    /// 95th percentile of the same.
    #[serde(deserialize_with = "super::episode::f64_or_null")]
    pub policy_ms_per_step_p95: f64,
    /// Control steps per second of the environment alone (wall time less policy time;
    /// rendering included).
    #[serde(deserialize_with = "super::episode::f64_or_null")]
    pub env_steps_per_s: f64,
}

/// The report of an evaluation: what was evaluated, every episode, and the table computed
/// from them. `llarva eval --sim --json` writes it; [`merge`](crate::merge) joins shards of one.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EvalReport {
    /// The policy's name.
    pub policy: String,
    /// The model folder, as the caller names it (the command line's `--model`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub model: Option<String>,
    /// The adapter folder, as the caller names it.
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
    /// The scene seed of episode 0 of seed index 0 (reports from before the field used
    /// [`EVAL_SEED_BASE`]).
    #[serde(default = "default_first_seed")]
    pub first_seed: u64,
    /// The step limit that overrode the tasks' own (`--max-steps`), when given.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub max_steps: Option<usize>,
    /// The shards this report covers (`i/n`), empty for a whole run.
    pub shards: Vec<String>,
    /// The grid's tasks, in its order (empty in reports from before the field: then the
    /// tasks its runs hold).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub tasks: Vec<Task>,
    /// Whether this is a merge of some of the grid's shards only ([`MergeOptions`](crate::MergeOptions)).
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub partial: bool,
    /// Every episode.
    pub runs: Vec<Run>,
    /// The table, computed from `runs`.
    pub summary: Vec<TaskSummary>,
}

impl EvalReport {
    /// The grid's tasks: [`EvalReport::tasks`], or for reports from before that field the
    /// tasks of the runs, in suite order.
    pub fn grid_tasks(&self) -> Vec<Task> {
        if !self.tasks.is_empty() {
            return self.tasks.clone();
        }
        Task::ALL
            .into_iter()
            .filter(|t| self.runs.iter().any(|r| r.outcome.task == *t))
            .collect()
    }

    /// The table computed from [`EvalReport::runs`]: what [`EvalReport::summary`] holds after
    /// [`crate::evaluate_grid`] or [`merge`](crate::merge).
    pub fn summarize(&self) -> Vec<TaskSummary> {
        summarize(&self.runs)
    }

    /// The line above the table: the policy, the robot, the control mode and the grid.
    pub fn title(&self) -> String {
        title(self)
    }

    /// The title, the column names and one row per task (then a mean row for several tasks),
    /// as aligned plain text ending in a newline.
    ///
    /// Parse failures read `failures/predictions`, `-` for a policy that makes no predictions.
    pub fn table(&self) -> String {
        text_table(self)
    }

    /// The report as Markdown: a `##` title, the command that made it in a code block (when
    /// given), then the table.
    pub fn markdown(&self, command: Option<&str>) -> String {
        markdown(self, command)
    }
}

/// The nearest-rank `q` quantile of sorted values; 0 for none.
pub(super) fn percentile(sorted: &[f64], q: f64) -> f64 {
    if sorted.is_empty() {
        return 0.0;
    }
    let rank = (q * (sorted.len() - 1) as f64).round() as usize;
    sorted[rank.min(sorted.len() - 1)]
}

/// The sum of `counts`, saturated at `usize::MAX` (counts read from a report file may be
/// anything: `report merge` must not wrap, nor panic).
fn total(counts: impl Iterator<Item = usize>) -> usize {
    counts.fold(0, usize::saturating_add)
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
            // Counts read from a report file may be anything: saturate, never wrap.
            let steps = total(runs.iter().map(|r| r.outcome.steps));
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
                predictions: total(runs.iter().map(|r| r.predictions)),
                parse_failures: total(runs.iter().map(|r| r.parse_failures)),
                decoded: runs
                    .iter()
                    .map(|r| r.decoded)
                    .try_fold(0usize, |sum, d| Some(sum.saturating_add(d?))),
                short_keyframes: total(runs.iter().map(|r| r.outcome.short_keyframes)),
                stages_pct: stages_pct(task, &runs),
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

/// Per stage of `task`, the percentage of the runs that record their stages that reached it.
fn stages_pct(task: Task, runs: &[&Run]) -> Vec<f64> {
    let reached: Vec<usize> = runs
        .iter()
        .filter_map(|r| r.outcome.stages_reached)
        .collect();
    if reached.is_empty() {
        return Vec::new();
    }
    (0..task.stages().len())
        .map(|k| 100.0 * reached.iter().filter(|&&n| n > k).count() as f64 / reached.len() as f64)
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
        "policy {}{} on {} ({} control), {} episodes x {} seeds per task{}{}{}",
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
        if report.first_seed == EVAL_SEED_BASE {
            String::new()
        } else {
            format!(" from scene seed {}", report.first_seed)
        },
        report
            .max_steps
            .map_or_else(String::new, |n| format!(", at most {n} steps")),
        if report.shards.is_empty() {
            String::new()
        } else {
            format!(", shards {}", report.shards.join(" "))
        }
    ) + &if report.partial {
        let expected = report.grid_tasks().len() * report.seeds * report.episodes;
        format!(" (PARTIAL: {} of {expected} episodes)", report.runs.len())
    } else {
        String::new()
    }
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
                match row.decoded.unwrap_or(row.predictions) {
                    // No answer was text: there was nothing to parse.
                    0 if row.parse_failures == 0 => "-".to_string(),
                    decoded => format!("{}/{decoded}", row.parse_failures),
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
        let (fails, decoded) = report.summary.iter().fold((0usize, 0usize), |(f, p), r| {
            let decoded = r.decoded.unwrap_or(r.predictions);
            (
                r.parse_failures.saturating_add(f),
                decoded.saturating_add(p),
            )
        });
        if decoded > 0 || fails > 0 {
            last[4] = format!("{fails}/{decoded}");
        }
        rows.push(last);
    }
    rows
}

/// The title, the header and the rows as aligned plain text, one line each.
fn text_table(report: &EvalReport) -> String {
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
    let mut text = format!("{}\n{}\n", title(report), line(&COLUMNS.map(String::from)));
    for row in table_rows(report) {
        text.push_str(&line(&row));
        text.push('\n');
    }
    for note in [short_keyframes_note(report), stages_note(report)]
        .into_iter()
        .flatten()
    {
        text.push_str(&note);
        text.push('\n');
    }
    text
}

/// A line giving, per task with stages, how many episodes reached each (where failures
/// stopped), when the runs record them.
fn stages_note(report: &EvalReport) -> Option<String> {
    let tasks: Vec<String> = report
        .summary
        .iter()
        .filter(|r| !r.stages_pct.is_empty())
        .map(|r| {
            let stages: Vec<String> = r
                .task
                .stages()
                .iter()
                .zip(&r.stages_pct)
                .map(|(name, pct)| format!("{name} {pct:.0}"))
                .collect();
            format!("{} {}", r.task.name(), stages.join(", "))
        })
        .collect();
    (!tasks.is_empty()).then(|| format!("stages reached, % of episodes: {}", tasks.join("; ")))
}

/// A line naming, per task, the keyframes that stopped short of their pose, when any did.
fn short_keyframes_note(report: &EvalReport) -> Option<String> {
    let short: Vec<String> = report
        .summary
        .iter()
        .filter(|r| r.short_keyframes > 0)
        .map(|r| {
            let keyframes = r.mean_steps * r.episodes as f64;
            format!(
                "{} {} of {:.0}",
                r.task.name(),
                r.short_keyframes,
                keyframes
            )
        })
        .collect();
    (!short.is_empty()).then(|| {
        format!(
            "keyframes short of their pose (out of reach or blocked): {}",
            short.join(", ")
        )
    })
}

/// The report as Markdown: a title, the command in a code block when given, then the table.
fn markdown(report: &EvalReport, command: Option<&str>) -> String {
    let escape = |cell: &str| cell.replace('|', "\\|");
    let mut text = format!("## {}\n\n", title(report));
    if let Some(command) = command {
        text.push_str(&format!("```sh\n{command}\n```\n\n"));
    }
    text.push_str(&format!("| {} |\n", COLUMNS.join(" | ")));
    text.push_str("|:--|");
    text.push_str(&"--:|".repeat(COLUMNS.len() - 1));
    text.push('\n');
    for row in table_rows(report) {
        let cells: Vec<String> = row.iter().map(|c| escape(c)).collect();
        text.push_str(&format!("| {} |\n", cells.join(" | ")));
    }
    for note in [short_keyframes_note(report), stages_note(report)]
        .into_iter()
        .flatten()
    {
        text.push_str(&format!("\n{note}\n"));
    }
    text
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::eval::merge::{merge, merge_with, same_folder, MergeOptions};
    use crate::SimError;

    fn run(seed_index: usize, episode: usize, success: bool, policy_ms: f64) -> Run {
        Run {
            seed_index,
            episode,
            outcome: EpisodeOutcome {
                task: Task::ReachTarget,
                seed: EVAL_SEED_BASE + crate::SEED_STRIDE * seed_index as u64 + episode as u64,
                success,
                steps: 10,
                ticks: 10,
                short_keyframes: usize::from(!success),
                stages_reached: None,
                wall_time_s: 1.0,
                policy_time_s: policy_ms * 10.0 / 1e3,
                render_time_s: 0.0,
            },
            predictions: 10,
            parse_failures: usize::from(!success),
            decoded: Some(10),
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
            first_seed: EVAL_SEED_BASE,
            max_steps: Some(10),
            shards: Vec::new(),
            tasks: vec![Task::ReachTarget],
            partial: false,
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
        assert_eq!(row.short_keyframes, 1);
        assert!(report.table().contains(
            "keyframes short of their pose (out of reach or blocked): reach_target 1 of 40"
        ));
        assert_eq!(row.decoded, Some(40));
        assert!(report.table().contains("1/40"));
        // A policy whose answers are never text (the keyframe network) has nothing to parse.
        let printed: Vec<Run> = (0..2)
            .map(|e| Run {
                parse_failures: 0,
                decoded: Some(0),
                ..run(0, e, true, 1.0)
            })
            .collect();
        let table = super::tests::report(printed).table();
        assert!(!table.contains("0/20"), "{table}");
    }

    #[test]
    fn the_summary_counts_how_far_episodes_got() {
        let staged = |episode: usize, success: bool, stages: Option<usize>| {
            let mut r = run(0, episode, success, 1.0);
            r.outcome.task = Task::PutInDrawer;
            r.outcome.stages_reached = stages;
            r
        };
        let staged_report = report(vec![
            staged(0, true, Some(2)),
            staged(1, false, Some(1)),
            staged(2, false, Some(0)),
            staged(3, false, Some(1)),
            // From before the field: left out of the percentages.
            staged(4, false, None),
        ]);
        assert_eq!(staged_report.summary[0].stages_pct, vec![75.0, 25.0]);
        assert!(
            staged_report.table().contains(
                "stages reached, % of episodes: put_in_drawer drawer open 75, block held 25"
            ),
            "{}",
            staged_report.table()
        );
        // Reports without stages say nothing of them, and read back without the field.
        let old = report(vec![run(0, 0, true, 1.0)]);
        assert!(old.summary[0].stages_pct.is_empty());
        assert!(!old.table().contains("stages reached"));
        let json = serde_json::to_string(&old).unwrap();
        assert!(!json.contains("stages"), "{json}");
    }

    #[test]
    fn markdown_holds_the_command_and_the_table() {
        let report = report(vec![run(0, 0, true, 1.0), run(1, 0, false, 1.0)]);
        let text = report.markdown(Some("llarva eval --sim --policy model"));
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
        // The failed run stopped one keyframe short: a note under the table says so.
        assert_eq!(lines.len(), 11, "{text}");
        assert!(
            lines[10].starts_with("keyframes short of their pose"),
            "{text}"
        );
        // Without a command, no code block; the plain table has the same rows.
        let bare = report.markdown(None);
        assert!(
            bare.lines()
                .nth(2)
                .is_some_and(|l| l.starts_with("| task |")),
            "{bare}"
        );
        let table = report.table();
        assert_eq!(table.lines().count(), 4, "{table}");
        assert!(
            table
                .lines()
                .nth(2)
                .is_some_and(|l| l.starts_with("reach_target")),
            "{table}"
        );
    }

    #[test]
    fn old_reports_without_the_new_fields_still_read() -> Result<(), serde_json::Error> {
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
        assert_eq!(report.first_seed, EVAL_SEED_BASE);
        assert_eq!(table_rows(&report)[0][4], "-");
        Ok(())
    }

    #[test]
    fn merging_joins_shards_and_refuses_strangers_and_doubles() {
        let a = report(vec![run(0, 0, true, 1.0), run(1, 0, true, 1.0)]);
        let b = report(vec![run(0, 1, false, 1.0), run(1, 1, true, 1.0)]);
        let merged = merge([a.clone(), b.clone()]).unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(merged.runs.len(), 4);
        assert_eq!(merged.summary[0].per_seed_pct, vec![50.0, 100.0]);
        let twice = merge([a.clone(), a.clone()]).unwrap_err();
        assert!(twice.to_string().contains("two reports"), "{twice}");
        let other = EvalReport { first_seed: 7, ..b };
        let err = merge([a, other]).unwrap_err();
        assert!(
            matches!(
                err,
                SimError::ReportMismatch {
                    index: 1,
                    field: "first seed"
                }
            ),
            "{err}"
        );
        assert!(matches!(merge([]), Err(SimError::NoReports)));
    }

    /// Issue 42: a step count of 2^64-1 in a shard's file wrapped the merged sums (a panic
    /// in a debug build), and a seed index that large overflowed its scene seed.
    #[test]
    fn a_merge_saturates_counts_read_from_files_and_never_wraps() {
        let mut a = report(vec![run(0, 0, true, 1.0), run(1, 0, true, 1.0)]);
        let b = report(vec![run(0, 1, false, 1.0), run(1, 1, true, 1.0)]);
        for r in &mut a.runs {
            r.outcome.steps = usize::MAX;
            r.predictions = usize::MAX;
            r.parse_failures = usize::MAX;
            r.decoded = Some(usize::MAX);
        }
        let merged = merge([a.clone(), b.clone()]).unwrap_or_else(|e| panic!("{e}"));
        let row = &merged.summary[0];
        assert_eq!(
            (row.predictions, row.parse_failures),
            (usize::MAX, usize::MAX)
        );
        assert_eq!(row.decoded, Some(usize::MAX));
        assert!(
            row.mean_steps.is_finite() && row.mean_steps > 1e18,
            "{}",
            row.mean_steps
        );
        assert!(merged.markdown(None).contains(&usize::MAX.to_string()));
        let mut far = b;
        far.runs[0].seed_index = usize::MAX;
        let err = merge([a, far]).unwrap_err();
        assert!(matches!(err, SimError::MergeInvalid(_)), "{err}");
    }

    #[test]
    fn a_merge_must_cover_its_grid_unless_partial_is_allowed() {
        let shard = |i: usize, runs| EvalReport {
            shards: vec![format!("{i}/2")],
            ..report(runs)
        };
        let a = shard(0, vec![run(0, 0, true, 1.0), run(1, 0, true, 1.0)]);
        let b = shard(1, vec![run(0, 1, false, 1.0), run(1, 1, true, 1.0)]);
        assert!(merge([a.clone(), b.clone()]).is_ok_and(|m| !m.partial));
        // One shard of two.
        let err = merge([a.clone()]).unwrap_err();
        assert!(
            matches!(
                err,
                SimError::MergeIncomplete {
                    found: 2,
                    expected: 4,
                    ..
                }
            ),
            "{err}"
        );
        let partial = merge_with(
            [a.clone()],
            MergeOptions {
                allow_partial: true,
            },
        )
        .unwrap_or_else(|e| panic!("{e}"));
        assert!(partial.partial);
        assert!(
            partial.table().contains("PARTIAL: 2 of 4 episodes"),
            "{}",
            partial.table()
        );
        // Labels that are not i/n of one n.
        let five_of_two = EvalReport {
            shards: vec!["5/2".into()],
            ..b.clone()
        };
        assert!(matches!(
            merge([a.clone(), five_of_two]),
            Err(SimError::BadShard(_))
        ));
        let of_three = EvalReport {
            shards: vec!["1/3".into()],
            ..b.clone()
        };
        assert!(matches!(
            merge([a.clone(), of_three]),
            Err(SimError::MergeInvalid(_))
        ));
        // An episode outside the grid, and one whose scene is not the grid's.
        let outside = shard(1, vec![run(0, 1, true, 1.0), run(1, 5, true, 1.0)]);
        assert!(matches!(
            merge([a.clone(), outside]),
            Err(SimError::MergeInvalid(_))
        ));
        let mut moved = b.clone();
        moved.runs[0].outcome.seed += 1;
        assert!(matches!(
            merge([a.clone(), moved]),
            Err(SimError::MergeInvalid(_))
        ));
        // Shards of other tasks.
        let other_tasks = EvalReport {
            tasks: vec![Task::Destack],
            ..b
        };
        assert!(matches!(
            merge([a, other_tasks]),
            Err(SimError::ReportMismatch { field: "tasks", .. })
        ));
    }

    #[test]
    fn a_report_with_non_finite_figures_reads_back_and_merges() {
        let mut runs = vec![
            run(0, 0, true, 1.0),
            run(0, 1, true, 1.0),
            run(1, 0, true, 1.0),
            run(1, 1, true, 1.0),
        ];
        runs[0].outcome.wall_time_s = f64::INFINITY;
        let report = report(runs);
        // JSON has no infinity: serde_json writes null, which must read back.
        let text = serde_json::to_string(&report).unwrap_or_else(|e| panic!("{e}"));
        assert!(text.contains("null"), "{text}");
        let back: EvalReport = serde_json::from_str(&text).unwrap_or_else(|e| panic!("{e}"));
        assert!(back.runs[0].outcome.wall_time_s.is_nan());
        assert!(merge([back]).is_ok());
    }
}
