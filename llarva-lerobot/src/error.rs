//! The crate's one error type.

use std::path::{Path, PathBuf};

/// What went wrong reading or converting a LeRobot dataset. Every variant names the file at
/// fault, and the episode where one is being read.
#[derive(Debug, thiserror::Error)]
pub enum LeRobotError {
    /// A file or folder could not be read or written.
    #[error("{}: {message}", path.display())]
    Io {
        /// The file or folder.
        path: PathBuf,
        /// What failed, with the system's reason.
        message: String,
    },
    /// A metadata file (`info.json`, a `.jsonl` table) is not what LeRobot writes.
    #[error("{}: {message}", path.display())]
    Json {
        /// The file.
        path: PathBuf,
        /// What is wrong, with the line where known.
        message: String,
    },
    /// The folder is a LeRobot dataset of a version this crate does not read.
    #[error(
        "{}: codebase_version {version:?} is not read (v3.0, as LeRobot 0.4 to 0.7 write it, and v2.1, as LeRobot 0.3 writes it, are)",
        path.display()
    )]
    UnknownVersion {
        /// `meta/info.json`.
        path: PathBuf,
        /// The version it names.
        version: String,
    },
    /// `info.json` names a storage format other than parquet (LeRobot 0.7's opt-in
    /// `"storage_format": "lance"`, or one unknown).
    #[error(
        "{}: storage_format {format:?} is not read; only parquet datasets are (LeRobot's default: write the dataset without storage_format=\"lance\")",
        path.display()
    )]
    StorageFormat {
        /// `meta/info.json`.
        path: PathBuf,
        /// The storage format it names.
        format: String,
    },
    /// A parquet file ends without its footer: the writer was killed or never finalized
    /// (LeRobot v3.0 writes the footers in `LeRobotDataset.finalize()`), or the copy is torn.
    #[error("{}{}: {message}", path.display(), episode_suffix(*episode))]
    Footer {
        /// The parquet file.
        path: PathBuf,
        /// The episode being read, if any.
        episode: Option<usize>,
        /// What the tail of the file holds instead.
        message: String,
    },
    /// A parquet file could not be decoded.
    #[error("{}{}: {message}", path.display(), episode_suffix(*episode))]
    Parquet {
        /// The parquet file.
        path: PathBuf,
        /// The episode being read, if any.
        episode: Option<usize>,
        /// The decoder's reason.
        message: String,
    },
    /// A column or a value has another shape than the features of `info.json` say.
    #[error("{}{}: {message}", path.display(), episode_suffix(*episode))]
    Shape {
        /// The file holding the value.
        path: PathBuf,
        /// The episode being read, if any.
        episode: Option<usize>,
        /// Which feature, what was expected and what was found.
        message: String,
    },
    /// The episodes table points outside the data: rows past a file's end, a range that
    /// disagrees with the episode's length, rows of another episode.
    #[error("{}: episode {episode}: {message}", path.display())]
    EpisodeRange {
        /// The data file (or the episodes table).
        path: PathBuf,
        /// The episode.
        episode: usize,
        /// Which range and what the data holds.
        message: String,
    },
    /// No episode of that index.
    #[error("{}: no episode {episode} (the dataset has {episodes})", path.display())]
    NoEpisode {
        /// The dataset folder.
        path: PathBuf,
        /// The index asked for.
        episode: usize,
        /// How many it holds.
        episodes: usize,
    },
    /// The camera asked for is not a feature of the dataset.
    #[error(
        "{}: no camera {key:?}; the dataset's cameras are {}",
        path.display(),
        list(available)
    )]
    MissingCamera {
        /// `meta/info.json`.
        path: PathBuf,
        /// The key asked for.
        key: String,
        /// The image and video features there are.
        available: Vec<String>,
    },
    /// A video camera's frames could not be decoded: no `ffmpeg` binary (the message says what
    /// to install), a broken or short mp4, frames of another size than declared.
    #[error("{}: episode {episode}: {message}", path.display())]
    VideoDecoder {
        /// The mp4 file.
        path: PathBuf,
        /// The episode being read.
        episode: usize,
        /// What failed, with the decoder's own words where it gave any.
        message: String,
    },
    /// A file, table or value is larger than the reader's [`crate::Limits`] allow.
    #[error("{}{}: {what} is {size}, over the limit of {limit}", path.display(), episode_suffix(*episode))]
    TooLarge {
        /// The file.
        path: PathBuf,
        /// The episode being read, if any.
        episode: Option<usize>,
        /// What is counted (bytes of a file, rows, frames).
        what: String,
        /// Its size.
        size: u64,
        /// The limit.
        limit: u64,
    },
    /// A frame's image does not decode.
    #[error("{}: episode {episode} frame {frame}: {message}", path.display())]
    Image {
        /// The file holding the image (a data parquet, or a PNG beside it).
        path: PathBuf,
        /// The episode.
        episode: usize,
        /// The frame index inside the episode.
        frame: usize,
        /// The decoder's reason.
        message: String,
    },
    /// Anything else that makes the dataset unreadable: a missing feature or column, a task
    /// index with no task.
    #[error("{}{}: {message}", path.display(), episode_suffix(*episode))]
    Invalid {
        /// The file at fault.
        path: PathBuf,
        /// The episode being read, if any.
        episode: Option<usize>,
        /// What is wrong.
        message: String,
    },
}

/// `Result` with [`LeRobotError`].
pub type Result<T> = std::result::Result<T, LeRobotError>;

fn episode_suffix(episode: Option<usize>) -> String {
    episode.map_or_else(String::new, |e| format!(": episode {e}"))
}

fn list(names: &[String]) -> String {
    if names.is_empty() {
        "none (the dataset has no image or video feature)".into()
    } else {
        names
            .iter()
            .map(|n| format!("{n:?}"))
            .collect::<Vec<_>>()
            .join(", ")
    }
}

impl LeRobotError {
    /// An [`LeRobotError::Io`] for `path`, its message `what` and the system's reason.
    pub(crate) fn io(path: &Path, what: &str, err: &std::io::Error) -> LeRobotError {
        LeRobotError::Io {
            path: path.to_path_buf(),
            message: format!("{what} ({err})"),
        }
    }

    /// An [`LeRobotError::Invalid`].
    pub(crate) fn invalid(
        path: &Path,
        episode: Option<usize>,
        message: impl Into<String>,
    ) -> LeRobotError {
        LeRobotError::Invalid {
            path: path.to_path_buf(),
            episode,
            message: message.into(),
        }
    }

    /// An [`LeRobotError::Shape`].
    pub(crate) fn shape(
        path: &Path,
        episode: Option<usize>,
        message: impl Into<String>,
    ) -> LeRobotError {
        LeRobotError::Shape {
            path: path.to_path_buf(),
            episode,
            message: message.into(),
        }
    }
}
