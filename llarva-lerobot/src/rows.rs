//! One data row of an episode read into a [`Frame`], checked against `info.json` and the
//! episode's range as it is read.

use std::collections::BTreeMap;
use std::path::{Component, Path, PathBuf};

use parquet::record::{Field, Row};

use crate::error::{LeRobotError, Result};
use crate::frame::{EncodedImage, Frame};
use crate::info::{CodebaseVersion, Feature, Info};
use crate::meta::{to_usize, ACTION, STATE};
use crate::table::{as_f64, as_f64_list, as_i64, field, kind, Table};
use crate::Limits;

/// The `index` of a data file's first row: where the file starts in the dataset's rows.
pub(crate) fn first_row_index(table: &Table, episode: usize, limits: &Limits) -> Result<u64> {
    let mut first = None;
    table.for_rows(&["index"], 0..1, limits, |_, row| {
        first = field(&row, "index").and_then(as_i64);
        Ok(())
    })?;
    first
        .and_then(|i| u64::try_from(i).ok())
        .ok_or_else(|| LeRobotError::EpisodeRange {
            path: table.path().to_path_buf(),
            episode,
            message: "the file has no first row with an index".into(),
        })
}

/// Reads one data row of an episode into a [`Frame`].
pub(crate) struct RowReader<'a> {
    /// The dataset's `info.json`.
    pub(crate) info: &'a Info,
    /// Its tasks table.
    pub(crate) tasks: &'a BTreeMap<usize, String>,
    /// The dataset folder.
    pub(crate) root: &'a Path,
    /// The reader's limits.
    pub(crate) limits: &'a Limits,
    /// The data file.
    pub(crate) path: &'a Path,
    /// The episode.
    pub(crate) episode: usize,
    /// The row's position in the episode.
    pub(crate) position: usize,
}

