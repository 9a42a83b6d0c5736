//! The keyframe probe: how far a policy's next keyframe is from the expert's, open loop, on
//! the expert's own episodes. Closed-loop success says whether a policy solves a task; this
//! says where it fails: perception (the position is off), the grasp's turn, or the gripper.
//!
//! Each scene is played by the scripted expert in keyframe control. Before each of the
//! expert's keyframes the policy is asked for its action on the same observation (it
//! [observes](Policy::observe) every observation, so its history is the expert's), and its
//! first action is compared with the expert's keyframe: the position error, the rotation
//! error (up to the parallel gripper's half turn about its axis), and whether the gripper
//! command agrees. The expert's keyframe is then executed, so every question is on the path.
//! The position error is also split in the camera's frame: along its optical axis (depth,
//! what a single image says least about) and across it (what the pixel says).
//!
//! The expert's frames show the gripper exactly where the previous keyframe put it, which a
//! policy's own episodes do not: a policy that reads where to go next from where the gripper
//! is (the next keyframe of a pick is straight below the pre-grasp) looks exact here and
//! misses in closed loop. [`ProbeOptions::displace_m`] asks each question (after the first)
//! on a frame where the previous keyframe was executed displaced by Gaussian noise, in a
//! replay of the scene beside the expert's path; the answer is still compared with the
//! expert's keyframe. A policy that sees its target keeps its error; one that follows the
//! gripper inherits the displacement.

use std::time::Instant;

use glam::DQuat;
use serde::{Deserialize, Serialize};

use super::report::percentile;
use crate::{keyframe_pose, Action, Env, EnvConfig, ExpertPolicy, Policy, SimError, SimRng, Task};

/// One question of the probe: the policy's keyframe against the expert's.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct KeyframeError {
    /// The task.
    pub task: Task,
    /// The scene seed.
    pub seed: u64,
    /// Which keyframe of the episode (from 0).
    pub keyframe: usize,
    /// Distance between the two positions, metres.
    pub position_error_m: f64,
    /// The position error's part along the camera's optical axis (the difference of the two
    /// camera depths), metres.
    #[serde(default)]
    pub depth_error_m: f64,
    /// The policy's camera depth minus the expert's, metres: negative when the policy's
    /// keyframe is nearer the camera (in front of or above its target), positive behind it.
    #[serde(default)]
    pub depth_signed_m: f64,
    /// The position error's part across the camera's optical axis, metres.
    #[serde(default)]
    pub lateral_error_m: f64,
    /// Angle between the two orientations, radians, the smaller of the two a parallel
    /// gripper cannot tell apart (turned by a half turn about its axis, or not).
    pub rotation_error_rad: f64,
    /// Whether the two gripper commands agree (open or closed).
    pub gripper_agrees: bool,
    /// Seconds the policy took to answer.
    pub policy_time_s: f64,
}

/// One task's row of the probe's table.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ProbeSummary {
    /// The task.
    pub task: Task,
    /// Scenes played.
    pub scenes: usize,
    /// Keyframes asked about.
    pub keyframes: usize,
    /// Median position error, centimetres.
    pub position_cm_p50: f64,
    /// 90th percentile of the position error, centimetres.
    pub position_cm_p90: f64,
    /// Median of the error's part along the camera's axis (depth), centimetres.
    #[serde(default)]
    pub depth_cm_p50: f64,
    /// Median of the error's part across the camera's axis, centimetres.
    #[serde(default)]
    pub lateral_cm_p50: f64,
    /// Mean of the signed depth error ([`KeyframeError::depth_signed_m`]), centimetres: a
    /// bias towards (negative) or away from the camera.
    #[serde(default)]
    pub depth_bias_cm: f64,
    /// Median rotation error, degrees.
    pub rotation_deg_p50: f64,
    /// 90th percentile of the rotation error, degrees.
    pub rotation_deg_p90: f64,
    /// Keyframes whose gripper command agrees, percent.
    pub gripper_agree_pct: f64,
    /// Median time of one answer, milliseconds.
    pub policy_ms_p50: f64,
}

/// How [`probe_keyframes_with`] asks its questions.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct ProbeOptions {
    /// Standard deviation per axis, metres, of the displacement of the keyframe executed
    /// before each question (every question but an episode's first); 0 asks on the expert's
    /// own frames.
    pub displace_m: f64,
}

