//! Simulated episodes to LLaVA records: the bridge between llarva-sim and llarva-prompt.
//!
//! For every frame `t` of an episode that has `n` actions after it, one record: the frame as
//! the image, the last `h` states (zero-padded at the episode's start, as the release does),
//! the next `n` actions, and the visual trace `P_{t:N}` of the tool centre point, subsampled
//! the release's way (stride `floor(len / K)`).
//!
//! A state is what [`state_of`] makes of a step: the measured joint positions in the per-tick
//! control modes (the release's convention), and the measured gripper pose in keyframe
//! control, written as a keyframe action is (position, roll, pitch, yaw, then the gripper).
//! In keyframe control a frame is the start of a segment, so an episode of a few keyframes
//! gives a few records, each answering with the next keyframe(s), and the trace runs from the
//! gripper now through the keyframes commanded: point k + 1 is where action k sends the tool
//! centre point (the pose reached lies a few centimetres short of it, so the pixels of the
//! reached poses would not name the action's position).

use llarva_prompt::{Format, Instruction, Point, Record, RecordId, Response};
use llarva_sim::glam::{DQuat, DVec3};
use llarva_sim::{frame_name, keyframe_values, ControlMode as SimControl, Episode, Pose};

use crate::control::phrase;

/// How episodes become records.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RecordOptions {
    /// Previous states in the instruction (h).
    pub history: usize,
    /// Actions in the answer (n).
    pub steps: usize,
    /// Whether the answer holds the visual trace.
    pub trace: bool,
    /// The release's K: the trace is subsampled with stride `floor(len / K)`.
    pub trace_points: usize,
    /// Numbers and order of the texts.
    pub format: Format,
}

impl Default for RecordOptions {
    fn default() -> Self {
        RecordOptions {
            history: 5,
            steps: 1,
            trace: true,
            trace_points: 30,
            format: Format::default(),
        }
    }
}

/// One state of an instruction's history: the measured joints, or in keyframe control the
/// measured gripper pose as a keyframe action writes it (`[x, y, z, roll, pitch, yaw,
/// gripper_open]`, see [`llarva_sim::keyframe_pose`]). Measured rather than commanded, so a
/// keyframe the arm fell short of shows where the arm is.
///
/// ```
/// use llarva_bridge::records::state_of;
/// use llarva_sim::{ControlMode, Env, EnvConfig, Task};
///
/// let mut env = Env::new(EnvConfig { render_images: false, ..EnvConfig::default() })?;
/// let obs = env.reset(Task::ReachTarget, 0)?;
/// assert_eq!(state_of(ControlMode::JointVelocity, &obs.joint_positions, &obs.tcp, 1.0), obs.joint_positions);
/// let keyframe = state_of(ControlMode::EndEffectorKeyframe, &obs.joint_positions, &obs.tcp, 1.0);
/// assert_eq!(keyframe.len(), 7);
/// # Ok::<(), llarva_sim::SimError>(())
/// ```
pub fn state_of(control: SimControl, joints: &[f64], tcp: &Pose, gripper_open: f64) -> Vec<f64> {
    if control.is_keyframe() {
        let mut state = keyframe_values(tcp).to_vec();
        state.push(gripper_open);
        state
    } else {
        joints.to_vec()
    }
}

/// The instruction at step `t` of a rollout whose states so far are `joints` (`joints[t]` the
/// current one, each made by [`state_of`]): the last `h` states, zero-padded before the first.
pub fn instruction_at(
    robot: &str,
    control: SimControl,
    task: &str,
    joints: &[Vec<f64>],
    t: usize,
    options: &RecordOptions,
) -> Instruction {
    let dof = joints.first().map_or(0, Vec::len);
    let history = (0..options.history)
        .map(|i| {
            // Position i of the window is step t + 1 - h + i.
            (t + 1 + i)
                .checked_sub(options.history)
                .and_then(|k| joints.get(k))
                .cloned()
                .unwrap_or_else(|| vec![0.0; dof])
        })
        .collect();
    Instruction {
        robot: robot.to_string(),
        control: phrase(control),
        task: task.to_string(),
        history,
        horizon: Some(options.steps),
        ask_trace: options.trace,
    }
}

/// What [`episode_records`] made and skipped.
#[derive(Debug, Default, Clone, Copy, PartialEq, Eq)]
pub struct RecordCounts {
    /// Records written.
    pub records: usize,
    /// Frames skipped because fewer than `n` actions follow them.
    pub short_tail: usize,
    /// Frames skipped because the tool centre point was out of view for the rest of the episode.
    pub no_trace: usize,
}

