//! Camera geometry and 2-D visual traces for LLARVA.
//!
//! **Not built yet.** This crate will hold the pinhole camera (OpenCV convention), projection of
//! the end-effector's 3-D path into the image, trace resampling, trace metrics and overlays.
#![warn(missing_docs)]

/// Errors of the trace crate.
#[derive(Debug, thiserror::Error)]
pub enum TraceError {
    /// The requested feature is not built yet.
    #[error("llarva-trace is not built yet: {0}")]
    NotBuilt(&'static str),
}
