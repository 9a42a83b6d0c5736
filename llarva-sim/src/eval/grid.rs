//! The evaluation grid: which episodes an evaluation plays, in a fixed order that shards slice.
//!
//! The grid is tasks x seeds x episodes. Episode `e` of seed index `s` plays the scene with
//! seed `first_seed + 10 000 s + e` ([`SEED_STRIDE`]), `first_seed` by default
//! [`EVAL_SEED_BASE`], so that evaluation scenes never overlap the demo seeds (which start at
//! 0). A shard `i/n` plays every n-th episode of the grid, starting at the i-th. Jobs are
//! computed from their index, so no list of them is ever built. Playing them is
//! [`crate::evaluate_grid`]'s job, not this module's.

use serde::{Deserialize, Serialize};

use crate::{SimError, Task};

/// The first scene seed of evaluation episodes, by default.
pub const EVAL_SEED_BASE: u64 = 1_000_000;

/// Scene seeds between one seed index and the next; also the most episodes per seed, so that
/// the scenes of two seed indices never overlap.
pub const SEED_STRIDE: u64 = 10_000;

/// The most episodes one grid may hold (tasks x seeds x episodes): far beyond any evaluation
/// that finishes, and small enough that counts and indices stay exact.
pub const MAX_GRID_EPISODES: usize = 100_000_000;

/// One slice of a grid: every `count`-th episode, starting at the `index`-th (from 0).
///
/// ```
/// use llarva_sim::Shard;
///
/// let shard: Shard = "1/4".parse()?;
/// assert_eq!((shard.index(), shard.count()), (1, 4));
/// assert_eq!(shard.to_string(), "1/4");
/// assert!("4/4".parse::<Shard>().is_err());
/// # Ok::<(), llarva_sim::SimError>(())
/// ```
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(try_from = "String", into = "String")]
pub struct Shard {
    index: usize,
    count: usize,
}

impl Shard {
    /// Shard `index` of `count`; an error unless `index < count`.
    pub fn new(index: usize, count: usize) -> Result<Self, SimError> {
        if index < count {
            Ok(Shard { index, count })
        } else {
            Err(SimError::BadShard(format!("{index}/{count}")))
        }
    }

    /// Which shard, from 0.
    pub fn index(self) -> usize {
        self.index
    }

    /// How many shards the grid is cut into.
    pub fn count(self) -> usize {
        self.count
    }
}

impl std::fmt::Display for Shard {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}/{}", self.index, self.count)
    }
}

impl std::str::FromStr for Shard {
    type Err = SimError;

    fn from_str(text: &str) -> Result<Self, SimError> {
        let bad = || SimError::BadShard(text.to_owned());
        let (i, n) = text.split_once('/').ok_or_else(bad)?;
        let i: usize = i.trim().parse().map_err(|_| bad())?;
        let n: usize = n.trim().parse().map_err(|_| bad())?;
        Shard::new(i, n).map_err(|_| bad())
    }
}

impl TryFrom<String> for Shard {
    type Error = SimError;

    fn try_from(text: String) -> Result<Self, SimError> {
        text.parse()
    }
}

impl From<Shard> for String {
    fn from(shard: Shard) -> String {
        shard.to_string()
    }
}

/// One episode of a grid.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct EvalJob {
    /// The task.
    pub task: Task,
    /// Which seed (from 0); scripted policies draw their own randomness from it.
    pub seed_index: usize,
    /// Which episode of that seed (from 0).
    pub episode: usize,
    /// The scene seed: `first_seed + 10 000 seed_index + episode`.
    pub scene_seed: u64,
}

/// Which episodes an evaluation plays: every task, `seeds` seed indices, `episodes` episodes
/// each, optionally one shard of them.
///
/// ```
/// use llarva_sim::{EvalGrid, Task, EVAL_SEED_BASE};
///
/// let grid = EvalGrid { episodes: 3, seeds: 2, ..EvalGrid::new(vec![Task::ReachTarget]) };
/// assert_eq!(grid.len()?, 6);
/// let job = grid.job(4).expect("the grid has 6 jobs");
/// assert_eq!((job.seed_index, job.episode), (1, 1));
/// assert_eq!(job.scene_seed, EVAL_SEED_BASE + 10_001);
/// # Ok::<(), llarva_sim::SimError>(())
/// ```
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct EvalGrid {
    /// The tasks, in the order the grid (and the report) lists them.
    pub tasks: Vec<Task>,
    /// Episodes per task and seed, at most [`SEED_STRIDE`].
    pub episodes: usize,
    /// Seed indices; a report's table shows the mean and spread over them.
    pub seeds: usize,
    /// The scene seed of episode 0 of seed index 0.
    pub first_seed: u64,
    /// The slice to play; `None` plays the whole grid.
    pub shard: Option<Shard>,
}

