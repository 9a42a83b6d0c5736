//! The one episode loop: [`play_episode`] resets the environment, asks the policy and applies
//! its chunk one action per control step until success or the step limit, showing every step
//! to a visitor; [`evaluate`] runs it over a list of seeds. The grid of tasks, seeds and
//! episodes built on it is in `grid`, its report in `report`.

use std::time::Instant;

use serde::{Deserialize, Serialize};

use crate::{Action, Env, EnvConfig, Observation, Policy, SimError, Task};

/// One evaluated episode.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EpisodeOutcome {
    /// The task.
    pub task: Task,
    /// The scene seed.
    pub seed: u64,
    /// Whether the success condition held before the step limit.
    pub success: bool,
    /// Actions taken: control steps, or keyframes in keyframe control.
    pub steps: usize,
    /// Control ticks run (equal to `steps` except in keyframe control; 0 in reports from
    /// before the field).
    #[serde(default)]
    pub ticks: usize,
    /// Keyframes whose segment stopped short of the pose: out of reach or blocked
    /// ([`SegmentEnd::is_short`](crate::SegmentEnd::is_short)); 0 outside keyframe control.
    #[serde(default)]
    pub short_keyframes: usize,
    /// How many of the task's [stages](Task::stages) the episode reached, in order (all of
    /// them when it succeeded); `None` in reports from before the field.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub stages_reached: Option<usize>,
    /// Wall time of the whole episode, seconds.
    #[serde(deserialize_with = "f64_or_null")]
    pub wall_time_s: f64,
    /// Time spent inside the policy, seconds.
    #[serde(deserialize_with = "f64_or_null")]
    pub policy_time_s: f64,
    /// Time spent rendering observations, seconds.
    #[serde(deserialize_with = "f64_or_null")]
    pub render_time_s: f64,
}

/// A number of a report as JSON holds it: JSON has no infinity or NaN, and serde_json writes
/// them as `null`, which reads back as NaN, so that a report always reads back.
pub(crate) fn f64_or_null<'de, D: serde::Deserializer<'de>>(d: D) -> Result<f64, D::Error> {
    Ok(Option::<f64>::deserialize(d)?.unwrap_or(f64::NAN))
}

/// Runs `policy` on `task` once per seed, each in a fresh scene, until success or the step limit.
pub fn evaluate(
    policy: &mut dyn Policy,
    config: &EnvConfig,
    task: Task,
    seeds: &[u64],
) -> Result<Vec<EpisodeOutcome>, SimError> {
    let mut env = Env::new(config.clone())?;
    let mut outcomes = Vec::with_capacity(seeds.len());
    for &seed in seeds {
        outcomes.push(play_episode(policy, &mut env, task, seed, None, |_, _| {
            Ok(())
        })?);
    }
    Ok(outcomes)
}

/// What the visitor of [`play_episode`] is shown.
#[derive(Debug, Clone, Copy)]
pub enum EpisodeEvent<'a> {
    /// The first observation, after the reset and before any action.
    Start(&'a Observation),
    /// One action was applied for one control step.
    Step {
        /// The observation the action was chosen on (for an action inside a chunk, the one
        /// the policy was not asked about).
        before: &'a Observation,
        /// The action.
        action: &'a Action,
        /// The observation after it.
        after: &'a Observation,
        /// Whether the task's success condition holds after it.
        success: bool,
    },
}

/// Plays one episode of `task` from `seed`: reset, then ask `policy` and apply its chunk one
/// action per control step (one keyframe segment in keyframe control), until success, the task's step limit, or `max_steps` steps (which
/// can only lower the task's limit). The policy [observes](Policy::observe) every observation
/// after an action, those inside its chunks included; `visit` then sees the start and every
/// step, with the policy (to keep frames or tool-centre-point positions, say).
///
/// ```
/// use llarva_sim::{play_episode, Env, EnvConfig, EpisodeEvent, ExpertPolicy, Task};
/// let mut env = Env::new(EnvConfig::default())?;
/// let mut steps = 0;
/// let outcome = play_episode(&mut ExpertPolicy::new(), &mut env, Task::ReachTarget, 3, Some(5),
///     |_, event| {
///         if let EpisodeEvent::Step { .. } = event { steps += 1; }
///         Ok(())
///     })?;
/// assert_eq!((outcome.steps, steps), (5, 5));
/// # Ok::<(), llarva_sim::SimError>(())
/// ```
///
/// # Errors
/// What the policy, the environment or `visit` return.
pub fn play_episode<P: Policy + ?Sized>(
    policy: &mut P,
    env: &mut Env,
    task: Task,
    seed: u64,
    max_steps: Option<usize>,
    mut visit: impl FnMut(&mut P, EpisodeEvent<'_>) -> Result<(), SimError>,
) -> Result<EpisodeOutcome, SimError> {
    let started = Instant::now();
    let mut observation = env.reset(task, seed)?;
    policy.reset(env)?;
    visit(policy, EpisodeEvent::Start(&observation))?;
    let limit = max_steps.unwrap_or(usize::MAX);
    let mut policy_time_s = 0.0;
    let mut success = false;
    let mut short_keyframes = 0;
    'episode: while env.steps() < limit {
        let t = Instant::now();
        let chunk = policy.act(&observation)?;
        policy_time_s += t.elapsed().as_secs_f64();
        if chunk.is_empty() {
            return Err(SimError::EmptyChunk(policy.name().to_owned()));
        }
        for action in &chunk {
            let outcome = env.step(action)?;
            success = outcome.success;
            short_keyframes += usize::from(outcome.segment.is_short());
            policy.observe(&outcome.observation);
            visit(
                policy,
                EpisodeEvent::Step {
                    before: &observation,
                    action,
                    after: &outcome.observation,
                    success,
                },
            )?;
            observation = outcome.observation;
            if outcome.done || env.steps() >= limit {
                break 'episode;
            }
        }
    }
    let stages_reached = if success {
        task.stages().len()
    } else {
        env.scene().map_or(0, crate::Scene::stages_reached)
    };
    Ok(EpisodeOutcome {
        task,
        seed,
        success,
        steps: env.steps(),
        ticks: env.ticks(),
        short_keyframes,
        stages_reached: Some(stages_reached),
        wall_time_s: started.elapsed().as_secs_f64(),
        policy_time_s,
        render_time_s: env.render_seconds(),
    })
}

/// The fraction of successful episodes, 0 for none.
pub fn success_rate(outcomes: &[EpisodeOutcome]) -> f64 {
    if outcomes.is_empty() {
        0.0
    } else {
        outcomes.iter().filter(|o| o.success).count() as f64 / outcomes.len() as f64
    }
}