impl RowReader<'_> {
    pub(crate) fn frame(
        &self,
        row: Row,
        first_index: Option<u64>,
        camera: Option<&Feature>,
    ) -> Result<Frame> {
        let int = |name: &str| -> Result<u64> {
            let value = field(&row, name).ok_or_else(|| self.invalid(format!("no {name}")))?;
            as_i64(value)
                .and_then(|v| u64::try_from(v).ok())
                .ok_or_else(|| self.invalid(format!("{name} is {}, not an index", kind(value))))
        };
        let index = int("index")?;
        let episode_index = int("episode_index")?;
        if episode_index != self.episode as u64 {
            return Err(self.range(format!(
                "row {} of the episode holds episode_index {episode_index}: the episodes table points at another episode's rows",
                self.position
            )));
        }
        if let Some(first) = first_index {
            let expected = first + self.position as u64;
            if index != expected {
                return Err(self.range(format!(
                    "row {} of the episode has index {index}, where its range says {expected}",
                    self.position
                )));
            }
        }
        let task_index = to_usize(int("task_index")?);
        if !self.tasks.contains_key(&task_index) {
            return Err(self.invalid(format!(
                "frame {}: task_index {task_index} is not in the tasks table",
                self.position
            )));
        }
        let timestamp = field(&row, "timestamp")
            .and_then(as_f64)
            .ok_or_else(|| self.invalid(format!("frame {}: no timestamp", self.position)))?;
        let image = camera
            .map(|camera| self.image(&row, camera, episode_index))
            .transpose()?;
        Ok(Frame {
            episode_index: self.episode,
            frame_index: to_usize(int("frame_index")?),
            index,
            timestamp_s: timestamp,
            task_index,
            state: self.vector(&row, STATE)?,
            action: self.vector(&row, ACTION)?,
            image,
        })
    }

    /// A vector feature, of the length `info.json` declares.
    fn vector(&self, row: &Row, key: &str) -> Result<Vec<f64>> {
        let expected = self.info.feature(key).map_or(0, |f| f.shape[0]);
        let value = field(row, key).ok_or_else(|| self.invalid(format!("no {key}")))?;
        let values = as_f64_list(value).ok_or_else(|| {
            self.shape(format!(
                "frame {}: {key} is {} (or holds a null), not a list of numbers",
                self.position,
                kind(value)
            ))
        })?;
        if values.len() != expected {
            return Err(self.shape(format!(
                "frame {}: {key} has {} values; info.json's shape is [{expected}]",
                self.position,
                values.len()
            )));
        }
        Ok(values)
    }

    /// The camera's image: the PNG bytes of the image struct, or where they are absent the
    /// file its `path` names in the folder LeRobot writes images to.
    fn image(&self, row: &Row, camera: &Feature, episode_index: u64) -> Result<EncodedImage> {
        let key = &camera.key;
        let value = field(row, key).ok_or_else(|| self.invalid(format!("no {key}")))?;
        let (bytes, name) = match value {
            Field::Group(image) => (
                match field(image, "bytes") {
                    Some(Field::Bytes(bytes)) => Some(bytes.data()),
                    _ => None,
                },
                match field(image, "path") {
                    Some(Field::Str(path)) => Some(path.as_str()),
                    _ => None,
                },
            ),
            Field::Bytes(bytes) => (Some(bytes.data()), None),
            other => {
                return Err(self.shape(format!(
                    "frame {}: {key} is {}, not an image struct {{bytes, path}}",
                    self.position,
                    kind(other)
                )))
            }
        };
        let limits = &self.limits;
        let (bytes, path) = match (bytes, name) {
            (Some(bytes), _) => {
                self.check_image_size(bytes.len() as u64, self.path)?;
                (bytes.to_vec(), self.path.to_path_buf())
            }
            (None, Some(name)) => self.image_file(key, name, episode_index)?,
            (None, None) => {
                return Err(
                    self.image_error(self.path, format!("{key} has neither bytes nor a path"))
                )
            }
        };
        let image = EncodedImage::from_bytes(bytes, limits.image_side)
            .map_err(|e| self.image_error(&path, e))?;
        if let Some((height, width)) = camera.image_size() {
            if (image.height as usize, image.width as usize) != (height, width) {
                return Err(self.shape(format!(
                    "frame {}: the {key} image is {} x {} (height x width); info.json's shape is {:?}",
                    self.position, image.height, image.width, camera.shape
                )));
            }
        }
        Ok(image)
    }

    /// An image LeRobot left as a file (`images/KEY/episode_NNNNNN/NAME` in v2.1,
    /// `episode-NNNNNN` in v3.0), for a row whose struct names it without bytes.
    fn image_file(&self, key: &str, name: &str, episode_index: u64) -> Result<(Vec<u8>, PathBuf)> {
        let plain = {
            let mut parts = Path::new(name).components();
            matches!(parts.next(), Some(Component::Normal(_))) && parts.next().is_none()
        };
        if !plain || name.contains('\\') {
            return Err(self.image_error(
                self.path,
                format!("the image path {name:?} is not a plain file name"),
            ));
        }
        let folder = match self.info.codebase_version {
            CodebaseVersion::V2_1 => format!("episode_{episode_index:06}"),
            CodebaseVersion::V3_0 => format!("episode-{episode_index:06}"),
        };
        let relative = format!("images/{key}/{folder}/{name}");
        let path = llarva_prompt::resolve_image(self.root, &relative).map_err(|e| {
            self.image_error(
                &self.root.join(&relative),
                format!("the row holds no image bytes, and its file cannot be read: {e}"),
            )
        })?;
        let size = std::fs::metadata(&path)
            .map_err(|e| LeRobotError::io(&path, "cannot read the size", &e))?
            .len();
        self.check_image_size(size, &path)?;
        let bytes = std::fs::read(&path).map_err(|e| LeRobotError::io(&path, "cannot read", &e))?;
        Ok((bytes, path))
    }

    fn check_image_size(&self, size: u64, path: &Path) -> Result<()> {
        let limit = self.limits.image_bytes;
        if size > limit {
            return Err(LeRobotError::TooLarge {
                path: path.to_path_buf(),
                episode: Some(self.episode),
                what: format!("the image of frame {} (bytes)", self.position),
                size,
                limit,
            });
        }
        Ok(())
    }

    fn invalid(&self, message: String) -> LeRobotError {
        LeRobotError::invalid(self.path, Some(self.episode), message)
    }

    fn shape(&self, message: String) -> LeRobotError {
        LeRobotError::shape(self.path, Some(self.episode), message)
    }

    fn range(&self, message: String) -> LeRobotError {
        LeRobotError::EpisodeRange {
            path: self.path.to_path_buf(),
            episode: self.episode,
            message,
        }
    }

    fn image_error(&self, path: &Path, message: String) -> LeRobotError {
        LeRobotError::Image {
            path: path.to_path_buf(),
            episode: self.episode,
            frame: self.position,
            message,
        }
    }
}
