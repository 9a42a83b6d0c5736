//! Joining the reports of an evaluation's shards ([`merge_with`]), from memory or from the
//! JSON files `llarva eval --sim --shard i/n --json FILE` wrote ([`merge_files`]).
use std::collections::HashSet;
use std::io::Read;
use std::path::{Path, PathBuf};

use super::report::{summarize, EvalReport};
use crate::SimError;

/// The largest report file [`read_report`] reads, bytes (a full grid's report with every
/// episode is a few megabytes).
pub const MAX_REPORT_BYTES: u64 = 256 << 20;

/// Reads an evaluation report written as JSON (`llarva eval --sim --json FILE`), a regular
/// file of at most [`MAX_REPORT_BYTES`].
///
/// # Errors
/// [`SimError::Io`] when the file cannot be read; [`SimError::ReportFile`] when it is not a
/// report.
pub fn read_report(path: &Path) -> Result<EvalReport, SimError> {
    let io = |source| SimError::Io {
        action: "read report",
        path: path.to_path_buf(),
        source,
    };
    // Only a regular file of at most MAX_REPORT_BYTES is read: a FIFO would block the open,
    // a device never end.
    let metadata = std::fs::metadata(path).map_err(io)?;
    if !metadata.is_file() {
        return Err(io(std::io::Error::new(
            std::io::ErrorKind::InvalidInput,
            "not a regular file (a folder, FIFO or device): a report is a JSON file",
        )));
    }
    if metadata.len() > MAX_REPORT_BYTES {
        return Err(io(std::io::Error::new(
            std::io::ErrorKind::InvalidData,
            format!(
                "{} bytes, over the {MAX_REPORT_BYTES} bytes a report may have",
                metadata.len()
            ),
        )));
    }
    let mut text = String::new();
    std::fs::File::open(path)
        .and_then(|file| std::io::Read::take(file, MAX_REPORT_BYTES + 1).read_to_string(&mut text))
        .map_err(io)?;
    serde_json::from_str(&text).map_err(|source| SimError::ReportFile {
        path: path.to_path_buf(),
        source,
    })
}

/// Reads the shard reports in `paths` and joins them ([`merge_with`]).
///
/// # Errors
/// As [`read_report`] for each file; as [`merge_with`], a report that does not fit the first
/// as [`SimError::MergeFile`] naming its file.
pub fn merge_files(paths: &[PathBuf], options: MergeOptions) -> Result<EvalReport, SimError> {
    let reports = paths
        .iter()
        .map(|p| read_report(p))
        .collect::<Result<Vec<_>, _>>()?;
    merge_with(reports, options).map_err(|err| match &err {
        SimError::ReportMismatch { index, .. } if *index < paths.len() => SimError::MergeFile {
            path: paths[*index].clone(),
            source: Box::new(err),
        },
        _ => err,
    })
}

/// Whether two reports name the same model (or adapter) folder: the same last path component,
/// so that shards run from different working directories or machines still merge.
pub(crate) fn same_folder(a: &Option<String>, b: &Option<String>) -> bool {
    let name = |p: &Option<String>| {
        p.as_deref()
            .map(|p| Path::new(p).file_name().map(|n| n.to_os_string()))
    };
    name(a) == name(b)
}

/// How [`merge_with`] joins reports.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct MergeOptions {
    /// Merge reports that do not cover their grid (a shard still running, say); the merged
    /// report is marked [`EvalReport::partial`] and its title says how many episodes it holds.
    pub allow_partial: bool,
}

/// Joins the reports of shards of one evaluation into one report, its summary recomputed:
/// [`merge_with`] with no partial merges.
///
/// # Errors
/// As [`merge_with`].
pub fn merge(reports: impl IntoIterator<Item = EvalReport>) -> Result<EvalReport, SimError> {
    merge_with(reports, MergeOptions::default())
}

