//! The bridges between the llarva-rs libraries that no library can hold alone, since each
//! needs two of them: a learned model acting in the simulator (one policy type per kind of
//! model, [`LlarvaPolicy`], [`ImageBcPolicy`] and [`KeyframePolicy`], and [`ModelSource`],
//! which reads a model folder once and loads the policy it holds), simulated episodes written
//! as LLaVA records ([`records`]) and whole demonstration datasets ([`demos`]) and their
//! validation ([`dataset`]), one frame and one instruction answered by whatever model a folder
//! holds ([`predict`]), LeRobot datasets as training data ([`lerobot`]), the media of
//! played episodes ([`media`]), the loss curves and summaries of training runs ([`plot`],
//! [`runs`]), the benchmarks that join libraries
//! ([`mod@bench`]: the simulator beside MuJoCo, the training steps beside PyTorch), and the control mode as the simulator runs it and as an
//! instruction writes it ([`control`]). The `llarva` binary is built on them; a Rust program can
//! use them the same way.
//!
//! ```no_run
//! use std::path::Path;
//!
//! use llarva_bridge::{ModelSource, PolicyChoice};
//! use llarva_sim::{evaluate_grid, ControlMode, EnvConfig, EvalGrid, EvalOptions, Task};
//!
//! // The shipped default model (run from a checkout's root) with its default adapter, in the
//! // control mode it was trained for, as `llarva eval --sim` loads it.
//! let model = Path::new("models/llarva-tiny");
//! let source = ModelSource::resolve(PolicyChoice::Model, Some(model), None)?;
//! let config = EnvConfig {
//!     control: source.trained_control().unwrap_or(ControlMode::JointVelocity),
//!     ..EnvConfig::default()
//! };
//! let policy = source.load(&config)?;
//! let grid = EvalGrid {
//!     episodes: 2,
//!     seeds: 1,
//!     ..EvalGrid::new(vec![Task::ReachTarget])
//! };
//! let report = evaluate_grid(&grid, &config, |_| policy.duplicate(), &EvalOptions::default())?;
//! println!("{}", report.table());
//! # Ok::<(), anyhow::Error>(())
//! ```
//!
//! The dependency arrows of the workspace stay one way: this crate uses all the others and
//! none uses it.
#![warn(missing_docs)]

pub mod bench;
pub mod control;
pub mod dataset;
pub mod demos;
pub mod keyframe;
pub mod lerobot;
pub mod media;
pub mod models;
pub mod plot;
mod policy;
pub mod predict;
pub mod records;
pub mod runs;

pub use policy::{
    hold_action, ImageBcPolicy, KeyframePolicy, LlarvaPolicy, LoadedPolicy, ModelEpisodeStats,
    ModelKind, ModelSource, PolicyChoice, TaskModels,
};