/// What [`probe_keyframes`] measured: every question and the table computed from them.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ProbeReport {
    /// The policy's name.
    pub policy: String,
    /// The robot.
    pub robot: String,
    /// Scenes per task.
    pub scenes: usize,
    /// The first scene's seed; scene e plays seed `first_seed + e`.
    pub first_seed: u64,
    /// [`ProbeOptions::displace_m`] (0 in reports from before it).
    #[serde(default)]
    pub displace_m: f64,
    /// One row per task, in the order asked.
    pub summary: Vec<ProbeSummary>,
    /// Every question.
    pub errors: Vec<KeyframeError>,
}

impl ProbeReport {
    /// The table as aligned plain text: a title line, a header, one row per task, and a
    /// mean row (of the per-task medians) when there are several tasks.
    pub fn table(&self) -> String {
        let mut text = format!(
            "keyframe probe of policy {} on {}, {} scenes per task from seed {}{}\n",
            self.policy,
            self.robot,
            self.scenes,
            self.first_seed,
            if self.displace_m > 0.0 {
                format!(
                    ", each question after a keyframe displaced by {:.1} cm per axis",
                    100.0 * self.displace_m
                )
            } else {
                String::new()
            }
        );
        text.push_str(&format!(
            "{:<15} {:>9} {:>17} {:>17} {:>10} {:>17} {:>10} {:>10}\n",
            "task",
            "keyframes",
            "position cm p50/90",
            "depth/across p50",
            "depth bias",
            "rotation ° p50/90",
            "gripper %",
            "policy ms"
        ));
        for r in &self.summary {
            text.push_str(&format!(
                "{:<15} {:>9} {:>17} {:>17} {:>10.2} {:>17} {:>10.1} {:>10.1}\n",
                r.task.name(),
                r.keyframes,
                format!("{:.2} / {:.2}", r.position_cm_p50, r.position_cm_p90),
                format!("{:.2} / {:.2}", r.depth_cm_p50, r.lateral_cm_p50),
                r.depth_bias_cm,
                format!("{:.1} / {:.1}", r.rotation_deg_p50, r.rotation_deg_p90),
                r.gripper_agree_pct,
                r.policy_ms_p50
            ));
        }
        if self.summary.len() > 1 {
            let n = self.summary.len() as f64;
            let mean = |f: fn(&ProbeSummary) -> f64| self.summary.iter().map(f).sum::<f64>() / n;
            text.push_str(&format!(
                "{:<15} {:>9} {:>17} {:>17} {:>10.2} {:>17} {:>10.1}\n",
                "mean",
                self.summary.iter().map(|r| r.keyframes).sum::<usize>(),
                format!(
                    "{:.2} / {:.2}",
                    mean(|r| r.position_cm_p50),
                    mean(|r| r.position_cm_p90)
                ),
                format!(
                    "{:.2} / {:.2}",
                    mean(|r| r.depth_cm_p50),
                    mean(|r| r.lateral_cm_p50)
                ),
                mean(|r| r.depth_bias_cm),
                format!(
                    "{:.1} / {:.1}",
                    mean(|r| r.rotation_deg_p50),
                    mean(|r| r.rotation_deg_p90)
                ),
                mean(|r| r.gripper_agree_pct)
            ));
        }
        text
    }
}

/// The row of one task from its questions.
fn summarize_task(task: Task, scenes: usize, errors: &[&KeyframeError]) -> ProbeSummary {
    let sorted = |f: fn(&KeyframeError) -> f64| {
        let mut v: Vec<f64> = errors.iter().map(|e| f(e)).collect();
        v.sort_by(f64::total_cmp);
        v
    };
    let position = sorted(|e| 100.0 * e.position_error_m);
    let depth = sorted(|e| 100.0 * e.depth_error_m);
    let lateral = sorted(|e| 100.0 * e.lateral_error_m);
    let rotation = sorted(|e| e.rotation_error_rad.to_degrees());
    let time = sorted(|e| 1e3 * e.policy_time_s);
    let agree = errors.iter().filter(|e| e.gripper_agrees).count();
    let bias =
        errors.iter().map(|e| 100.0 * e.depth_signed_m).sum::<f64>() / errors.len().max(1) as f64;
    ProbeSummary {
        task,
        scenes,
        keyframes: errors.len(),
        position_cm_p50: percentile(&position, 0.5),
        position_cm_p90: percentile(&position, 0.9),
        depth_cm_p50: percentile(&depth, 0.5),
        lateral_cm_p50: percentile(&lateral, 0.5),
        depth_bias_cm: bias,
        rotation_deg_p50: percentile(&rotation, 0.5),
        rotation_deg_p90: percentile(&rotation, 0.9),
        gripper_agree_pct: 100.0 * agree as f64 / errors.len().max(1) as f64,
        policy_ms_p50: percentile(&time, 0.5),
    }
}

