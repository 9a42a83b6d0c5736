//! A whole LeRobot dataset written as a LLaVA records folder, as `llarva data import
//! lerobot` does.
//!
//! The folder holds `annotations.json` (the records of [`crate::records::episode_records`],
//! a JSON array) and the camera's frames as `episodes/episode_NNNNNN/<camera>/frame_NNNNNN.png`,
//! their bytes as the dataset stores them (no decoding and re-encoding: bit-exact, and
//! fast). Records of one episode share the image's grandparent folder, which is what
//! training's validation split groups by, so whole episodes are held out.
//!
//! The write is atomic: everything goes to a temporary folder beside the destination, which
//! is renamed onto it at the end; an interrupted import leaves no half folder at the
//! destination (the temporary one, `.NAME.import-PID`, is removed on error).

use std::path::{Path, PathBuf};

use llarva_prompt::{write_dataset, Layout, Record};
use serde::Serialize;

use crate::dataset::Dataset;
use crate::error::{LeRobotError, Result};
use crate::frame::Frame;
use crate::meta::Episode;
use crate::records::{episode_records, RecordOptions};

/// What [`import`] reads and how it maps it.
#[derive(Debug, Clone, PartialEq)]
pub struct ImportOptions {
    /// The camera key (`--camera`); `None` takes the first image feature of `info.json`.
    pub camera: Option<String>,
    /// The robot named in the instructions (`--robot`); `None` takes `robot_type`.
    pub robot: Option<String>,
    /// The control mode named in the instructions (`--control`); `None` takes absolute
    /// joint positions.
    pub control: Option<String>,
    /// States in each instruction's history (h).
    pub history: usize,
    /// Actions in each answer (n).
    pub steps: usize,
}

impl ImportOptions {
    /// The camera key and record options these options give for `dataset`: the camera asked
    /// for or the first one, the robot given or `robot_type`, the control mode given or
    /// absolute joint positions ([`RecordOptions::for_dataset`]), h and n as given.
    ///
    /// ```
    /// use llarva_lerobot::{import::ImportOptions, Dataset};
    /// let dir = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/fixtures/lerobot-0.4.4/image");
    /// let options = ImportOptions { history: 2, ..ImportOptions::default() };
    /// let (camera, records) = options.resolve(&Dataset::open(dir)?)?;
    /// assert_eq!((camera.as_str(), records.history), ("observation.images.front", 2));
    /// # Ok::<(), llarva_lerobot::LeRobotError>(())
    /// ```
    ///
    /// # Errors
    /// As [`Dataset::camera`] and [`RecordOptions::for_dataset`].
    pub fn resolve(&self, dataset: &Dataset) -> Result<(String, RecordOptions)> {
        let camera = dataset.camera(self.camera.as_deref())?.to_string();
        let mut records =
            RecordOptions::for_dataset(dataset, self.robot.as_deref(), self.control.as_deref())?;
        records.history = self.history;
        records.steps = self.steps;
        Ok((camera, records))
    }
}

/// The path of frame `t` of episode `episode`, relative to a records folder, as an import
/// writes it and its records name it: `episodes/episode_NNNNNN/<camera>/frame_NNNNNN.<ext>`.
/// Records of one episode share its grandparent folder, which training's validation split
/// groups by.
///
/// ```
/// let path = llarva_lerobot::import::frame_path(2, "observation.images.front", 7, "png");
/// assert_eq!(path, "episodes/episode_000002/observation.images.front/frame_000007.png");
/// ```
pub fn frame_path(episode: usize, camera: &str, t: usize, extension: &str) -> String {
    format!("episodes/episode_{episode:06}/{camera}/frame_{t:06}.{extension}")
}

