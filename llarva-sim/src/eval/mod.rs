//! Evaluation: the one episode loop ([`play_episode`], [`evaluate`]), the grid of tasks x seeds
//! x episodes with its seed scheme and shards ([`EvalGrid`]), the workers that play a grid
//! ([`evaluate_grid`]), the report with its tables and merging ([`EvalReport`], [`merge`]), and
//! the open-loop keyframe probe ([`probe_keyframes`]).
//!
//! A policy's own randomness is seeded with the seed index, and the scenes come from the grid's
//! seed scheme: the same scenes for every policy, so tables compare. The report does not depend
//! on the number of workers. Writing files, progress bars and media are the caller's; the
//! callback of [`evaluate_grid_with`] sees each episode as it finishes, to do them.

mod episode;
mod grid;
mod merge;
mod probe;
mod report;

use std::sync::atomic::{AtomicBool, Ordering};

pub use episode::{evaluate, play_episode, success_rate, EpisodeEvent, EpisodeOutcome};
pub use grid::{EvalGrid, EvalJob, Shard, EVAL_SEED_BASE, MAX_GRID_EPISODES, SEED_STRIDE};
pub use merge::{merge, merge_files, merge_with, read_report, MergeOptions, MAX_REPORT_BYTES};
pub use probe::{
    probe_keyframes, probe_keyframes_with, KeyframeError, ProbeOptions, ProbeReport, ProbeSummary,
};
pub use report::{summarize, EvalReport, Run, TaskSummary};

use crate::{Env, EnvConfig, Observation, Policy, SimError};

/// How [`evaluate_grid`] plays its episodes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct EvalOptions {
    /// End each episode after at most this many actions: control steps, or keyframes in
    /// keyframe control (the task's own limit still applies); `None` for the task's limit.
    /// Must be at least 1.
    pub max_steps: Option<usize>,
    /// Episodes played at once, each worker with its own environment and its own policies.
    /// The report does not depend on it. At least 1.
    pub workers: usize,
    /// Whether each [`PlayedEpisode`] keeps its frames and tool-centre-point positions.
    pub keep_media: bool,
}

impl Default for EvalOptions {
    /// The tasks' step limits, one worker, no media.
    fn default() -> Self {
        EvalOptions {
            max_steps: None,
            workers: 1,
            keep_media: false,
        }
    }
}

/// One finished episode of a grid, as the callback of [`evaluate_grid_with`] sees it.
#[derive(Debug, Clone)]
pub struct PlayedEpisode {
    /// Where it sits in the grid.
    pub job: EvalJob,
    /// Its row in the report.
    pub run: Run,
    /// The frames, one per observation (the first before any action); empty unless
    /// [`EvalOptions::keep_media`] is set and the environment renders.
    pub frames: Vec<image::RgbImage>,
    /// The tool-centre-point position at each observation, metres, world frame; empty unless
    /// [`EvalOptions::keep_media`] is set.
    pub tcp_positions_m: Vec<[f64; 3]>,
}

/// Plays every episode of `grid`'s shard in `config`'s environment, each with a fresh policy
/// from `make_policy(seed_index)`, and reports them.
///
/// ```
/// use llarva_sim::{evaluate_grid, EnvConfig, EvalGrid, EvalOptions, ExpertPolicy, Task};
///
/// let grid = EvalGrid { episodes: 2, seeds: 1, ..EvalGrid::new(vec![Task::ReachTarget]) };
/// let config = EnvConfig { render_images: false, ..EnvConfig::default() };
/// let report = evaluate_grid(&grid, &config, |_| ExpertPolicy::new(), &EvalOptions::default())?;
/// assert_eq!(report.runs.len(), 2);
/// assert_eq!(report.summary[0].success_mean_pct, 100.0);
/// # Ok::<(), llarva_sim::SimError>(())
/// ```
///
/// # Errors
/// An absurd grid or options ([`EvalGrid::total`], zero workers or steps); otherwise the first
/// failing episode's error, as [`SimError::Episode`] naming its task and scene seed.
pub fn evaluate_grid<P, F>(
    grid: &EvalGrid,
    config: &EnvConfig,
    make_policy: F,
    options: &EvalOptions,
) -> Result<EvalReport, SimError>
where
    P: Policy,
    F: Fn(usize) -> P + Sync,
{
    evaluate_grid_with(grid, config, make_policy, options, |_, _, _| Ok(()))
}