/// The angle between two gripper orientations, up to the half turn about the gripper's own
/// axis that a parallel gripper cannot tell apart.
fn gripper_angle(a: DQuat, b: DQuat) -> f64 {
    let flipped = b * DQuat::from_rotation_z(std::f64::consts::PI);
    a.angle_between(b).min(a.angle_between(flipped))
}

/// Runs the probe: `scenes` scenes of each task from `first_seed`, the expert acting in
/// keyframe control and `policy` asked before each of its keyframes. `on_scene` is called
/// after each scene (for a progress bar). [`probe_keyframes_with`] with the default options.
///
/// ```
/// use llarva_sim::{probe_keyframes, ControlMode, EnvConfig, ExpertPolicy, Task};
///
/// let config = EnvConfig { control: ControlMode::EndEffectorKeyframe, render_images: false, ..EnvConfig::default() };
/// // The expert asked about its own keyframes is exact.
/// let report = probe_keyframes(&mut ExpertPolicy::new(), &config, &[Task::PickAndLift], 2, 0, || {})?;
/// assert_eq!(report.summary[0].position_cm_p90, 0.0);
/// assert_eq!(report.summary[0].gripper_agree_pct, 100.0);
/// # Ok::<(), llarva_sim::SimError>(())
/// ```
///
/// # Errors
/// When `config` is not keyframe control, and what the environment or the policy return.
pub fn probe_keyframes(
    policy: &mut dyn Policy,
    config: &EnvConfig,
    tasks: &[Task],
    scenes: usize,
    first_seed: u64,
    on_scene: impl FnMut(),
) -> Result<ProbeReport, SimError> {
    probe_keyframes_with(
        policy,
        config,
        tasks,
        scenes,
        first_seed,
        &ProbeOptions::default(),
        on_scene,
    )
}