impl EvalGrid {
    /// A grid of `tasks` with 25 episodes x 5 seeds from [`EVAL_SEED_BASE`], unsharded.
    pub fn new(tasks: Vec<Task>) -> Self {
        EvalGrid {
            tasks,
            episodes: 25,
            seeds: 5,
            first_seed: EVAL_SEED_BASE,
            shard: None,
        }
    }

    /// The number of episodes of the whole grid, every shard together; an error when the grid
    /// is absurd: more than [`SEED_STRIDE`] episodes per seed (scenes of two seeds would
    /// overlap), more than [`MAX_GRID_EPISODES`] in all, or scene seeds past `u64::MAX`.
    pub fn total(&self) -> Result<usize, SimError> {
        if self.episodes as u64 > SEED_STRIDE {
            return Err(SimError::OutOfRange {
                what: "episodes per task and seed",
                range: "[0, 10000] (the scene seeds of one seed index)",
                value: self.episodes as f64,
            });
        }
        let total = self
            .tasks
            .len()
            .checked_mul(self.seeds)
            .and_then(|n| n.checked_mul(self.episodes))
            .filter(|n| *n <= MAX_GRID_EPISODES)
            .ok_or(SimError::OutOfRange {
                what: "episodes in the grid (tasks x seeds x episodes)",
                range: "[0, 100000000]",
                value: self.tasks.len() as f64 * self.seeds as f64 * self.episodes as f64,
            })?;
        if total > 0 {
            let last = (self.seeds as u64 - 1)
                .checked_mul(SEED_STRIDE)
                .and_then(|s| s.checked_add(self.episodes as u64 - 1))
                .and_then(|s| s.checked_add(self.first_seed));
            if last.is_none() {
                return Err(SimError::OutOfRange {
                    what: "first scene seed",
                    range: "values whose grid's last scene seed fits in 64 bits",
                    value: self.first_seed as f64,
                });
            }
        }
        Ok(total)
    }

    /// The number of episodes this grid's shard plays (all of them without a shard).
    pub fn len(&self) -> Result<usize, SimError> {
        let total = self.total()?;
        Ok(match self.shard {
            None => total,
            Some(s) if s.index >= total => 0,
            Some(s) => (total - s.index).div_ceil(s.count),
        })
    }

    /// Whether this grid's shard plays no episode.
    pub fn is_empty(&self) -> Result<bool, SimError> {
        Ok(self.len()? == 0)
    }

    /// The scene seed of episode `episode` of seed index `seed_index`.
    pub fn scene_seed(&self, seed_index: usize, episode: usize) -> u64 {
        self.first_seed
            .wrapping_add(SEED_STRIDE.wrapping_mul(seed_index as u64))
            .wrapping_add(episode as u64)
    }

    /// Job `index` of the whole grid, every shard together: tasks outermost, then seeds, then
    /// episodes. `None` past the end or for an absurd grid.
    pub fn grid_job(&self, index: usize) -> Option<EvalJob> {
        if index >= self.total().ok()? {
            return None;
        }
        let per_task = self.seeds * self.episodes;
        let task = *self.tasks.get(index / per_task)?;
        let within = index % per_task;
        let (seed_index, episode) = (within / self.episodes, within % self.episodes);
        Some(EvalJob {
            task,
            seed_index,
            episode,
            scene_seed: self.scene_seed(seed_index, episode),
        })
    }

    /// Job `index` of this grid's shard (of the whole grid without a shard); `None` past the
    /// end.
    pub fn job(&self, index: usize) -> Option<EvalJob> {
        let global = match self.shard {
            None => index,
            Some(s) => index.checked_mul(s.count)?.checked_add(s.index)?,
        };
        self.grid_job(global)
    }