/// Reads every episode of `dataset` with the frames of `camera` and maps it to records
/// ([`episode_records`], frame `t` named by [`frame_path`]), handing each to `each`: the
/// episode, its frames, and its records, record `t` being frame `t`'s (the frames with fewer
/// than n actions after them, at the end, make none). One episode is in memory at a time.
/// Returns how many frames made no record.
///
/// ```
/// use llarva_lerobot::{import::{for_each_episode, ImportOptions}, Dataset};
/// let dataset = Dataset::open(concat!(env!("CARGO_MANIFEST_DIR"), "/tests/fixtures/lerobot-0.3.3/image"))?;
/// let (camera, options) = ImportOptions { steps: 2, ..ImportOptions::default() }.resolve(&dataset)?;
/// let mut records = 0;
/// let skipped = for_each_episode(&dataset, &camera, &options, |_, frames, mapped| {
///     assert_eq!(mapped.len(), frames.len() - 1);
///     records += mapped.len();
///     Ok(())
/// })?;
/// assert_eq!((records, skipped), (57, 3));
/// # Ok::<(), llarva_lerobot::LeRobotError>(())
/// ```
///
/// # Errors
/// As [`Dataset::read_episode`] and [`episode_records`], and what `each` returns.
pub fn for_each_episode(
    dataset: &Dataset,
    camera: &str,
    options: &RecordOptions,
    mut each: impl FnMut(&Episode, &[Frame], Vec<Record>) -> Result<()>,
) -> Result<usize> {
    let mut skipped = 0;
    for episode in dataset.episodes() {
        let frames = dataset.read_episode(episode.index, Some(camera))?;
        let name = |t: usize| {
            let extension = frames[t].image.as_ref().map_or("png", |i| i.extension());
            frame_path(episode.index, camera, t, extension)
        };
        let (records, short) = episode_records(dataset, episode, &frames, name, options)?;
        skipped += short;
        each(episode, &frames, records)?;
    }
    Ok(skipped)
}

impl Default for ImportOptions {
    fn default() -> Self {
        ImportOptions {
            camera: None,
            robot: None,
            control: None,
            history: 5,
            steps: 1,
        }
    }
}

/// One event of [`import`], for a progress display.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ImportEvent {
    /// The dataset is open: this many episodes and frames to read.
    Started {
        /// Episodes.
        episodes: usize,
        /// Frames in all.
        frames: usize,
    },
    /// An episode is written.
    Episode {
        /// Its index.
        index: usize,
        /// Its frames.
        frames: usize,
    },
}

/// What [`import`] wrote (`llarva data import --json` prints it).
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
pub struct ImportSummary {
    /// The dataset read.
    pub dataset: PathBuf,
    /// Its layout version.
    pub codebase_version: String,
    /// The camera whose frames were written.
    pub camera: String,
    /// The output folder.
    pub out: PathBuf,
    /// The records file, `OUT/annotations.json`.
    pub annotations: PathBuf,
    /// Episodes written.
    pub episodes: usize,
    /// Frames written.
    pub frames: usize,
    /// Records written.
    pub records: usize,
    /// Frames with fewer than n actions from them on, which make no record.
    pub frames_skipped_short_tail: usize,
}

impl ImportSummary {
    /// Writes the summary as `llarva data import` prints it: one line, or the JSON.
    ///
    /// # Errors
    /// When `out` fails.
    pub fn write(&self, out: &mut dyn std::io::Write, json: bool) -> std::io::Result<()> {
        if json {
            serde_json::to_writer_pretty(&mut *out, self).map_err(std::io::Error::from)?;
            return writeln!(out);
        }
        writeln!(
            out,
            "{} records from {} episodes ({} frames of {}, LeRobot {}) in {}",
            self.records,
            self.episodes,
            self.frames,
            self.camera,
            self.codebase_version,
            self.annotations.display()
        )
    }
}

