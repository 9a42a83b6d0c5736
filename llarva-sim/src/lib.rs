//! A lightweight simulated robot workbench for LLARVA, built on rapier: a Franka Panda (or a
//! Sawyer) as a rapier multibody, eight RLBench-style tasks, a CPU ray-casting renderer, a
//! scripted keyframe expert, an episode recorder, and the [`Policy`] trait with [`evaluate`].
//!
//! **What it guarantees.** The same task, seed, robot, control mode and actions give the same
//! trajectory and bit-identical images, on every run of the same build: scenes are drawn from
//! this crate's own [`SimRng`], rapier runs single-threaded, and nothing reads a clock. Bad input
//! (a NaN or infinite command, a wrong-length vector, an unknown name) is an [`SimError`] that
//! names the value, and leaves the world as it was. Joint commands are clamped to the joint
//! position and speed limits.
//!
//! **How it is organized.**
//! - [`Robot`]: robots as data (a kinematic table, limits, link radii, a gripper) with forward
//!   kinematics, the Jacobian and damped-least-squares IK that respects the limits.
//! - [`World`]: rapier's sets holding the arm (a multibody with position motors; the fingers
//!   are colliders of its last link that slide until they meet something), the table and
//!   objects named by [`ObjectHandle`]s, built with
//!   [`ObjectBuilder`]; closing the gripper on a graspable object welds it to the hand.
//! - [`render`]: colour, depth and segmentation through a [`Camera`] from `llarva-trace`;
//!   [`write_depth_png`] and [`read_depth_png`] keep a depth image as a 16-bit PNG in mm.
//! - [`Task`] and [`Scene`]: scenes from seeds, instructions, success conditions, keyframes.
//! - [`Env`]: a world, a scene, a camera and a [`ControlMode`], stepped by [`Action`]s at 20 Hz
//!   with physics substeps; in keyframe control ([`ControlMode::EndEffectorKeyframe`]) an
//!   action is the next TCP pose, reached by the segment planner over many ticks.
//! - [`ExpertPolicy`], [`RandomPolicy`]; [`record_episode`] and [`Episode`] for datasets on
//!   disk; [`record_episode_with`] and [`ActionNoise`] for demos that show the way back from
//!   off-path states; [`record_episode_labelled`] for the expert's lessons on the states
//!   another policy reaches (DAgger).
//! - Evaluation: [`play_episode`] (the one episode loop) and [`evaluate`] over a list of seeds;
//!   [`EvalGrid`] (tasks x seeds x episodes, scene seeds from [`EVAL_SEED_BASE`], [`Shard`]s)
//!   played by [`evaluate_grid`] on worker threads into an [`EvalReport`] with plain-text and
//!   Markdown tables; [`merge`] joins the reports of shards; [`probe_keyframes`] measures how
//!   far a policy's keyframes are from the expert's, open loop. The `evaluate` example
//!   (`cargo run -p llarva-sim --example evaluate`) scores the expert and the random policy
//!   on two tasks.
//!
//! ```
//! use llarva_sim::{evaluate, success_rate, ControlMode, EnvConfig, ExpertPolicy, RobotKind, Task};
//!
//! let config = EnvConfig {
//!     robot: RobotKind::Franka,
//!     control: ControlMode::JointVelocity,
//!     render_images: false, // physics only; observations carry no frame
//!     ..EnvConfig::default()
//! };
//! let outcomes = evaluate(&mut ExpertPolicy::new(), &config, Task::PickAndLift, &[0, 1])?;
//! assert_eq!(success_rate(&outcomes), 1.0);
//! # Ok::<(), llarva_sim::SimError>(())
//! ```
//!
//! **What it is not.** Not RLBench: the arm's links are seen but collide with nothing (only the
//! hand touches the scene), grasping is a weld rather than friction, and the shapes are boxes,
//! capsules, balls and cylinders. The Sawyer carries the Franka's gripper.
#![warn(missing_docs)]

pub mod bench;
mod control;
mod depth_png;
mod env;
mod error;
mod eval;
pub mod keyframe;
mod math;
mod policy;
mod raycast;
mod record;
mod render;
mod rng;
mod robot;
mod tasks;
mod world;

pub use control::{Action, ControlMode};
pub use depth_png::{depth_to_png, read_depth_png, write_depth_png, DepthPng};
pub use env::{CameraSpec, Env, EnvConfig, Observation, StepOutcome};
pub use error::{BoxError, SimError};
pub use eval::{
    evaluate, evaluate_grid, evaluate_grid_with, merge, merge_files, merge_with, play_episode,
    probe_keyframes, probe_keyframes_with, read_report, success_rate, summarize, EpisodeEvent,
    EpisodeOutcome, EvalGrid, EvalJob, EvalOptions, EvalReport, KeyframeError, MergeOptions,
    PlayedEpisode, ProbeOptions, ProbeReport, ProbeSummary, Run, Shard, TaskSummary,
    EVAL_SEED_BASE, MAX_GRID_EPISODES, MAX_REPORT_BYTES, SEED_STRIDE,
};
pub use glam;
pub use keyframe::{
    keyframe_pose, keyframe_values, KeyframeSettings, SegmentEnd, KEYFRAME_ACTION_LEN,
};
pub use llarva_trace::Camera;
pub use math::{smoothstep, Pose};
pub use policy::{keyframe_action, ExpertPolicy, Policy, PolicyCounts, RandomPolicy};
pub use record::{
    frame_name, record_episode, record_episode_labelled, record_episode_with, ActionNoise, Episode,
    StepRecord, EPISODE_FORMAT_VERSION,
};
pub use render::{render, Frame, RenderSettings, VisibleObject};
pub use rng::SimRng;
pub use robot::{Gripper, IkOptions, IkSolution, Joint, Robot, RobotKind};
pub use tasks::{down, Keyframe, Scene, Task, PALETTE};
pub use world::*;

/// Results of this crate.
pub type Result<T, E = SimError> = std::result::Result<T, E>;

// Keeps the README's example compiling and true.
#[cfg(doctest)]
#[doc = include_str!("../README.md")]
struct ReadmeDoctests;