/// [`probe_keyframes`] with its [options](ProbeOptions). With a displacement, each question
/// after an episode's first is asked in a replay of the scene: the expert's keyframes up to
/// the one before the question, that one displaced (the policy observing every step, as in
/// an episode of its own), so the scene takes quadratically many keyframes in its length.
///
/// ```
/// use llarva_sim::{probe_keyframes_with, ControlMode, EnvConfig, ExpertPolicy, ProbeOptions, Task};
///
/// let config = EnvConfig { control: ControlMode::EndEffectorKeyframe, render_images: false, ..EnvConfig::default() };
/// // The expert follows its plan wherever the gripper is: its error stays 0.
/// let options = ProbeOptions { displace_m: 0.02 };
/// let report = probe_keyframes_with(&mut ExpertPolicy::new(), &config, &[Task::ReachTarget], 1, 0, &options, || {})?;
/// assert_eq!(report.summary[0].position_cm_p90, 0.0);
/// assert_eq!(report.displace_m, 0.02);
/// # Ok::<(), llarva_sim::SimError>(())
/// ```
///
/// # Errors
/// As [`probe_keyframes`], and [`SimError::OutOfRange`] for a displacement that is negative
/// or not finite.
pub fn probe_keyframes_with(
    policy: &mut dyn Policy,
    config: &EnvConfig,
    tasks: &[Task],
    scenes: usize,
    first_seed: u64,
    options: &ProbeOptions,
    mut on_scene: impl FnMut(),
) -> Result<ProbeReport, SimError> {
    if !config.control.is_keyframe() {
        return Err(SimError::ControlMismatch {
            expected: crate::ControlMode::EndEffectorKeyframe.name(),
            found: config.control.name(),
        });
    }
    let displace = options.displace_m;
    if !(displace.is_finite() && displace >= 0.0) {
        return Err(SimError::OutOfRange {
            what: "the probe's displacement (m)",
            range: "[0, inf)",
            value: displace,
        });
    }
    let mut env = Env::new(config.clone())?;
    let mut replay = Env::new(config.clone())?;
    let mut expert = ExpertPolicy::new();
    let mut errors = Vec::new();
    for &task in tasks {
        for e in 0..scenes {
            let seed = first_seed + e as u64;
            let mut noise = SimRng::new(seed ^ 0x5EED_D15B);
            let mut observation = env.reset(task, seed)?;
            expert.reset(&env)?;
            policy.reset(&env)?;
            let mut done: Vec<Action> = Vec::new();
            for keyframe in 0.. {
                let truth = expert.act(&observation)?.remove(0);
                let replayed;
                let asked = if displace > 0.0 && !done.is_empty() {
                    let offset = [noise.normal(), noise.normal(), noise.normal()];
                    replayed = displaced_observation(
                        &mut replay,
                        policy,
                        task,
                        seed,
                        &done,
                        offset,
                        displace,
                    )?;
                    replayed.as_ref()
                } else {
                    Some(&observation)
                };
                if let Some(asked) = asked {
                    let started = Instant::now();
                    let guess = policy.act(asked)?;
                    let policy_time_s = started.elapsed().as_secs_f64();
                    let guess = guess
                        .first()
                        .ok_or_else(|| SimError::EmptyChunk(policy.name().to_owned()))?;
                    guess.validate(config.robot.robot().dof())?;
                    errors.push(keyframe_error(
                        &env,
                        task,
                        seed,
                        keyframe,
                        &truth,
                        guess,
                        policy_time_s,
                    ));
                }
                let out = env.step(&truth)?;
                if displace == 0.0 {
                    policy.observe(&out.observation);
                }
                observation = out.observation;
                done.push(truth);
                if out.done {
                    break;
                }
            }
            on_scene();
        }
    }
    let summary = tasks
        .iter()
        .map(|&task| {
            let of_task: Vec<&KeyframeError> = errors.iter().filter(|e| e.task == task).collect();
            summarize_task(task, scenes, &of_task)
        })
        .collect();
    Ok(ProbeReport {
        policy: policy.name().to_owned(),
        robot: config.robot.name().to_owned(),
        scenes,
        first_seed,
        displace_m: displace,
        summary,
        errors,
    })
}

/// Replays `done` in `env` from the scene's start, the last keyframe displaced by `offset`
/// times `scale` metres, with `policy` reset and shown the start (asked once, so that a
/// policy that keeps the episode's first frame has it) and every step; the observation after
/// the displaced keyframe, or `None` when the episode ended on the way.
fn displaced_observation(
    env: &mut Env,
    policy: &mut dyn Policy,
    task: Task,
    seed: u64,
    done: &[Action],
    offset: [f64; 3],
    scale: f64,
) -> Result<Option<crate::Observation>, SimError> {
    let start = env.reset(task, seed)?;
    policy.reset(env)?;
    policy.act(&start)?;
    let Some((last, before)) = done.split_last() else {
        return Ok(Some(start));
    };
    for action in before {
        let out = env.step(action)?;
        policy.observe(&out.observation);
        if out.done {
            return Ok(None);
        }
    }
    let mut moved = last.clone();
    for (v, o) in moved.values.iter_mut().zip(offset) {
        *v += scale * o;
    }
    let out = env.step(&moved)?;
    policy.observe(&out.observation);
    Ok((!out.done).then_some(out.observation))
}

