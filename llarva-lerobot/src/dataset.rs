//! A LeRobot dataset folder: opening it (metadata, tasks, episodes) and reading an episode's
//! rows.
//!
//! | | v3.0 (LeRobot 0.4 to 0.7) | v2.1 (LeRobot 0.3) |
//! | --- | --- | --- |
//! | tasks | `meta/tasks.parquet`: `task_index` and the text, a pandas index column (`__index_level_0__` in 0.4, `task` in 0.7) | `meta/tasks.jsonl` |
//! | episodes | `meta/episodes/chunk-*/file-*.parquet`: `tasks`, `length`, `data/{chunk,file}_index`, `dataset_{from,to}_index` | `meta/episodes.jsonl` |
//! | data | episodes concatenated, rows `dataset_from_index..dataset_to_index` of the global `index` | one file per episode |
//!
//! An episode's rows are checked as they are read: each row's `episode_index` is the
//! episode's, its `index` the next of the range (v3.0), its state, action and image of the
//! shape `info.json` declares, its `task_index` in the tasks table.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use crate::error::{LeRobotError, Result};
use image::ImageEncoder;

use crate::frame::{EncodedImage, Frame};
use crate::info::{CodebaseVersion, Feature, Info};
use crate::meta::{
    check_features, read_episodes_v2, read_episodes_v3, read_tasks_v2, read_tasks_v3, read_text,
    Episode, Location, ACTION, INDEX_COLUMNS, STATE,
};
use crate::rows::{first_row_index, RowReader};
use crate::table::Table;
use crate::Limits;

/// A LeRobot dataset folder, its metadata read.
///
/// ```
/// use llarva_lerobot::Dataset;
/// let dir = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/fixtures/lerobot-0.4.4/image");
/// let dataset = Dataset::open(dir)?;
/// assert_eq!(dataset.episodes().len(), 3);
/// assert_eq!(dataset.episodes()[1].task(), "close the top drawer");
/// let camera = dataset.camera(None)?.to_string();
/// let frames = dataset.read_episode(1, Some(&camera))?;
/// assert_eq!(frames.len(), 20);
/// assert_eq!(frames[2].state[0], 1020.0);
/// let image = frames[2].image.as_ref().expect("a frame").decode_rgb(8192)?;
/// assert_eq!(image.dimensions(), (128, 128));
/// # Ok::<(), Box<dyn std::error::Error>>(())
/// ```
#[derive(Debug, Clone)]
pub struct Dataset {
    root: PathBuf,
    info: Info,
    tasks: BTreeMap<usize, String>,
    episodes: Vec<Episode>,
    limits: Limits,
}

/// Whether `dir` looks like a LeRobot dataset: a folder with `meta/info.json`.
pub fn is_lerobot_dataset(dir: impl AsRef<Path>) -> bool {
    dir.as_ref().join("meta").join("info.json").is_file()
}

impl Dataset {
    /// Opens the dataset in `dir` with the default [`Limits`].
    ///
    /// # Errors
    /// As [`Dataset::open_with_limits`].
    pub fn open(dir: impl AsRef<Path>) -> Result<Dataset> {
        Dataset::open_with_limits(dir, Limits::default())
    }

