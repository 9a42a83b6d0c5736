//! A lightweight simulated robot workbench for LLARVA, built on rapier.
//!
//! **Not built yet.** This crate will hold a rapier3d world with a Franka Panda (and a Sawyer)
//! as multibody arms, a task suite in the spirit of RLBench (reach, pick and lift, stack, destack,
//! push buttons, slide block, open drawer, put in drawer), a deterministic CPU renderer behind
//! [`llarva-trace`](https://docs.rs/llarva-trace)'s camera, a scripted keyframe expert, an episode
//! recorder that writes LLaVA-format datasets, and the `Policy` trait with the evaluation loop
//! that scores policies by success rate.
//!
//! It will depend on `llarva-trace` only among its siblings.
#![warn(missing_docs)]

/// Errors of the simulator.
#[derive(Debug, thiserror::Error)]
pub enum SimError {
    /// The requested feature is not built yet.
    #[error("llarva-sim is not built yet: {0}")]
    NotBuilt(&'static str),
}