/// [`evaluate_grid`], calling `on_episode` after each episode with the episode, the policy
/// that played it and the environment it played in (for the camera), from the worker that
/// played it: to save media, count progress or read a policy's own statistics.
///
/// # Errors
/// As [`evaluate_grid`]; an error of `on_episode` stops the evaluation too.
pub fn evaluate_grid_with<P, F, V>(
    grid: &EvalGrid,
    config: &EnvConfig,
    make_policy: F,
    options: &EvalOptions,
    on_episode: V,
) -> Result<EvalReport, SimError>
where
    P: Policy,
    F: Fn(usize) -> P + Sync,
    V: Fn(&PlayedEpisode, &P, &Env) -> Result<(), SimError> + Sync,
{
    let len = grid.len()?;
    if options.max_steps == Some(0) {
        return Err(SimError::OutOfRange {
            what: "step limit",
            range: "[1, inf)",
            value: 0.0,
        });
    }
    if options.workers == 0 {
        return Err(SimError::OutOfRange {
            what: "workers",
            range: "[1, inf)",
            value: 0.0,
        });
    }
    let workers = options.workers.min(len).max(1);
    let stop = AtomicBool::new(false);
    let worker = |w: usize| {
        let result = play_worker(
            grid,
            config,
            &make_policy,
            options,
            &on_episode,
            (w..len).step_by(workers),
            &stop,
        );
        if result.is_err() {
            stop.store(true, Ordering::Relaxed);
        }
        result
    };
    let results: Vec<Result<Vec<(usize, Run)>, SimError>> = if workers == 1 {
        vec![worker(0)]
    } else {
        std::thread::scope(|scope| {
            let handles: Vec<_> = (0..workers)
                .map(|w| {
                    let worker = &worker;
                    scope.spawn(move || worker(w))
                })
                .collect();
            handles
                .into_iter()
                .map(|h| {
                    h.join()
                        .unwrap_or(Err(SimError::EpisodeState("an evaluation worker panicked")))
                })
                .collect()
        })
    };
    let mut indexed = Vec::new();
    for result in results {
        indexed.extend(result?);
    }
    // Back in grid order, whatever worker played what.
    indexed.sort_by_key(|(i, _)| *i);
    let runs: Vec<Run> = indexed.into_iter().map(|(_, run)| run).collect();
    let policy = make_policy(0).name().to_owned();
    Ok(EvalReport {
        policy,
        model: None,
        adapter: None,
        robot: config.robot.name().to_string(),
        control: config.control.name().to_string(),
        episodes: grid.episodes,
        seeds: grid.seeds,
        first_seed: grid.first_seed,
        max_steps: options.max_steps,
        shards: grid.shard.iter().map(ToString::to_string).collect(),
        tasks: grid.tasks.clone(),
        partial: false,
        summary: summarize(&runs),
        runs,
    })
}