    /// This shard's jobs in order, computed one at a time.
    pub fn jobs(&self) -> impl Iterator<Item = EvalJob> + '_ {
        let len = self.len().unwrap_or(0);
        (0..len).filter_map(move |i| self.job(i))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The jobs as the evaluation command built them before the grid was lazy.
    fn eager(grid: &EvalGrid) -> Vec<EvalJob> {
        let mut jobs = Vec::new();
        for &task in &grid.tasks {
            for s in 0..grid.seeds {
                for e in 0..grid.episodes {
                    jobs.push(EvalJob {
                        task,
                        seed_index: s,
                        episode: e,
                        scene_seed: grid.first_seed + 10_000 * s as u64 + e as u64,
                    });
                }
            }
        }
        match grid.shard {
            Some(s) => jobs.into_iter().skip(s.index).step_by(s.count).collect(),
            None => jobs,
        }
    }

    fn grid() -> EvalGrid {
        EvalGrid {
            episodes: 3,
            seeds: 4,
            ..EvalGrid::new(vec![Task::ReachTarget, Task::Destack, Task::OpenDrawer])
        }
    }

    #[test]
    fn the_lazy_grid_equals_the_eager_enumeration() -> Result<(), SimError> {
        let mut g = grid();
        assert_eq!(g.jobs().collect::<Vec<_>>(), eager(&g));
        assert_eq!(g.len()?, 36);
        for shard in ["0/1", "0/5", "3/5", "4/5", "6/7", "35/36"] {
            g.shard = Some(shard.parse()?);
            let jobs: Vec<_> = g.jobs().collect();
            assert_eq!(jobs, eager(&g), "{shard}");
            assert_eq!(g.len()?, jobs.len(), "{shard}");
            assert_eq!(g.job(jobs.len()), None, "{shard}");
        }
        Ok(())
    }

    #[test]
    fn shards_partition_the_grid() -> Result<(), SimError> {
        let whole: Vec<_> = grid().jobs().collect();
        for n in [1, 2, 5, 36, 40] {
            let mut seen: Vec<EvalJob> = (0..n)
                .flat_map(|i| {
                    let g = EvalGrid {
                        shard: Some(Shard::new(i, n).unwrap_or_else(|e| panic!("{e}"))),
                        ..grid()
                    };
                    g.jobs().collect::<Vec<_>>()
                })
                .collect();
            assert_eq!(seen.len(), whole.len(), "{n} shards");
            let order = |j: &EvalJob| whole.iter().position(|w| w == j);
            seen.sort_by_key(order);
            assert_eq!(seen, whole, "{n} shards");
        }
        Ok(())
    }

    #[test]
    fn first_seed_moves_the_scenes() {
        let moved = EvalGrid {
            first_seed: 42,
            ..grid()
        };
        let base = grid();
        for (a, b) in base.jobs().zip(moved.jobs()) {
            assert_eq!(
                (a.task, a.seed_index, a.episode),
                (b.task, b.seed_index, b.episode)
            );
            assert_eq!(a.scene_seed - EVAL_SEED_BASE, b.scene_seed - 42);
        }
        let job = moved.job(4).unwrap_or_else(|| panic!("job 4"));
        assert_eq!(job.scene_seed, 42 + 10_000 + 1);
    }

    #[test]
    fn absurd_grids_are_refused_without_allocating() {
        let huge = EvalGrid {
            episodes: 10_000,
            seeds: usize::MAX / 2,
            ..grid()
        };
        let err = huge.len().unwrap_err();
        assert!(err.to_string().contains("episodes in the grid"), "{err}");
        assert_eq!(huge.jobs().count(), 0);
        assert_eq!(huge.job(0), None);
        let overlapping = EvalGrid {
            episodes: 10_001,
            seeds: 1,
            ..grid()
        };
        assert!(overlapping
            .total()
            .unwrap_err()
            .to_string()
            .contains("10001"));
        let past_the_end = EvalGrid {
            first_seed: u64::MAX - 5,
            ..grid()
        };
        assert!(past_the_end.total().is_err());
        assert!("2/2".parse::<Shard>().is_err());
        assert!("a/2".parse::<Shard>().is_err());
        assert!("1".parse::<Shard>().is_err());
        // Serialized as text, and checked when read back.
        assert_eq!(
            serde_json::to_string(&Shard { index: 1, count: 3 }).ok(),
            Some("\"1/3\"".into())
        );
        assert!(serde_json::from_str::<Shard>("\"0/0\"").is_err());
        assert_eq!(
            "1/2".parse::<Shard>().map(|s| s.to_string()).ok(),
            Some("1/2".into())
        );
    }
}