/// The policy's keyframe `guess` against the expert's `truth`, in `env`'s camera.
fn keyframe_error(
    env: &Env,
    task: Task,
    seed: u64,
    keyframe: usize,
    truth: &Action,
    guess: &Action,
    policy_time_s: f64,
) -> KeyframeError {
    let (want, got) = (keyframe_pose(&truth.values), keyframe_pose(&guess.values));
    let camera = env.camera();
    let (a, b) = (
        camera.world_to_camera(want.translation.to_array()),
        camera.world_to_camera(got.translation.to_array()),
    );
    KeyframeError {
        task,
        seed,
        keyframe,
        position_error_m: (want.translation - got.translation).length(),
        depth_error_m: (a[2] - b[2]).abs(),
        depth_signed_m: b[2] - a[2],
        lateral_error_m: (a[0] - b[0]).hypot(a[1] - b[1]),
        rotation_error_rad: gripper_angle(want.rotation, got.rotation),
        gripper_agrees: truth.opens_gripper() == guess.opens_gripper(),
        policy_time_s,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::{ControlMode, RandomPolicy};

    fn config() -> EnvConfig {
        EnvConfig {
            control: ControlMode::EndEffectorKeyframe,
            render_images: false,
            ..EnvConfig::default()
        }
    }

    #[test]
    fn a_random_policy_is_far_off_and_the_table_says_so() {
        let tasks = [Task::ReachTarget, Task::Destack];
        let report = probe_keyframes(
            &mut RandomPolicy::new(1, 1.0),
            &config(),
            &tasks,
            2,
            7,
            || {},
        )
        .unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(report.summary.len(), 2);
        for row in &report.summary {
            assert!(row.keyframes >= 2, "{row:?}");
            assert!(row.position_cm_p50 > 2.0, "{row:?}");
        }
        // The camera is a rigid transform: the two parts make up the whole error.
        for e in &report.errors {
            let whole = e.depth_error_m.hypot(e.lateral_error_m);
            assert!(
                (whole - e.position_error_m).abs() < 1e-9 && e.depth_error_m > 0.0,
                "{e:?}"
            );
            assert_eq!(e.depth_signed_m.abs(), e.depth_error_m, "{e:?}");
        }
        // The questions are the expert's keyframes: 7 per destack scene, as it plays them.
        let destack = report.errors.iter().filter(|e| e.task == Task::Destack);
        assert_eq!(destack.count(), 14);
        let table = report.table();
        assert!(
            table.lines().count() == 5 && table.contains("destack"),
            "{table}"
        );
    }

    /// A policy that answers "stay where the gripper is": it follows the gripper entirely.
    struct Stay;

    impl Policy for Stay {
        fn name(&self) -> &str {
            "stay"
        }

        fn act(&mut self, observation: &crate::Observation) -> Result<Vec<Action>, SimError> {
            Ok(vec![Action::new(
                ControlMode::EndEffectorKeyframe,
                crate::keyframe_values(&observation.tcp).to_vec(),
                1.0,
            )])
        }
    }

    #[test]
    fn a_displaced_probe_shows_a_policy_that_follows_the_gripper() {
        let tasks = [Task::PickAndLift];
        let run = |displace_m: f64| {
            let options = ProbeOptions { displace_m };
            probe_keyframes_with(&mut Stay, &config(), &tasks, 2, 3, &options, || {})
                .unwrap_or_else(|e| panic!("{e}"))
        };
        let (plain, moved) = (run(0.0), run(0.03));
        assert_eq!(plain.errors.len(), moved.errors.len());
        // On the expert's frames "stay" is exact at the grasp's close (a hold); after a
        // displaced keyframe it is off by about the displacement.
        let close = |r: &ProbeReport| -> Vec<f64> {
            r.errors
                .iter()
                .filter(|e| e.keyframe == 2)
                .map(|e| e.position_error_m)
                .collect()
        };
        assert!(
            close(&plain).iter().all(|&e| e < 0.005),
            "{:?}",
            close(&plain)
        );
        assert!(
            close(&moved).iter().all(|&e| e > 0.01),
            "{:?}",
            close(&moved)
        );
        assert!(moved.table().contains("displaced by 3.0 cm per axis"));
        let bad = ProbeOptions { displace_m: -0.01 };
        let err = probe_keyframes_with(&mut Stay, &config(), &tasks, 1, 3, &bad, || {})
            .unwrap_err()
            .to_string();
        assert!(err.contains("displacement"), "{err}");
    }

    #[test]
    fn the_probe_needs_keyframe_control() {
        let per_tick = EnvConfig {
            render_images: false,
            ..EnvConfig::default()
        };
        let err = probe_keyframes(
            &mut RandomPolicy::new(1, 1.0),
            &per_tick,
            &[Task::ReachTarget],
            1,
            0,
            || {},
        );
        assert!(matches!(err, Err(SimError::ControlMismatch { .. })));
    }

    #[test]
    fn a_half_turn_about_the_gripper_axis_is_no_error() {
        let a = crate::down(0.3);
        let b = a * DQuat::from_rotation_z(std::f64::consts::PI);
        assert!(gripper_angle(a, b) < 1e-6);
        assert!((gripper_angle(a, crate::down(0.5)) - 0.2).abs() < 1e-6);
    }
}