/// Joins the reports of shards of one evaluation into one report, its summary recomputed.
/// The reports must be shards of one grid: the same settings, shard labels `i/n` of one `n`,
/// every episode inside the grid (its task, seed index, episode index and scene seed), none
/// twice, and, unless [`MergeOptions::allow_partial`], every episode of the grid present.
///
/// # Errors
/// [`SimError::NoReports`] for none; [`SimError::ReportMismatch`] when a report comes from
/// another evaluation (policy, model or adapter folder by its last component, robot, control,
/// tasks, episodes, seeds, first seed or step limit differ from the first report's);
/// [`SimError::MergeInvalid`] for a bad shard label or an episode outside the grid;
/// [`SimError::DuplicateEpisode`] when an episode appears twice (a shard given twice);
/// [`SimError::MergeIncomplete`] when episodes are missing and partial merges are not allowed.
pub fn merge_with(
    reports: impl IntoIterator<Item = EvalReport>,
    options: MergeOptions,
) -> Result<EvalReport, SimError> {
    let mut merged: Option<EvalReport> = None;
    for (index, report) in reports.into_iter().enumerate() {
        let Some(acc) = merged.as_mut() else {
            merged = Some(report);
            continue;
        };
        let same_tasks =
            acc.tasks.is_empty() || report.tasks.is_empty() || acc.tasks == report.tasks;
        let differs = [
            ("policy", acc.policy == report.policy),
            ("model", same_folder(&acc.model, &report.model)),
            ("adapter", same_folder(&acc.adapter, &report.adapter)),
            ("step limit", acc.max_steps == report.max_steps),
            ("robot", acc.robot == report.robot),
            ("control", acc.control == report.control),
            ("tasks", same_tasks),
            ("episodes", acc.episodes == report.episodes),
            ("seeds", acc.seeds == report.seeds),
            ("first seed", acc.first_seed == report.first_seed),
        ]
        .into_iter()
        .find(|(_, same)| !same);
        if let Some((field, _)) = differs {
            return Err(SimError::ReportMismatch { index, field });
        }
        if acc.tasks.is_empty() {
            acc.tasks = report.tasks;
        }
        acc.shards.extend(report.shards);
        acc.runs.extend(report.runs);
    }
    let mut report = merged.ok_or(SimError::NoReports)?;
    let mut counts = HashSet::new();
    let mut labels = HashSet::new();
    for label in &report.shards {
        let shard: super::grid::Shard = label.parse()?;
        counts.insert(shard.count());
        if !labels.insert(shard.index()) {
            return Err(SimError::MergeInvalid(format!(
                "shard {label} is given twice"
            )));
        }
    }
    if counts.len() > 1 {
        return Err(SimError::MergeInvalid(format!(
            "the shards {} split the grid in different numbers of parts",
            report.shards.join(" ")
        )));
    }
    let tasks = report.grid_tasks();
    let mut seen = HashSet::new();
    for run in &report.runs {
        let task = run.outcome.task;
        // Checked: a report file's numbers may be anything, and a wrapped sum could match.
        let scene = super::grid::SEED_STRIDE
            .checked_mul(run.seed_index as u64)
            .and_then(|s| s.checked_add(report.first_seed))
            .and_then(|s| s.checked_add(run.episode as u64));
        if !tasks.contains(&task)
            || run.seed_index >= report.seeds
            || run.episode >= report.episodes
            || scene != Some(run.outcome.seed)
        {
            return Err(SimError::MergeInvalid(format!(
                "episode {} of seed {} of {task} (scene seed {}) is not in the grid of {} \
                 episodes x {} seeds from scene seed {}",
                run.episode,
                run.seed_index,
                run.outcome.seed,
                report.episodes,
                report.seeds,
                report.first_seed
            )));
        }
        if !seen.insert((task, run.seed_index, run.episode)) {
            return Err(SimError::DuplicateEpisode {
                task,
                seed_index: run.seed_index,
                episode: run.episode,
            });
        }
    }
    let expected = (tasks.len())
        .saturating_mul(report.seeds)
        .saturating_mul(report.episodes);
    if seen.len() < expected {
        if !options.allow_partial {
            let missing = tasks
                .iter()
                .flat_map(|&t| {
                    (0..report.seeds)
                        .flat_map(move |s| (0..report.episodes).map(move |e| (t, s, e)))
                })
                .find(|key| !seen.contains(key))
                .map_or_else(String::new, |(t, s, e)| {
                    format!("episode {e} of seed {s} of {t}")
                });
            return Err(SimError::MergeIncomplete {
                found: seen.len(),
                expected,
                missing,
            });
        }
        report.partial = true;
    }
    report.shards.sort();
    report.summary = summarize(&report.runs);
    Ok(report)
}
