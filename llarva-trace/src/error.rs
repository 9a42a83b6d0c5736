use std::path::PathBuf;

/// Everything that can go wrong in this crate; each message names the value at fault.
///
/// ```
/// use llarva_trace::{Trace, TraceError};
///
/// let err = Trace::default().resample_arc_length(0).unwrap_err();
/// assert!(matches!(err, TraceError::InvalidCount { count: 0, .. }));
/// assert_eq!(err.to_string(), "a resampled trace needs at least 2 points, got 0");
/// ```
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum TraceError {
    /// An intrinsic parameter (focal length or principal point, in pixels) is out of range.
    #[error("camera intrinsic `{name}` must be {requirement}, got {value}")]
    InvalidIntrinsic {
        /// Which parameter: `fx`, `fy`, `cx` or `cy`.
        name: &'static str,
        /// What the parameter must be.
        requirement: &'static str,
        /// The value given, in pixels.
        value: f64,
    },
    /// The image size is zero in one dimension.
    #[error("image size must be at least 1x1 pixels, got {width}x{height}")]
    InvalidImageSize {
        /// Width in pixels.
        width: u32,
        /// Height in pixels.
        height: u32,
    },
    /// The vertical field of view is not strictly between 0 and 180 degrees.
    #[error("vertical field of view must be in (0, 180) degrees, got {0}")]
    InvalidFieldOfView(f64),
    /// A 3-D input (eye, target, up, a position, a matrix entry) is NaN or infinite.
    #[error("{what} must be finite, got {value:?}")]
    NonFinite {
        /// Which input.
        what: String,
        /// The values given.
        value: Vec<f64>,
    },
    /// The look-at eye and target coincide, so there is no viewing direction.
    #[error("look-at eye and target coincide at {0:?} (metres)")]
    EyeAtTarget([f64; 3]),
    /// The up vector is zero or parallel to the viewing direction.
    #[error("up vector {up:?} is zero or parallel to the viewing direction {forward:?}")]
    DegenerateUp {
        /// The up vector given.
        up: [f64; 3],
        /// The unit viewing direction from eye to target.
        forward: [f64; 3],
    },
    /// The 3x3 block of a pose matrix is not a proper rotation.
    #[error(
        "pose rotation {rotation:?} is not a proper rotation \
         (max |R R^T - I| = {orthogonality_error:.3e}, det = {determinant})"
    )]
    NotARotation {
        /// The 3x3 block given, row-major.
        rotation: [[f64; 3]; 3],
        /// The largest entry of `|R Rᵀ - I|`.
        orthogonality_error: f64,
        /// The determinant, +1 for a rotation.
        determinant: f64,
    },
    /// The last row of a 4x4 pose matrix is not `[0, 0, 0, 1]`.
    #[error("last row of a 4x4 pose must be [0, 0, 0, 1], got {0:?}")]
    NotHomogeneous([f64; 4]),
    /// A depth for unprojection is not a positive finite number of metres.
    #[error("depth must be positive and finite (metres), got {0}")]
    InvalidDepth(f64),
    /// A pixel coordinate is NaN or infinite.
    #[error("pixel coordinates must be finite, got ({x}, {y})")]
    NonFinitePixel {
        /// Horizontal coordinate in pixels.
        x: f64,
        /// Vertical coordinate in pixels.
        y: f64,
    },
    /// Trace frame indices go backwards.
    #[error(
        "trace frames must not decrease: point {index} has frame {frame} after frame {previous}"
    )]
    FramesDecrease {
        /// Position of the offending point in the trace.
        index: usize,
        /// Frame of the point before it.
        previous: usize,
        /// Frame of the offending point.
        frame: usize,
    },
    /// A requested point count is too small.
    #[error("{what} needs at least {min} points, got {count}")]
    InvalidCount {
        /// What was asked for.
        what: &'static str,
        /// Smallest count accepted.
        min: usize,
        /// Count given.
        count: usize,
    },
    /// A trace given to a metric or resampler has no points.
    #[error("the {0} trace is empty (0 points)")]
    EmptyTrace(&'static str),
    /// An ndarray input has the wrong shape.
    #[error("expected {expected} array, got shape {found:?}")]
    Shape {
        /// Shape wanted, in words.
        expected: &'static str,
        /// Shape given.
        found: Vec<usize>,
    },
    /// Two batch inputs that go together have different lengths.
    #[error("{pixels} pixels but {depths} depths; they must match")]
    LengthMismatch {
        /// Rows of the pixel array.
        pixels: usize,
        /// Length of the depth array.
        depths: usize,
    },
    /// An overlay scale factor is zero.
    #[error("overlay scale must be at least 1, got {0}")]
    InvalidScale(u32),
    /// An overlay style length is negative, not finite, too large, or a zero dash.
    #[error("overlay style `{field}` must be finite and in [0, 16384] output pixels (dash_px above 0), got {value}")]
    InvalidStyle {
        /// Which field of the style.
        field: &'static str,
        /// The value given, output pixels.
        value: f64,
    },
    /// An output image would be empty or exceed the size this crate draws (16384 pixels a side).
    #[error("output image of {width}x{height} pixels is empty or too large (1 to 16384 a side)")]
    ImageTooLarge {
        /// Width asked for, in pixels.
        width: u64,
        /// Height asked for, in pixels.
        height: u64,
    },
    /// A strip was asked for with no frames.
    #[error("a strip needs at least one frame, got 0")]
    NoFrames,
    /// Writing a PNG failed.
    #[error("could not write PNG to {path}: {source}")]
    Png {
        /// Where the PNG was to go.
        path: PathBuf,
        /// What the encoder or file system reported.
        source: image::ImageError,
    },
}