/// The records of one episode whose folder is `folder` (relative to the dataset root, with `/`
/// separators), ids `"{prefix}_{t}"`. The training phrasing (the first description) is used.
///
/// # Errors
/// When the episode's trace cannot be computed (a broken camera in `episode.json`).
pub fn episode_records(
    episode: &Episode,
    folder: &str,
    prefix: &str,
    options: &RecordOptions,
) -> anyhow::Result<(Vec<Record>, RecordCounts)> {
    let task = episode.descriptions.first().cloned().unwrap_or_default();
    let joints: Vec<Vec<f64>> = episode
        .steps
        .iter()
        .map(|s| {
            let [x, y, z, w] = s.tcp_orientation_xyzw;
            let tcp = Pose::new(
                DVec3::from_array(s.tcp_position_m),
                DQuat::from_xyzw(x, y, z, w),
            );
            state_of(episode.control, &s.joint_positions, &tcp, s.gripper_open)
        })
        .collect();
    let actions: Vec<&Vec<f64>> = episode
        .steps
        .iter()
        .filter_map(|s| s.action.as_ref())
        .collect();
    // In keyframe control each record's trace is made from its own keyframes, below.
    let keyframe = options.trace && episode.control == SimControl::EndEffectorKeyframe;
    let trace = if options.trace && !keyframe {
        Some(episode.trace()?)
    } else {
        None
    };
    let mut records = Vec::new();
    let mut counts = RecordCounts::default();
    for t in 0..actions.len() {
        if t + options.steps > actions.len() {
            counts.short_tail += 1;
            continue;
        }
        let points = match &trace {
            None if keyframe => {
                // The gripper now, then every keyframe commanded from here on, all in view.
                let mut positions = vec![episode.steps[t].tcp_position_m];
                positions.extend(
                    actions[t..]
                        .iter()
                        .filter_map(|a| Some([*a.first()?, *a.get(1)?, *a.get(2)?])),
                );
                let points = llarva_trace::Trace::from_positions(&episode.camera, &positions)?;
                if points.len() != positions.len() || positions.len() != actions.len() - t + 1 {
                    counts.no_trace += 1;
                    continue;
                }
                Some(
                    points
                        .to_int()
                        .into_iter()
                        .map(|p| Point { x: p.x, y: p.y })
                        .collect(),
                )
            }
            Some(trace) => {
                let points: Vec<Point> = trace
                    .from(t)
                    .subsample_release(options.trace_points)?
                    .to_int()
                    .into_iter()
                    .map(|p| Point { x: p.x, y: p.y })
                    .collect();
                if points.is_empty() {
                    counts.no_trace += 1;
                    continue;
                }
                Some(points)
            }
            None => None,
        };
        let instruction = instruction_at(
            episode.robot.name(),
            episode.control,
            &task,
            &joints,
            t,
            options,
        );
        let response = Response {
            trace: points,
            actions: actions[t..t + options.steps]
                .iter()
                .map(|a| (*a).clone())
                .collect(),
        };
        let image = format!("{folder}/front_rgb/{}", frame_name(t));
        records.push(Record::new(
            RecordId::Text(format!("{prefix}_{t}")),
            Some(image),
            &instruction,
            &response,
            &options.format,
        ));
        counts.records += 1;
    }
    Ok((records, counts))
}

#[cfg(test)]
mod tests {
    use super::*;
    use llarva_prompt::ControlPhrase;

    #[test]
    fn a_keyframe_records_trace_runs_from_the_gripper_through_the_commanded_keyframes(
    ) -> anyhow::Result<()> {
        use llarva_sim::{record_episode, Env, EnvConfig, ExpertPolicy, Task};
        let mut env = Env::new(EnvConfig {
            control: SimControl::EndEffectorKeyframe,
            ..EnvConfig::default()
        })?;
        let (episode, _) = record_episode(&mut env, &mut ExpertPolicy::new(), Task::Destack, 3)?;
        let options = RecordOptions {
            steps: 2,
            ..RecordOptions::default()
        };
        let (records, counts) = episode_records(&episode, "e", "e", &options)?;
        assert!(counts.records >= 2, "{counts:?}");
        let actions: Vec<&Vec<f64>> = episode
            .steps
            .iter()
            .filter_map(|s| s.action.as_ref())
            .collect();
        for (t, record) in records.iter().enumerate() {
            let sample = record.to_sample()?;
            let response = sample.response.expect("an answer");
            let points = response.trace.expect("a trace");
            // The gripper now, then one point per keyframe to the episode's end.
            assert_eq!(points.len(), actions.len() - t + 1);
            let now = episode
                .camera
                .project(episode.steps[t].tcp_position_m)
                .unwrap()
                .to_int();
            assert_eq!((points[0].x, points[0].y), (now.x, now.y));
            for (k, action) in response.actions.iter().enumerate() {
                let at = episode
                    .camera
                    .project([action[0], action[1], action[2]])
                    .unwrap()
                    .to_int();
                assert_eq!(
                    (points[k + 1].x, points[k + 1].y),
                    (at.x, at.y),
                    "record {t}, action {k}"
                );
            }
        }
        Ok(())
    }

    #[test]
    fn history_is_zero_padded_at_the_start() {
        let joints = vec![vec![1.0, 1.0], vec![2.0, 2.0], vec![3.0, 3.0]];
        let options = RecordOptions {
            history: 3,
            ..RecordOptions::default()
        };
        let first = instruction_at(
            "Franka",
            SimControl::JointVelocity,
            "x",
            &joints,
            0,
            &options,
        );
        assert_eq!(
            first.history,
            vec![vec![0.0, 0.0], vec![0.0, 0.0], vec![1.0, 1.0]]
        );
        let last = instruction_at(
            "Franka",
            SimControl::JointVelocity,
            "x",
            &joints,
            2,
            &options,
        );
        assert_eq!(last.history, joints);
        assert_eq!(last.control, ControlPhrase::JointVelocity);
    }
}
