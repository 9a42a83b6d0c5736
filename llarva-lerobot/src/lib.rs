//! Reading LeRobot datasets, and their frames as LLARVA records.
//!
//! [LeRobot](https://github.com/huggingface/lerobot) keeps robot demonstrations as a folder:
//! `meta/info.json` (features, frame rate, path templates), a tasks table, an episodes table,
//! and parquet files of rows (a camera frame, `observation.state`, `action`, timestamps and
//! indices). This crate reads such a folder, as LeRobot 0.4 to 0.7 write it (codebase v3.0)
//! and as LeRobot 0.3 writes it (v2.1), in image mode (the frames are PNG bytes inside the
//! parquet files or, in v2.1, files LeRobot left beside them) and in video mode. It promises no panic on any
//! input: a bad file is a [`LeRobotError`] naming the file and the episode, and sizes and
//! counts are checked against [`Limits`] before anything is allocated for them.
//!
//! ```
//! use llarva_lerobot::Dataset;
//!
//! let dir = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/fixtures/lerobot-0.3.3/image");
//! let dataset = Dataset::open(dir)?;
//! for episode in dataset.episodes() {
//!     println!("episode {}: {:?}, {} frames", episode.index, episode.task(), episode.length);
//! }
//! let camera = dataset.camera(None)?.to_string(); // the first image feature
//! let frames = dataset.read_episode(0, Some(&camera))?;
//! assert_eq!(frames[3].action[0], -30.0);
//! assert_eq!(frames[3].timestamp_s as f32, 0.3);
//! # Ok::<(), llarva_lerobot::LeRobotError>(())
//! ```
//!
//! [`records`] turns an episode's frames into LLARVA instruction records (the task, the last
//! h states, the next n actions; no visual trace), and [`import`] writes a whole dataset as a
//! LLaVA records folder, as `llarva data import lerobot` does.
//!
//! [`DatasetWriter`] writes a dataset (v3.0, image mode) that LeRobot's own
//! `LeRobotDataset(repo_id, root=DIR)` loads, as `llarva demos --format lerobot` does.
//!
//! # Video mode
//!
//! A video camera's frames are in mp4 files (AV1 as LeRobot writes them, or H.264), which
//! [`Dataset::read_episode`] decodes with the **`ffmpeg` binary** (no AV1 decoder builds from
//! crates.io on stable Rust without an assembler or a C library; ffmpeg is one package
//! everywhere, and what LeRobot's own video backends wrap). It seeks to the episode's
//! `from_timestamp`, converts to RGB (BT.601 where the file names no matrix, as LeRobot's do),
//! gives the row with timestamp `t` decoded frame `round(t * fps)`, and keeps each frame as a
//! PNG, as image mode holds them. Without ffmpeg on `PATH` (or in `LLARVA_FFMPEG`), reading a
//! video camera is [`LeRobotError::VideoDecoder`] saying what to install.
//!
//! Not read: LeRobot 0.7's opt-in lance storage ([`LeRobotError::StorageFormat`]). Nothing
//! here writes video.
#![warn(missing_docs)]

mod dataset;
mod error;
mod frame;
pub mod import;
mod info;
mod meta;
pub mod records;
mod rows;
mod table;
mod video;
pub mod write;

pub use dataset::{is_lerobot_dataset, Dataset};
pub use error::{LeRobotError, Result};
pub use frame::{EncodedImage, Frame};
pub use info::{CodebaseVersion, Feature, Info};
pub use meta::{Episode, ACTION, STATE};
pub use write::{DatasetWriter, FrameToWrite, WriteSummary, WriterOptions};

/// Caps on what a reader allocates for, checked before reading: a dataset that needs more is
/// refused with [`LeRobotError::TooLarge`] naming the file, what was counted and the cap.
///
/// ```
/// use llarva_lerobot::{Dataset, LeRobotError, Limits};
/// let dir = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/fixtures/lerobot-0.4.4/image");
/// let limits = Limits { episode_frames: 10, ..Limits::default() };
/// let refused = Dataset::open_with_limits(dir, limits).unwrap_err();
/// assert!(matches!(refused, LeRobotError::TooLarge { .. }), "{refused}");
/// ```
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Limits {
    /// Bytes of a metadata text file (`info.json`, a `.jsonl` table). Default 64 MiB.
    pub metadata_bytes: u64,
    /// Bytes of one parquet file (read a row group at a time, never whole). Default 1 TiB.
    pub parquet_file_bytes: u64,
    /// Bytes of a parquet file's footer metadata. Default 64 MiB.
    pub parquet_metadata_bytes: u64,
    /// Uncompressed bytes of one row group, as its metadata states. Default 4 GiB.
    pub row_group_bytes: u64,
    /// Episodes in a dataset. Default 10 million.
    pub episodes: usize,
    /// Tasks in a dataset. Default 1 million.
    pub tasks: usize,
    /// Frames in one episode. Default 1 million.
    pub episode_frames: usize,
    /// Bytes of one encoded frame. Default 64 MiB.
    pub image_bytes: u64,
    /// Bytes of the encoded frames of one episode read at once. Default 8 GiB.
    pub episode_image_bytes: u64,
    /// Pixels on a side of a frame, read from its header before decoding. Default 8192.
    pub image_side: u32,
}

impl Default for Limits {
    fn default() -> Self {
        const MIB: u64 = 1 << 20;
        Limits {
            metadata_bytes: 64 * MIB,
            parquet_file_bytes: 1 << 40,
            parquet_metadata_bytes: 64 * MIB,
            row_group_bytes: 4 << 30,
            episodes: 10_000_000,
            tasks: 1_000_000,
            episode_frames: 1_000_000,
            image_bytes: 64 * MIB,
            episode_image_bytes: 8 << 30,
            image_side: 8192,
        }
    }
}
