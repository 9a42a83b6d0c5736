//! The crate's one error type.

use std::path::PathBuf;

use crate::Task;

/// An error from outside this crate (a model, a file writer), kept whole with its causes.
pub type BoxError = Box<dyn std::error::Error + Send + Sync + 'static>;

/// Everything that can go wrong in the simulator and its evaluations; each message names the
/// value at fault.
///
/// ```
/// use llarva_sim::{Robot, SimError};
///
/// let err = Robot::franka().tcp_pose(&[0.0, f64::NAN, 0.0, -1.0, 0.0, 1.0, 0.0]).unwrap_err();
/// assert!(matches!(err, SimError::NonFinite { .. }));
/// assert_eq!(
///     err.to_string(),
///     "joint positions must be finite, got [0.0, NaN, 0.0, -1.0, 0.0, 1.0, 0.0]"
/// );
/// ```
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum SimError {
    /// A command, pose or configuration holds NaN or an infinity.
    #[error("{what} must be finite, got {values:?}")]
    NonFinite {
        /// Which input.
        what: &'static str,
        /// The values given.
        values: Vec<f64>,
    },
    /// A vector has the wrong number of entries.
    #[error("{what} needs {expected} values, got {found}")]
    WrongLength {
        /// Which input.
        what: &'static str,
        /// Entries wanted.
        expected: usize,
        /// Entries given.
        found: usize,
    },
    /// A number is outside the range it must lie in.
    #[error("{what} must be in {range}, got {value}")]
    OutOfRange {
        /// Which input.
        what: &'static str,
        /// The range, in words.
        range: &'static str,
        /// The value given.
        value: f64,
    },
    /// A name (task, robot, control mode, colour) is not known.
    #[error("unknown {what} `{name}`; expected one of: {expected}")]
    UnknownName {
        /// What kind of name.
        what: &'static str,
        /// The name given.
        name: String,
        /// The names accepted.
        expected: &'static str,
    },
    /// An action of one control mode was sent to an environment running another.
    #[error("the environment runs {expected} control, but the action is {found} control")]
    ControlMismatch {
        /// The environment's mode.
        expected: &'static str,
        /// The action's mode.
        found: &'static str,
    },
    /// `step` was called before `reset` or after the episode ended.
    #[error("{0}")]
    EpisodeState(&'static str),
    /// A handle does not name anything in this world.
    #[error("{what} handle {index} is not in this world")]
    InvalidHandle {
        /// What kind of handle.
        what: &'static str,
        /// The handle's index.
        index: usize,
    },
    /// A policy failed for a reason of its own (a model that could not predict); the policy's
    /// error is the source, with its causes.
    #[error("policy `{policy}` failed")]
    Policy {
        /// The policy's name.
        policy: String,
        /// What went wrong inside it.
        #[source]
        source: BoxError,
    },
    /// The caller's per-episode callback of an evaluation failed (writing media, say).
    #[error("{what} failed")]
    Callback {
        /// What the callback was doing.
        what: String,
        /// Its error.
        #[source]
        source: BoxError,
    },
    /// One episode of an evaluation grid failed; the source says why.
    #[error("evaluating {task} (scene seed {scene_seed})")]
    Episode {
        /// The task.
        task: Task,
        /// The episode's scene seed.
        scene_seed: u64,
        /// What failed.
        #[source]
        source: Box<SimError>,
    },
    /// A shard is not `i/n` with `0 <= i < n`.
    #[error("shard `{0}` must be i/n with 0 <= i < n, e.g. 0/4")]
    BadShard(String),
    /// Evaluation reports that do not come from the same evaluation were merged.
    #[error(
        "report {index} (from 0) comes from another evaluation: its {field} differs from the \
         first report's"
    )]
    ReportMismatch {
        /// Which report, from 0, in the order given.
        index: usize,
        /// The first setting that differs (policy, model, robot, ...).
        field: &'static str,
    },
    /// The same episode appears twice among merged reports.
    #[error("episode {episode} of seed {seed_index} of {task} appears in two reports: were shards given twice?")]
    DuplicateEpisode {
        /// The task.
        task: Task,
        /// The seed index.
        seed_index: usize,
        /// The episode of that seed.
        episode: usize,
    },
    /// [`crate::merge`] was given no reports.
    #[error("no reports to merge")]
    NoReports,
    /// Merged reports are not the shards of one grid: a label that is not `i/n`, shards of
    /// different counts, or an episode that lies outside the grid the reports name.
    #[error("the reports are not shards of one evaluation: {0}")]
    MergeInvalid(String),
    /// Merged reports do not cover their grid (a shard is missing); `allow_partial` merges
    /// them anyway, marked partial.
    #[error(
        "the reports hold {found} of the grid's {expected} episodes (missing, for one: {missing}); \
         give every shard, or allow a partial merge"
    )]
    MergeIncomplete {
        /// Episodes the reports hold.
        found: usize,
        /// Episodes of the grid.
        expected: usize,
        /// One missing episode, in words.
        missing: String,
    },
    /// A policy returned an empty chunk of actions.
    #[error("policy `{0}` returned no actions")]
    EmptyChunk(String),
    /// A camera could not be built or used.
    #[error("camera: {0}")]
    Camera(#[from] llarva_trace::TraceError),
    /// Reading or writing a file failed.
    #[error("could not {action} {path}: {source}")]
    Io {
        /// What was being done ("write", "read", "rename").
        action: &'static str,
        /// The file or folder.
        path: PathBuf,
        /// What the operating system said.
        source: std::io::Error,
    },
    /// Encoding or decoding a PNG failed.
    #[error("could not {action} PNG {path}: {source}")]
    Png {
        /// "encode" or "decode".
        action: &'static str,
        /// The file.
        path: PathBuf,
        /// What the image codec said.
        source: image::ImageError,
    },
    /// A peer benchmark (MuJoCo's script) could not be run or read; the message names it.
    #[error("{0}")]
    Peer(String),
    /// A depth image is not the size of the frame it belongs to.
    #[error("the depth image {path} is {} x {}, the frame {} x {}", found.0, found.1, expected.0, expected.1)]
    DepthSize {
        /// The depth image's file.
        path: PathBuf,
        /// Its width and height, pixels.
        found: (u32, u32),
        /// The frame's.
        expected: (u32, u32),
    },
    /// A depth image that is not a 16-bit grey PNG in a regular file.
    #[error("the depth image {path} is {found}, not a 16-bit grey PNG (millimetres)")]
    DepthFormat {
        /// The depth image's file.
        path: PathBuf,
        /// What it is instead ("8-bit grey", "not a regular file").
        found: String,
    },
    /// A list of tasks names one twice.
    #[error("the task {0} is named twice")]
    DuplicateTask(&'static str),
    /// A file given as an evaluation report is not one.
    #[error("{path} is not an eval report: {source}")]
    ReportFile {
        /// The file.
        path: PathBuf,
        /// What serde said.
        source: serde_json::Error,
    },
    /// A shard report does not fit the others; the source says how.
    #[error("cannot merge {path}")]
    MergeFile {
        /// The shard's file.
        path: PathBuf,
        /// The mismatch ([`SimError::ReportMismatch`]).
        source: Box<SimError>,
    },
    /// An episode file is not valid JSON of the expected shape.
    #[error("episode file {path} is malformed: {source}")]
    Json {
        /// The file.
        path: PathBuf,
        /// What serde said.
        source: serde_json::Error,
    },
    /// An episode on disk contradicts itself.
    #[error("episode {path} is inconsistent: {reason}")]
    BadEpisode {
        /// The episode folder.
        path: PathBuf,
        /// What does not fit.
        reason: String,
    },
}

/// Errors unless every value is finite.
pub(crate) fn check_finite(what: &'static str, values: &[f64]) -> Result<(), SimError> {
    if values.iter().all(|v| v.is_finite()) {
        Ok(())
    } else {
        Err(SimError::NonFinite {
            what,
            values: values.to_vec(),
        })
    }
}