/// Reads the LeRobot dataset in `dir` and writes its records folder at `out`, which must not
/// exist or be an empty folder, calling `progress` as it goes.
///
/// ```
/// use llarva_lerobot::import::{import, ImportOptions};
/// let dir = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/fixtures/lerobot-0.4.4/image");
/// let out = std::env::temp_dir().join(format!("llarva-import-doc-{}", std::process::id()));
/// let summary = import(dir.as_ref(), &out, &ImportOptions::default(), |_| {})?;
/// assert_eq!((summary.episodes, summary.records), (3, 60));
/// let samples = llarva_prompt::read_dataset(&summary.annotations)?;
/// assert!(samples.iter().all(|s| s.is_ok()));
/// # std::fs::remove_dir_all(&out)?;
/// # Ok::<(), Box<dyn std::error::Error>>(())
/// ```
///
/// # Errors
/// An occupied `out` ([`LeRobotError::Io`]), everything [`Dataset::open`],
/// [`Dataset::camera`], [`Dataset::read_episode`] and
/// [`crate::records::episode_records`] refuse, and files that cannot be written.
pub fn import(
    dir: &Path,
    out: &Path,
    options: &ImportOptions,
    mut progress: impl FnMut(ImportEvent),
) -> Result<ImportSummary> {
    let occupied = match std::fs::read_dir(out) {
        Ok(mut entries) => entries.next().is_some(),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => false,
        Err(e) => return Err(LeRobotError::io(out, "cannot read the output folder", &e)),
    };
    if occupied {
        return Err(LeRobotError::Io {
            path: out.to_path_buf(),
            message: "the output folder is not empty; choose another or remove it".into(),
        });
    }
    let dataset = Dataset::open(dir)?;
    let (camera, records) = options.resolve(&dataset)?;
    let temp = temp_folder(out);
    let _ = std::fs::remove_dir_all(&temp);
    let written = write_folder(&dataset, &camera, &records, &temp, &mut progress);
    let summary = written.and_then(|mut summary| {
        if out.exists() {
            // An empty folder (checked above): rename does not replace one everywhere.
            std::fs::remove_dir(out)
                .map_err(|e| LeRobotError::io(out, "cannot replace the empty output folder", &e))?;
        }
        std::fs::rename(&temp, out)
            .map_err(|e| LeRobotError::io(out, "cannot move the import into place", &e))?;
        summary.out = out.to_path_buf();
        summary.annotations = out.join("annotations.json");
        Ok(summary)
    });
    if summary.is_err() {
        let _ = std::fs::remove_dir_all(&temp);
    }
    summary
}

/// Writes the records folder into `folder` (the temporary one).
fn write_folder(
    dataset: &Dataset,
    camera: &str,
    options: &RecordOptions,
    folder: &Path,
    progress: &mut impl FnMut(ImportEvent),
) -> Result<ImportSummary> {
    let frames_total = dataset.episodes().iter().map(|e| e.length).sum();
    progress(ImportEvent::Started {
        episodes: dataset.episodes().len(),
        frames: frames_total,
    });
    let mut all = Vec::new();
    let mut frames_written = 0;
    let skipped = for_each_episode(dataset, camera, options, |episode, frames, records| {
        let first = folder.join(frame_path(episode.index, camera, 0, "png"));
        let images = first.parent().unwrap_or(folder);
        std::fs::create_dir_all(images)
            .map_err(|e| LeRobotError::io(images, "cannot create", &e))?;
        for (t, frame) in frames.iter().enumerate() {
            let Some(image) = &frame.image else {
                continue;
            };
            let path = folder.join(frame_path(episode.index, camera, t, image.extension()));
            std::fs::write(&path, &image.bytes)
                .map_err(|e| LeRobotError::io(&path, "cannot write", &e))?;
        }
        all.extend(records);
        frames_written += frames.len();
        progress(ImportEvent::Episode {
            index: episode.index,
            frames: frames.len(),
        });
        Ok(())
    })?;
    let annotations = folder.join("annotations.json");
    write_dataset(&annotations, &all, Layout::Array).map_err(|e| LeRobotError::Io {
        path: annotations.clone(),
        message: e.to_string(),
    })?;
    Ok(ImportSummary {
        dataset: dataset.root().to_path_buf(),
        codebase_version: dataset.version().to_string(),
        camera: camera.to_string(),
        out: folder.to_path_buf(),
        annotations,
        episodes: dataset.episodes().len(),
        frames: frames_written,
        records: all.len(),
        frames_skipped_short_tail: skipped,
    })
}

/// `.NAME.import-PID` beside `out`, so that the rename stays on one file system.
fn temp_folder(out: &Path) -> PathBuf {
    let name = out
        .file_name()
        .map_or_else(|| "records".into(), |n| n.to_string_lossy().into_owned());
    out.with_file_name(format!(".{name}.import-{}", std::process::id()))
}