    /// Opens the dataset in `dir`: `meta/info.json`, the tasks and the episodes tables
    /// (the data files are read by [`Dataset::read_episode`]).
    ///
    /// # Errors
    /// [`LeRobotError::UnknownVersion`], [`LeRobotError::StorageFormat`] (LeRobot 0.7's
    /// lance), [`LeRobotError::Footer`] for a table without its footer, and the other
    /// variants for missing files, features of the wrong shape, tables that disagree with
    /// `info.json`, and anything over `limits`.
    pub fn open_with_limits(dir: impl AsRef<Path>, limits: Limits) -> Result<Dataset> {
        let root = dir.as_ref().to_path_buf();
        let info_path = root.join("meta").join("info.json");
        if !info_path.is_file() {
            return Err(LeRobotError::Io {
                path: info_path,
                message: "not a LeRobot dataset folder: meta/info.json is missing".into(),
            });
        }
        let info = Info::parse(&read_text(&info_path, &limits)?, &info_path)?;
        check_features(&info, &info_path)?;
        if info.total_episodes > limits.episodes {
            return Err(LeRobotError::TooLarge {
                path: info_path,
                episode: None,
                what: "total_episodes".into(),
                size: info.total_episodes as u64,
                limit: limits.episodes as u64,
            });
        }
        let (tasks, episodes) = match info.codebase_version {
            CodebaseVersion::V3_0 => (
                read_tasks_v3(&root.join("meta/tasks.parquet"), &limits)?,
                read_episodes_v3(&root, &info, &limits)?,
            ),
            CodebaseVersion::V2_1 => (
                read_tasks_v2(&root.join("meta/tasks.jsonl"), &limits)?,
                read_episodes_v2(&root, &info, &limits)?,
            ),
        };
        if episodes.len() != info.total_episodes {
            return Err(LeRobotError::invalid(
                &info_path,
                None,
                format!(
                    "total_episodes is {}, but the episodes table holds {}",
                    info.total_episodes,
                    episodes.len()
                ),
            ));
        }
        Ok(Dataset {
            root,
            info,
            tasks,
            episodes,
            limits,
        })
    }

    /// The dataset folder.
    pub fn root(&self) -> &Path {
        &self.root
    }

    /// `meta/info.json`.
    pub fn info(&self) -> &Info {
        &self.info
    }

    /// The layout version.
    pub fn version(&self) -> CodebaseVersion {
        self.info.codebase_version
    }

    /// The episodes, by index.
    pub fn episodes(&self) -> &[Episode] {
        &self.episodes
    }

    /// The episode of that index.
    ///
    /// # Errors
    /// [`LeRobotError::NoEpisode`].
    pub fn episode(&self, index: usize) -> Result<&Episode> {
        self.episodes
            .binary_search_by_key(&index, |e| e.index)
            .map(|at| &self.episodes[at])
            .map_err(|_| LeRobotError::NoEpisode {
                path: self.root.clone(),
                episode: index,
                episodes: self.episodes.len(),
            })
    }

    /// The task of a `task_index`.
    pub fn task(&self, task_index: usize) -> Option<&str> {
        self.tasks.get(&task_index).map(String::as_str)
    }

    /// The tasks table: (`task_index`, text), by index.
    pub fn tasks(&self) -> impl Iterator<Item = (usize, &str)> {
        self.tasks.iter().map(|(i, t)| (*i, t.as_str()))
    }

    /// The camera features' keys, image and video, in `info.json`'s order.
    pub fn cameras(&self) -> Vec<&str> {
        self.info.cameras().map(|f| f.key.as_str()).collect()
    }

    /// The camera to read: `key`, or without one the first image-mode camera of `info.json`
    /// (the first video camera where there is none).
    ///
    /// # Errors
    /// [`LeRobotError::MissingCamera`] listing the cameras there are;
    /// [`LeRobotError::Invalid`] when the dataset has no camera.
    pub fn camera(&self, key: Option<&str>) -> Result<&str> {
        let info_path = || self.root.join("meta").join("info.json");
        let feature = match key {
            Some(key) => self.info.cameras().find(|f| f.key == key).ok_or_else(|| {
                LeRobotError::MissingCamera {
                    path: info_path(),
                    key: key.to_string(),
                    available: self.cameras().iter().map(|c| c.to_string()).collect(),
                }
            })?,
            None => {
                let mut cameras = self.info.cameras();
                let first = self.info.cameras().next().ok_or_else(|| {
                    LeRobotError::invalid(
                        &info_path(),
                        None,
                        "the dataset has no camera (no feature of dtype image or video)",
                    )
                })?;
                cameras.find(|f| f.dtype == "image").unwrap_or(first)
            }
        };
        Ok(&feature.key)
    }

