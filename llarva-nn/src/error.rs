//! The crate's one error type.
use std::path::PathBuf;

/// Errors of the layers, files and training loop. Each names the file, value or tensor at
/// fault.
#[derive(Debug, thiserror::Error)]
pub enum NnError {
    /// A tensor operation failed (shape mismatch, missing weight, ...).
    #[error("tensor error: {0}")]
    Candle(#[from] candle_core::Error),
    /// A file could not be read or written.
    #[error("{}: {source}", path.display())]
    Io {
        /// The file at fault.
        path: PathBuf,
        /// The underlying error.
        source: std::io::Error,
    },
    /// A JSON file did not deserialize.
    #[error("{}: invalid JSON: {source}", path.display())]
    Json {
        /// The file at fault.
        path: PathBuf,
        /// The underlying error.
        source: serde_json::Error,
    },
    /// An image could not be read or decoded.
    #[error("image {}: {source}", path.display())]
    Image {
        /// The file at fault (empty for an in-memory image).
        path: PathBuf,
        /// The underlying error.
        source: image::ImageError,
    },
    /// A configuration value is out of range or inconsistent.
    #[error("invalid configuration: {0}")]
    Config(String),
    /// A training batch was empty or malformed.
    #[error("invalid training data: {0}")]
    Data(String),
    /// A checkpoint's `run_data.json` records other data than the run was given.
    #[error("{message}")]
    OtherData {
        /// The checkpoint folder.
        checkpoint: PathBuf,
        /// What differs, naming the checkpoint and both data sets.
        message: String,
    },
    /// An image file could not be opened or read.
    #[error("cannot read image {}: {source}", path.display())]
    ImageUnreadable {
        /// The file.
        path: PathBuf,
        /// The I/O error.
        source: std::io::Error,
    },
    /// An image file has no bytes.
    #[error("image {} is an empty file", path.display())]
    ImageEmpty {
        /// The file.
        path: PathBuf,
    },
    /// An image file's bytes are not a format the crate decodes.
    #[error("{} is not a PNG or JPEG image", path.display())]
    ImageFormat {
        /// The file.
        path: PathBuf,
    },
    /// An image header claims a size beyond [`crate::MAX_IMAGE_SIDE_PX`].
    #[error("image {} claims to be {width}x{height} pixels; the limit is {} on each side", path.display(), crate::MAX_IMAGE_SIDE_PX)]
    ImageTooLarge {
        /// The file.
        path: PathBuf,
        /// Claimed width in pixels.
        width: u32,
        /// Claimed height in pixels.
        height: u32,
    },
    /// An image header or its pixel data is broken (a truncated file, say).
    #[error("image {} cannot be decoded ({message}); is the file truncated or corrupt?", path.display())]
    ImageCorrupt {
        /// The file.
        path: PathBuf,
        /// The decoder's message.
        message: String,
    },
    /// The training loss stopped being a finite number.
    #[error("the loss became {loss} at step {step}; lower the learning rate (now {peak_lr}) and resume from the last checkpoint")]
    Diverged {
        /// The step whose loss is not finite.
        step: usize,
        /// The loss.
        loss: f32,
        /// The schedule's peak learning rate.
        peak_lr: f64,
    },
    /// A name that a folder's own file gives (a default adapter, an ensemble member) is not a
    /// relative name inside the folder; refused as written, before anything is opened.
    #[error("{name:?} is not a name inside {}: {why}", folder.display())]
    NameOutsideFolder {
        /// The name as written (cut when long).
        name: String,
        /// The folder it should lie in.
        folder: PathBuf,
        /// Which rule it breaks.
        why: &'static str,
    },
    /// A file or folder of a folder leads out of it through a symlink.
    #[error("{} leads out of {} through a symlink", path.display(), folder.display())]
    LeavesFolder {
        /// The path inside the folder, as named.
        path: PathBuf,
        /// The folder it should lie in.
        folder: PathBuf,
    },
    /// Something to be read as a file is a folder, a FIFO, a socket or a device.
    #[error("{} is not a regular file (a folder, a FIFO or a device)", path.display())]
    NotAFile {
        /// The path.
        path: PathBuf,
    },
    /// A file holds more bytes than a file of its kind may.
    #[error("{} holds {bytes} bytes, more than the {cap} bytes a file of its kind may hold", path.display())]
    FileTooLarge {
        /// The file.
        path: PathBuf,
        /// Its size (at least `cap + 1` when it grew while read).
        bytes: u64,
        /// The cap for its kind.
        cap: u64,
    },
    /// Another process holds the output folder's lock ([`crate::OutLock`]): one writer per
    /// output folder.
    #[error("{} is being written by another llarva process (pid {pid}, lock file {}); wait for it to finish or choose another output folder", out.display(), lock.display())]
    OutputLocked {
        /// The output folder.
        out: PathBuf,
        /// Its lock file.
        lock: PathBuf,
        /// The holder's process id, as it wrote it into the lock file ("unknown" when
        /// unreadable).
        pid: String,
    },
    /// An error of the model being trained or loaded (its loss, its own files), passed
    /// through a [`Trainable`](crate::Trainable) method.
    #[error(transparent)]
    Model(Box<dyn std::error::Error + Send + Sync>),
    /// An operation on a named file or folder failed; `context` says which and what.
    #[error("{context}: {source}")]
    Context {
        /// What was being done, naming the file or folder ("cannot load the model in DIR").
        context: String,
        /// Why it failed.
        source: Box<NnError>,
    },
}

/// The crate's result type.
pub type Result<T> = std::result::Result<T, NnError>;

impl NnError {
    /// This error with `context` before it (a sentence fragment naming the file or folder).
    pub fn context(self, context: impl Into<String>) -> NnError {
        NnError::Context {
            context: context.into(),
            source: Box::new(self),
        }
    }

    /// The error of a model's own code, kept whole (its message and source chain).
    pub fn model(error: impl std::error::Error + Send + Sync + 'static) -> NnError {
        NnError::Model(Box::new(error))
    }

    /// An I/O error naming `path`.
    pub fn io(path: impl Into<PathBuf>, source: std::io::Error) -> NnError {
        NnError::Io {
            path: path.into(),
            source,
        }
    }
}
