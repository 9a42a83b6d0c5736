//! Demonstrations as a LeRobot dataset (`llarva demos --format lerobot`): each kept episode
//! becomes one episode of a v3.0 image-mode dataset ([`llarva_lerobot::DatasetWriter`]), so
//! this simulator's demos can train any LeRobot policy.
//!
//! The mapping, per step that has an action (an episode of n actions gives n frames; the last
//! state, which no action follows, is left out, as LeRobot records observation and action
//! pairs):
//! - `observation.images.front`: the front camera's frame;
//! - `observation.state`: the state the instructions' history holds
//!   ([`crate::records::state_of`]): the measured joint positions, or in keyframe control the
//!   measured gripper pose as a keyframe writes it (`x, y, z, roll, pitch, yaw, gripper_open`);
//! - `action`: the action applied after the frame, arm values then the gripper, named by the
//!   control mode;
//! - the task: the episode's training phrasing; `robot_type`: the robot's name.
//!
//! `fps` is the control rate (20) in the per-tick modes. In keyframe control a frame is the
//! start of a keyframe segment, whose length varies, so no rate is true; the dataset says 1.
//! Importing such a dataset back (`llarva data import lerobot DIR --control "..."`, with the
//! mode named) gives the instructions and actions `llarva demos` writes, without the trace.

use std::path::Path;

use llarva_lerobot::{DatasetWriter, FrameToWrite, WriteSummary, WriterOptions};
use llarva_sim::{ControlMode, EnvConfig, Episode, Pose};

use crate::records::state_of;

/// The names of a state's elements: joints, or the keyframe pose and the gripper.
fn state_names(control: ControlMode, dof: usize) -> Vec<String> {
    if control.is_keyframe() {
        pose_names()
    } else {
        (1..=dof).map(|j| format!("joint_{j}")).collect()
    }
}

fn pose_names() -> Vec<String> {
    ["x", "y", "z", "roll", "pitch", "yaw", "gripper_open"]
        .map(String::from)
        .to_vec()
}

/// The names of an action's elements in `control` for a robot of `dof` joints.
fn action_names(control: ControlMode, dof: usize) -> Vec<String> {
    match control {
        ControlMode::EndEffectorKeyframe => pose_names(),
        ControlMode::DeltaEndEffector => ["dx", "dy", "dz", "drx", "dry", "drz", "gripper_open"]
            .map(String::from)
            .to_vec(),
        _ => {
            let mut names = state_names(control, dof);
            names.push("gripper_open".into());
            names
        }
    }
}

/// A LeRobot dataset of demos being written at `out`.
pub(crate) struct LeRobotSink {
    writer: DatasetWriter,
    control: ControlMode,
}

impl LeRobotSink {
    /// Begins the dataset for episodes played under `config`.
    pub(crate) fn create(out: &Path, config: &EnvConfig) -> anyhow::Result<LeRobotSink> {
        let control = config.control;
        let dof = config.robot.robot().dof();
        let fps = if control.is_keyframe() {
            1
        } else {
            (1.0 / config.physics.control_dt_s).round().max(1.0) as u32
        };
        let options = WriterOptions {
            robot_type: Some(config.robot.to_string()),
            ..WriterOptions::new(
                fps,
                config.camera.width,
                config.camera.height,
                state_names(control, dof),
                action_names(control, dof),
            )
        };
        Ok(LeRobotSink {
            writer: DatasetWriter::create(out, options)?,
            control,
        })
    }

    /// Adds one episode; returns the frames written.
    pub(crate) fn add(&mut self, episode: &Episode) -> anyhow::Result<usize> {
        let frames: Vec<FrameToWrite<'_>> = episode
            .steps
            .iter()
            .zip(&episode.frames)
            .filter_map(|(step, image)| {
                let action = step.action.as_ref()?;
                let [x, y, z, w] = step.tcp_orientation_xyzw;
                let tcp = Pose {
                    translation: step.tcp_position_m.into(),
                    rotation: llarva_sim::glam::DQuat::from_xyzw(x, y, z, w),
                };
                let state = state_of(self.control, &step.joint_positions, &tcp, step.gripper_open);
                Some(FrameToWrite {
                    image,
                    state: state.iter().map(|&v| v as f32).collect(),
                    action: action.iter().map(|&v| v as f32).collect(),
                })
            })
            .collect();
        let task = episode
            .descriptions
            .first()
            .map_or_else(|| episode.task.to_string(), Clone::clone);
        self.writer.add_episode(&task, &frames)?;
        Ok(frames.len())
    }

    /// Writes the metadata and puts the dataset in place.
    pub(crate) fn finish(self) -> anyhow::Result<WriteSummary> {
        Ok(self.writer.finish()?)
    }
}