    /// Reads the rows of episode `index`, with the images of `camera` (see
    /// [`Dataset::camera`]; `None` reads states and actions only). A video camera's frames are
    /// decoded by the `ffmpeg` binary and kept as PNG ([video mode](crate#video-mode)).
    ///
    /// # Errors
    /// [`LeRobotError::NoEpisode`]; as [`Dataset::camera`]; [`LeRobotError::Footer`] and
    /// [`LeRobotError::Parquet`] for a broken data file; [`LeRobotError::EpisodeRange`] when
    /// the episodes table points past the file's rows or at rows of another episode;
    /// [`LeRobotError::Shape`] for a state, action or image of another shape than declared;
    /// [`LeRobotError::Image`] for a frame that is not an image; [`LeRobotError::TooLarge`]
    /// past the [`Limits`]; [`LeRobotError::VideoDecoder`] for a video camera without
    /// `ffmpeg` or with a broken file. Each names the file and the episode.
    pub fn read_episode(&self, index: usize, camera: Option<&str>) -> Result<Vec<Frame>> {
        let episode = self.episode(index)?;
        let camera = match camera {
            Some(key) => {
                let key = self.camera(Some(key))?;
                self.info.feature(key)
            }
            None => None,
        };
        let (table, rows, first_index) = match &episode.location {
            Location::Concatenated { data, from } => {
                let table = Table::open(&self.data_file(data, index)?, Some(index), &self.limits)?;
                let start = first_row_index(&table, index, &self.limits)?;
                let range_error = |message: String| LeRobotError::EpisodeRange {
                    path: table.path().to_path_buf(),
                    episode: index,
                    message,
                };
                let offset = from.checked_sub(start).ok_or_else(|| {
                    range_error(format!(
                        "its rows start at index {from}, before the file's first row (index {start})"
                    ))
                })?;
                let end = offset + episode.length as u64;
                if end > table.num_rows() {
                    return Err(range_error(format!(
                        "its rows {offset}..{end} (index {from}..{}) run past the file, which holds {} rows",
                        from + episode.length as u64,
                        table.num_rows()
                    )));
                }
                (table, offset..end, Some(*from))
            }
            Location::PerEpisode { data } => {
                let table = Table::open(&self.data_file(data, index)?, Some(index), &self.limits)?;
                if table.num_rows() != episode.length as u64 {
                    return Err(LeRobotError::EpisodeRange {
                        path: table.path().to_path_buf(),
                        episode: index,
                        message: format!(
                            "the episodes table gives it {} frames, the file holds {} rows",
                            episode.length,
                            table.num_rows()
                        ),
                    });
                }
                (table, 0..episode.length as u64, None)
            }
        };
        let mut columns = vec![STATE, ACTION];
        columns.extend(INDEX_COLUMNS);
        let video = camera.filter(|c| c.dtype == "video");
        let camera = camera.filter(|c| c.dtype != "video");
        if let Some(camera) = camera {
            columns.push(&camera.key);
        }
        let mut frames = Vec::with_capacity(episode.length);
        let mut image_bytes = 0u64;
        table.for_rows(&columns, rows.clone(), &self.limits, |at, row| {
            let position = (at - rows.start) as usize;
            let reader = RowReader {
                info: &self.info,
                tasks: &self.tasks,
                root: &self.root,
                limits: &self.limits,
                path: table.path(),
                episode: index,
                position,
            };
            let frame = reader.frame(row, first_index, camera)?;
            image_bytes += frame.image.as_ref().map_or(0, |i| i.bytes.len() as u64);
            if image_bytes > self.limits.episode_image_bytes {
                return Err(LeRobotError::TooLarge {
                    path: table.path().to_path_buf(),
                    episode: Some(index),
                    what: "the episode's encoded images (bytes)".into(),
                    size: image_bytes,
                    limit: self.limits.episode_image_bytes,
                });
            }
            frames.push(frame);
            Ok(())
        })?;
        if frames.len() != episode.length {
            return Err(LeRobotError::EpisodeRange {
                path: table.path().to_path_buf(),
                episode: index,
                message: format!(
                    "the episodes table gives it {} frames, {} rows were read",
                    episode.length,
                    frames.len()
                ),
            });
        }
        if let Some(video) = video {
            self.read_video(episode, video, &mut frames)?;
        }
        Ok(frames)
    }

