//! Camera geometry and 2-D visual traces for LLARVA.
//!
//! LLARVA's model answers with the *visual trace*: the end-effector's path from the current frame
//! to the end of the episode, projected into the input image as pixel points. This crate owns that
//! geometry, for the simulator's ground truth and for drawing the model's predictions:
//!
//! - [`Camera`]: a pinhole camera in the OpenCV convention (x right, y down, z forward; pixel
//!   `(i, j)` covers `[i, i+1) x [j, j+1)`), built from a look-at or a 3x4/4x4 extrinsic, with
//!   [`project`](Camera::project), [`unproject`](Camera::unproject), [`ray`](Camera::ray) and
//!   serde support;
//! - [`Trace`]: ordered pixel points tagged with their frame, built from an episode's positions,
//!   cut to `P_{t:N}` with [`Trace::from`], subsampled as the release does or by arc length;
//! - [`metrics`]: ADE, FDE, discrete Fréchet and DTW between a prediction and a ground truth;
//! - [`draw`]: traces over (upscaled) RGB frames, strips of frames, PNG files;
//! - batch versions on `ndarray` arrays: [`Camera::project_many`], [`episode_traces`], ...
//!
//! World units are metres, image units pixels. Nothing here panics on user input: bad values come
//! back as a [`TraceError`] that names them, and a point the camera cannot see is `None`.
//!
//! ```
//! use llarva_trace::{metrics, Camera, Trace};
//!
//! // The documented front view of a Franka workspace: world z up, robot base at the origin.
//! let cam = Camera::look_at([1.3, 0.0, 1.6], [0.3, 0.0, 0.8], [0.0, 0.0, 1.0], 45.0, 128, 128)?;
//! let episode: Vec<[f64; 3]> = (0..150)
//!     .map(|i| {
//!         let s = i as f64 / 149.0;
//!         [0.3 + 0.2 * s, -0.2 + 0.4 * s, 1.1 - 0.3 * s]
//!     })
//!     .collect();
//! let trace = Trace::from_positions(&cam, &episode)?;
//! let target = trace.from(10).subsample_release(30)?; // P_{10:N}, every 4th point
//! let text = target.to_int(); // what the model is taught to write
//! assert_eq!(text.len(), 35);
//! // Read back from text, the trace is off by at most half a pixel diagonal.
//! let read_back = Trace::from_int_pixels(&text);
//! assert!(metrics::frechet(&read_back, &target)? <= 0.5f64.hypot(0.5));
//! # Ok::<(), llarva_trace::TraceError>(())
//! ```

mod batch;
mod camera;
pub mod draw;
mod error;
pub mod metrics;
mod trace;
mod vec3;

pub use batch::episode_traces;
pub use camera::{Camera, Intrinsics, Ray};
pub use error::TraceError;
pub use trace::{IntPixel, Pixel, Trace, TracePoint};

// Keeps the README's example compiling and true.
#[cfg(doctest)]
#[doc = include_str!("../README.md")]
struct ReadmeDoctests;