/// Plays the shard's jobs `indices` in order with one environment; returns each run with its
/// index in the shard.
fn play_worker<P, F, V>(
    grid: &EvalGrid,
    config: &EnvConfig,
    make_policy: &F,
    options: &EvalOptions,
    on_episode: &V,
    indices: impl Iterator<Item = usize>,
    stop: &AtomicBool,
) -> Result<Vec<(usize, Run)>, SimError>
where
    P: Policy,
    F: Fn(usize) -> P + Sync,
    V: Fn(&PlayedEpisode, &P, &Env) -> Result<(), SimError> + Sync,
{
    let mut env = Env::new(config.clone())?;
    let mut runs = Vec::new();
    for index in indices {
        if stop.load(Ordering::Relaxed) {
            break;
        }
        let Some(job) = grid.job(index) else {
            break;
        };
        let failed = |source: SimError| SimError::Episode {
            task: job.task,
            scene_seed: job.scene_seed,
            source: Box::new(source),
        };
        let mut policy = make_policy(job.seed_index);
        let mut frames = Vec::new();
        let mut tcp_positions_m = Vec::new();
        let mut keep = |observation: &Observation| {
            if options.keep_media {
                if let Some(frame) = &observation.frame {
                    frames.push(frame.rgb.clone());
                }
                tcp_positions_m.push(observation.tcp.translation.to_array());
            }
        };
        let outcome = play_episode(
            &mut policy,
            &mut env,
            job.task,
            job.scene_seed,
            options.max_steps,
            |_, event| {
                match event {
                    EpisodeEvent::Start(observation) => keep(observation),
                    EpisodeEvent::Step { after, .. } => keep(after),
                }
                Ok(())
            },
        )
        .map_err(failed)?;
        let counts = policy.counts();
        let played = PlayedEpisode {
            job,
            run: Run {
                seed_index: job.seed_index,
                episode: job.episode,
                outcome,
                predictions: counts.predictions,
                parse_failures: counts.parse_failures,
                decoded: Some(counts.decoded),
            },
            frames,
            tcp_positions_m,
        };
        on_episode(&played, &policy, &env).map_err(failed)?;
        runs.push((index, played.run));
    }
    Ok(runs)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::{ExpertPolicy, RandomPolicy, Task};

    fn config() -> EnvConfig {
        EnvConfig {
            render_images: false,
            ..EnvConfig::default()
        }
    }

    /// Tool-centre-point positions, one per observation.
    type Path = Vec<[f64; 3]>;

    /// The tool-centre-point path of each episode of `grid`, played by the grid with policies
    /// from `make`, in grid order, and the runs.
    fn grid_paths<P: Policy>(
        grid: &EvalGrid,
        make: impl Fn(usize) -> P + Sync,
        workers: usize,
    ) -> Result<(Vec<Run>, Vec<Path>), SimError> {
        let options = EvalOptions {
            max_steps: Some(30),
            workers,
            keep_media: true,
        };
        let paths = std::sync::Mutex::new(Vec::new());
        let report = evaluate_grid_with(grid, &config(), make, &options, |played, _, _| {
            paths
                .lock()
                .map_err(|_| SimError::EpisodeState("poisoned"))?
                .push((played.job, played.tcp_positions_m.clone()));
            Ok(())
        })?;
        let mut paths = paths
            .into_inner()
            .map_err(|_| SimError::EpisodeState("poisoned"))?;
        let order: Vec<EvalJob> = grid.jobs().collect();
        paths.sort_by_key(|(job, _)| order.iter().position(|j| j == job));
        Ok((report.runs, paths.into_iter().map(|(_, p)| p).collect()))
    }

    #[test]
    fn the_grid_plays_what_play_episode_plays_on_the_same_seeds() -> Result<(), SimError> {
        let grid = EvalGrid {
            episodes: 2,
            seeds: 2,
            first_seed: 77,
            shard: Some(Shard::new(1, 3)?),
            ..EvalGrid::new(vec![Task::ReachTarget, Task::PickAndLift])
        };
        let mut env = Env::new(config())?;
        // The expert's path depends on the scene (a wrong scene seed shows), the random
        // policy's on its seed index (a wrong seed index shows).
        for random in [false, true] {
            let make = |s: usize| -> Box<dyn Policy> {
                if random {
                    Box::new(RandomPolicy::new(s as u64, 0.5))
                } else {
                    Box::new(ExpertPolicy::new())
                }
            };
            let (runs, paths) = grid_paths(&grid, make, 3)?;
            assert_eq!(runs.len(), 3);
            for ((run, path), job) in runs.iter().zip(&paths).zip(grid.jobs()) {
                assert_eq!((run.seed_index, run.episode), (job.seed_index, job.episode));
                let seed = 77 + 10_000 * job.seed_index as u64 + job.episode as u64;
                assert_eq!(run.outcome.seed, seed);
                let mut alone_path = Vec::new();
                let alone = play_episode(
                    &mut make(job.seed_index),
                    &mut env,
                    job.task,
                    seed,
                    Some(30),
                    |_, event| {
                        let observation = match event {
                            EpisodeEvent::Start(o) => o,
                            EpisodeEvent::Step { after, .. } => after,
                        };
                        alone_path.push(observation.tcp.translation.to_array());
                        Ok(())
                    },
                )?;
                assert_eq!(run.outcome.task, alone.task);
                assert_eq!(run.outcome.steps, alone.steps, "{job:?}");
                assert_eq!(run.outcome.success, alone.success, "{job:?}");
                assert_eq!(*path, alone_path, "{job:?} random {random}");
            }
            // One worker or three: the same episodes.
            let (_, one) = grid_paths(&grid, make, 1)?;
            assert_eq!(one, paths);
        }
        Ok(())
    }

    #[test]
    fn media_are_kept_per_observation_and_errors_name_the_episode() -> Result<(), SimError> {
        let grid = EvalGrid {
            episodes: 1,
            seeds: 1,
            ..EvalGrid::new(vec![Task::ReachTarget])
        };
        let options = EvalOptions {
            max_steps: Some(3),
            keep_media: true,
            ..EvalOptions::default()
        };
        let seen = std::sync::Mutex::new(Vec::new());
        let report = evaluate_grid_with(
            &grid,
            &config(),
            |_| ExpertPolicy::new(),
            &options,
            |played, _, _| {
                seen.lock()
                    .map_err(|_| SimError::EpisodeState("poisoned"))?
                    .push((played.tcp_positions_m.len(), played.frames.len()));
                Ok(())
            },
        )?;
        assert_eq!(report.runs[0].outcome.steps, 3);
        // Three steps: four observations; no frames without rendering.
        assert_eq!(
            *seen
                .lock()
                .map_err(|_| SimError::EpisodeState("poisoned"))?,
            vec![(4, 0)]
        );
        let err = evaluate_grid_with(
            &grid,
            &config(),
            |_| ExpertPolicy::new(),
            &options,
            |_, _, _| {
                Err(SimError::Callback {
                    what: "writing media".into(),
                    source: "disk full".into(),
                })
            },
        )
        .unwrap_err();
        assert!(
            matches!(
                err,
                SimError::Episode {
                    task: Task::ReachTarget,
                    scene_seed: EVAL_SEED_BASE,
                    ..
                }
            ),
            "{err}"
        );
        let bad = EvalOptions {
            max_steps: Some(0),
            ..EvalOptions::default()
        };
        assert!(evaluate_grid(&grid, &config(), |_| ExpertPolicy::new(), &bad).is_err());
        Ok(())
    }

    /// A policy whose model always fails.
    struct Broken;

    impl Policy for Broken {
        fn name(&self) -> &str {
            "broken"
        }

        fn act(&mut self, _observation: &Observation) -> Result<Vec<crate::Action>, SimError> {
            let cause = std::io::Error::other("weights file truncated");
            Err(SimError::Policy {
                policy: self.name().to_owned(),
                source: Box::new(cause),
            })
        }
    }

    #[test]
    fn a_policy_error_comes_back_with_its_cause_chain() {
        let grid = EvalGrid {
            episodes: 1,
            seeds: 1,
            ..EvalGrid::new(vec![Task::PickAndLift])
        };
        let err = evaluate_grid(&grid, &config(), |_| Broken, &EvalOptions::default())
            .err()
            .unwrap_or_else(|| panic!("a broken policy evaluated"));
        let chain: Vec<String> =
            std::iter::successors(Some(&err as &(dyn std::error::Error + 'static)), |e| {
                e.source()
            })
            .map(ToString::to_string)
            .collect();
        assert_eq!(
            chain,
            [
                format!("evaluating pick_and_lift (scene seed {EVAL_SEED_BASE})"),
                "policy `broken` failed".to_string(),
                "weights file truncated".to_string(),
            ]
        );
    }
}