    /// Decodes a video camera's frames of `episode` into `frames` (as PNG, as image mode
    /// holds them): the row with timestamp `t` gets decoded frame `round(t * fps)` of the
    /// episode's span ([`crate::video`]).
    fn read_video(&self, episode: &Episode, camera: &Feature, frames: &mut [Frame]) -> Result<()> {
        let index = episode.index;
        let info_path = self.root.join("meta/info.json");
        let span = episode
            .videos
            .iter()
            .find(|v| v.key == camera.key)
            .ok_or_else(|| {
                LeRobotError::invalid(
                    &self.root.join("meta/episodes"),
                    Some(index),
                    format!("no video file is listed for {}", camera.key),
                )
            })?;
        let (height, width) = camera.image_size().ok_or_else(|| {
            LeRobotError::shape(
                &info_path,
                None,
                format!(
                    "{} has the shape {:?}, not an image's",
                    camera.key, camera.shape
                ),
            )
        })?;
        let side = |v: usize| u32::try_from(v).unwrap_or(u32::MAX);
        let (width, height) = (side(width), side(height));
        if width.max(height) > self.limits.image_side || width == 0 || height == 0 {
            return Err(LeRobotError::TooLarge {
                path: info_path,
                episode: Some(index),
                what: format!("a side of {}'s frames (pixels)", camera.key),
                size: u64::from(width.max(height)),
                limit: u64::from(self.limits.image_side),
            });
        }
        let at = |frame: &Frame| (frame.timestamp_s * self.info.fps).round().max(0.0) as usize;
        let count = frames.iter().map(|f| at(f) + 1).max().unwrap_or(0);
        if count > episode.length.saturating_mul(2) + 1 {
            return Err(LeRobotError::EpisodeRange {
                path: self.root.join("meta/episodes"),
                episode: index,
                message: format!(
                    "its timestamps reach frame {count} of a {}-frame episode",
                    episode.length
                ),
            });
        }
        let path = self.data_file(&span.file, index)?;
        let decoded = crate::video::decode(
            &path,
            index,
            span.from_s,
            count,
            (width, height),
            &self.limits,
        )?;
        for (i, frame) in frames.iter_mut().enumerate() {
            let image = &decoded[at(frame)];
            let mut png = Vec::new();
            image::codecs::png::PngEncoder::new_with_quality(
                &mut png,
                image::codecs::png::CompressionType::Fast,
                image::codecs::png::FilterType::NoFilter,
            )
            .write_image(
                image.as_raw(),
                width,
                height,
                image::ExtendedColorType::Rgb8,
            )
            .map_err(|e| LeRobotError::Image {
                path: path.clone(),
                episode: index,
                frame: i,
                message: format!("cannot keep the decoded frame as PNG ({e})"),
            })?;
            frame.image = Some(EncodedImage {
                bytes: png,
                format: image::ImageFormat::Png,
                width,
                height,
            });
        }
        Ok(())
    }

    /// A data file's path, confined to the dataset folder and checked to be a regular file.
    fn data_file(&self, relative: &Path, episode: usize) -> Result<PathBuf> {
        let text = relative.to_string_lossy();
        llarva_prompt::resolve_image(&self.root, &text).map_err(|e| match e {
            llarva_prompt::ImagePathError::Unreadable { source, .. } => LeRobotError::Io {
                path: self.root.join(relative),
                message: format!("cannot open the data file of episode {episode} ({source})"),
            },
            other => {
                LeRobotError::invalid(&self.root.join(relative), Some(episode), other.to_string())
            }
        })
    }
}
