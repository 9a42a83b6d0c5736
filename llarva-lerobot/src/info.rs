//! `meta/info.json`: the dataset's version, frame rate, path templates and features.
//!
//! LeRobot writes the same keys in v2.1 and v3.0, in an order that differs between versions;
//! the features keep the file's order here (the default camera is the first image feature).
//! What differs between the versions is the path templates' names (`episode_chunk` and
//! `episode_index` in v2.1, `chunk_index` and `file_index` in v3.0) and the files beside
//! `info.json`, which [`crate::Dataset`] reads.

use std::fmt;
use std::path::{Component, Path, PathBuf};

use serde::de::{MapAccess, Visitor};
use serde::{Deserialize, Deserializer};

use crate::error::{LeRobotError, Result};

/// The layout version of a dataset, `codebase_version` in `info.json`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum CodebaseVersion {
    /// v2.1 (LeRobot 0.3): one parquet file per episode, JSON Lines metadata.
    V2_1,
    /// v3.0 (LeRobot 0.4 to 0.7): episodes concatenated into files, parquet metadata tables.
    V3_0,
}

impl CodebaseVersion {
    /// The version as `info.json` writes it.
    ///
    /// ```
    /// use llarva_lerobot::CodebaseVersion;
    /// assert_eq!(CodebaseVersion::V3_0.as_str(), "v3.0");
    /// ```
    pub fn as_str(self) -> &'static str {
        match self {
            CodebaseVersion::V2_1 => "v2.1",
            CodebaseVersion::V3_0 => "v3.0",
        }
    }
}

impl fmt::Display for CodebaseVersion {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

/// One entry of `info.json`'s `features`: a column of the data (or a video stream).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Feature {
    /// The key: `observation.state`, `action`, `observation.images.front`, `timestamp`, ...
    pub key: String,
    /// The dtype: `float32`, `int64`, `image` (frames in the parquet), `video` (frames in
    /// mp4 files), `string`, ...
    pub dtype: String,
    /// The shape of one row's value: `[8]` for a state of 8 floats, `[128, 128, 3]` for an
    /// image (height, width, channels, as `names` says).
    pub shape: Vec<usize>,
    /// The names of the axes or elements, where `info.json` lists them as strings (a list, or
    /// a map holding one list, as older datasets write `{"motors": [...]}`); empty otherwise.
    pub names: Vec<String>,
}

impl Feature {
    /// Whether the feature is a camera: dtype `image` or `video`.
    pub fn is_camera(&self) -> bool {
        self.dtype == "image" || self.dtype == "video"
    }

    /// An image feature's (height, width), read from its shape: `[h, w, c]`, or `[c, h, w]`
    /// where the names say channels come first. `None` for a shape of another rank.
    ///
    /// ```
    /// use llarva_lerobot::Feature;
    /// let feature = Feature {
    ///     key: "observation.images.front".into(),
    ///     dtype: "image".into(),
    ///     shape: vec![96, 128, 3],
    ///     names: vec!["height".into(), "width".into(), "channels".into()],
    /// };
    /// assert_eq!(feature.image_size(), Some((96, 128)));
    /// ```
    pub fn image_size(&self) -> Option<(usize, usize)> {
        match self.shape.as_slice() {
            [a, b, c] => {
                let channels_first = self.names.first().is_some_and(|n| n == "channels")
                    || (self.names.is_empty() && *a <= 4 && *c > 4);
                Some(if channels_first { (*b, *c) } else { (*a, *b) })
            }
            _ => None,
        }
    }
}

/// `meta/info.json`, the keys this crate reads.
#[derive(Debug, Clone, PartialEq)]
pub struct Info {
    /// The layout version.
    pub codebase_version: CodebaseVersion,
    /// Frames per second.
    pub fps: f64,
    /// The robot that recorded the data (`so100`, `aloha`, ...), when named.
    pub robot_type: Option<String>,
    /// Episodes in the dataset.
    pub total_episodes: usize,
    /// Frames (data rows) in all.
    pub total_frames: usize,
    /// Distinct tasks.
    pub total_tasks: usize,
    /// Episodes (v2.1) or files (v3.0) per chunk folder.
    pub chunks_size: usize,
    /// The data files' path template, relative to the dataset folder.
    pub data_path: String,
    /// The video files' path template, where the dataset has videos.
    pub video_path: Option<String>,
    /// The features, in the file's order.
    pub features: Vec<Feature>,
}

/// The features as `info.json` orders them (serde_json's map sorts its keys).
struct FeatureList(Vec<(String, RawFeature)>);

impl<'de> Deserialize<'de> for FeatureList {
    fn deserialize<D: Deserializer<'de>>(deserializer: D) -> std::result::Result<Self, D::Error> {
        struct Entries;
        impl<'de> Visitor<'de> for Entries {
            type Value = FeatureList;
            fn expecting(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
                f.write_str("a map of feature names to {dtype, shape, names}")
            }
            fn visit_map<A: MapAccess<'de>>(
                self,
                mut map: A,
            ) -> std::result::Result<FeatureList, A::Error> {
                let mut entries = Vec::new();
                while let Some(entry) = map.next_entry::<String, RawFeature>()? {
                    if entries.len() >= MAX_FEATURES {
                        return Err(serde::de::Error::custom(format!(
                            "more than {MAX_FEATURES} features"
                        )));
                    }
                    entries.push(entry);
                }
                Ok(FeatureList(entries))
            }
        }
        deserializer.deserialize_map(Entries)
    }
}

/// More features than any robot dataset has: a file with more is not one.
const MAX_FEATURES: usize = 4096;

#[derive(Deserialize)]
struct RawFeature {
    dtype: String,
    #[serde(default)]
    shape: Vec<u64>,
    #[serde(default)]
    names: serde_json::Value,
}

#[derive(Deserialize)]
struct RawInfo {
    codebase_version: Option<String>,
    storage_format: Option<String>,
    fps: Option<f64>,
    robot_type: Option<String>,
    total_episodes: Option<u64>,
    total_frames: Option<u64>,
    total_tasks: Option<u64>,
    chunks_size: Option<u64>,
    data_path: Option<String>,
    video_path: Option<String>,
    features: Option<FeatureList>,
}

impl Info {
    /// Parses the text of `meta/info.json`; `path` names it in errors.
    ///
    /// ```
    /// use std::path::Path;
    /// use llarva_lerobot::{CodebaseVersion, Info};
    /// let text = r#"{"codebase_version": "v3.0", "fps": 10, "total_episodes": 1,
    ///   "total_frames": 2, "total_tasks": 1, "chunks_size": 1000,
    ///   "data_path": "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
    ///   "video_path": null,
    ///   "features": {"action": {"dtype": "float32", "shape": [2], "names": null}}}"#;
    /// let info = Info::parse(text, Path::new("meta/info.json"))?;
    /// assert_eq!(info.codebase_version, CodebaseVersion::V3_0);
    /// assert_eq!(info.feature("action").map(|f| f.shape.clone()), Some(vec![2]));
    /// # Ok::<(), llarva_lerobot::LeRobotError>(())
    /// ```
    ///
    /// # Errors
    /// [`LeRobotError::UnknownVersion`] for a version other than v2.1 and v3.0,
    /// [`LeRobotError::StorageFormat`] for a `storage_format` other than parquet (LeRobot
    /// 0.7's `lance`), [`LeRobotError::Json`] for anything else missing or malformed.
    pub fn parse(text: &str, path: &Path) -> Result<Info> {
        let json = |message: String| LeRobotError::Json {
            path: path.to_path_buf(),
            message,
        };
        let raw: RawInfo = serde_json::from_str(text).map_err(|e| json(e.to_string()))?;
        let version = raw
            .codebase_version
            .ok_or_else(|| json("no codebase_version: not a LeRobot info.json".into()))?;
        let codebase_version = match version.as_str() {
            "v2.1" => CodebaseVersion::V2_1,
            "v3.0" => CodebaseVersion::V3_0,
            _ => {
                return Err(LeRobotError::UnknownVersion {
                    path: path.to_path_buf(),
                    version,
                })
            }
        };
        if let Some(format) = raw.storage_format {
            if format != "parquet" {
                return Err(LeRobotError::StorageFormat {
                    path: path.to_path_buf(),
                    format,
                });
            }
        }
        let count = |value: Option<u64>, key: &str| -> Result<usize> {
            let value = value.ok_or_else(|| json(format!("no {key}")))?;
            usize::try_from(value).map_err(|_| json(format!("{key} {value} is too large")))
        };
        let fps = raw.fps.ok_or_else(|| json("no fps".into()))?;
        if !(fps.is_finite() && fps > 0.0) {
            return Err(json(format!("fps {fps} is not a rate above 0")));
        }
        let chunks_size = count(raw.chunks_size, "chunks_size")?;
        if chunks_size == 0 {
            return Err(json("chunks_size is 0".into()));
        }
        let mut features = Vec::new();
        for (key, feature) in raw.features.ok_or_else(|| json("no features".into()))?.0 {
            let shape = feature
                .shape
                .iter()
                .map(|&d| usize::try_from(d).ok().filter(|d| *d <= MAX_DIMENSION))
                .collect::<Option<Vec<usize>>>()
                .ok_or_else(|| {
                    json(format!(
                        "feature {key:?} has the shape {:?}, with an axis over {MAX_DIMENSION}",
                        feature.shape
                    ))
                })?;
            features.push(Feature {
                key,
                dtype: feature.dtype,
                shape,
                names: names(&feature.names),
            });
        }
        Ok(Info {
            codebase_version,
            fps,
            robot_type: raw.robot_type.filter(|r| !r.trim().is_empty()),
            total_episodes: count(raw.total_episodes, "total_episodes")?,
            total_frames: count(raw.total_frames, "total_frames")?,
            total_tasks: count(raw.total_tasks, "total_tasks")?,
            chunks_size,
            data_path: raw.data_path.ok_or_else(|| json("no data_path".into()))?,
            video_path: raw.video_path,
            features,
        })
    }

    /// The feature of that key.
    pub fn feature(&self, key: &str) -> Option<&Feature> {
        self.features.iter().find(|f| f.key == key)
    }

    /// The camera features (dtype `image` or `video`), in the file's order.
    pub fn cameras(&self) -> impl Iterator<Item = &Feature> {
        self.features.iter().filter(|f| f.is_camera())
    }
}

/// The largest axis a feature may declare (an image side, a vector's length).
const MAX_DIMENSION: usize = 1 << 20;

/// A feature's `names` as strings: a list of strings, or a map holding one such list.
fn names(value: &serde_json::Value) -> Vec<String> {
    let list = match value {
        serde_json::Value::Array(items) => Some(items),
        serde_json::Value::Object(map) if map.len() == 1 => map.values().next().and_then(|v| {
            if let serde_json::Value::Array(items) = v {
                Some(items)
            } else {
                None
            }
        }),
        _ => None,
    };
    list.map(|items| {
        items
            .iter()
            .filter_map(|v| v.as_str().map(str::to_string))
            .collect()
    })
    .unwrap_or_default()
}

/// A value for [`fill_template`]'s fields.
#[derive(Debug, Clone, Copy)]
pub(crate) enum Slot<'a> {
    /// An integer, formatted as `{name}` or `{name:03d}`.
    Number(usize),
    /// A string, formatted as `{name}`: `video_path`'s `{video_key}`, which the video
    /// reader to come fills.
    #[allow(dead_code)]
    Text(&'a str),
}

/// Fills a path template the way Python's `str.format` does for the fields LeRobot uses
/// (`{chunk_index:03d}`, `{episode_index:06d}`, `{video_key}`), and checks that the path stays
/// inside the dataset folder (relative, no `..`). `path` names `info.json` in errors.
pub(crate) fn fill_template(
    template: &str,
    slots: &[(&str, Slot<'_>)],
    path: &Path,
) -> Result<PathBuf> {
    let bad = |message: String| LeRobotError::invalid(path, None, message);
    let mut out = String::new();
    let mut rest = template;
    while let Some(open) = rest.find('{') {
        out.push_str(&rest[..open]);
        let after = &rest[open + 1..];
        let close = after.find('}').ok_or_else(|| {
            bad(format!(
                "the path template {template:?} has an unclosed `{{`"
            ))
        })?;
        let (name, spec) = match after[..close].split_once(':') {
            Some((name, spec)) => (name, Some(spec)),
            None => (&after[..close], None),
        };
        let value = slots
            .iter()
            .find(|(slot, _)| *slot == name)
            .map(|(_, value)| *value)
            .ok_or_else(|| {
                bad(format!(
                    "the path template {template:?} names {{{name}}}, which this version's layout does not fill"
                ))
            })?;
        match (value, spec) {
            (Slot::Number(n), None | Some("d")) => out.push_str(&n.to_string()),
            (Slot::Number(n), Some(spec)) => {
                let width = spec
                    .strip_prefix('0')
                    .and_then(|s| s.strip_suffix('d'))
                    .and_then(|w| w.parse::<usize>().ok())
                    .filter(|w| *w <= 32)
                    .ok_or_else(|| {
                        bad(format!(
                            "the path template {template:?} formats {{{name}}} as {spec:?}; only `0Nd` is read"
                        ))
                    })?;
                out.push_str(&format!("{n:0width$}"));
            }
            (Slot::Text(text), None) => out.push_str(text),
            (Slot::Text(_), Some(spec)) => {
                return Err(bad(format!(
                    "the path template {template:?} formats the text {{{name}}} as {spec:?}"
                )))
            }
        }
        rest = &after[close + 1..];
    }
    out.push_str(rest);
    let relative = PathBuf::from(&out);
    let inside = relative
        .components()
        .all(|c| matches!(c, Component::Normal(_) | Component::CurDir));
    if out.is_empty() || !inside {
        return Err(bad(format!(
            "the path template {template:?} gives {out:?}, which is not a path inside the dataset folder"
        )));
    }
    Ok(relative)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn templates_fill_like_python_format() {
        let path = Path::new("info.json");
        let filled = fill_template(
            "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
            &[
                ("chunk_index", Slot::Number(2)),
                ("file_index", Slot::Number(41)),
            ],
            path,
        )
        .unwrap();
        assert_eq!(filled, PathBuf::from("data/chunk-002/file-041.parquet"));
        let video = fill_template(
            "videos/{video_key}/e{episode_index}.mp4",
            &[
                ("video_key", Slot::Text("observation.images.top")),
                ("episode_index", Slot::Number(7)),
            ],
            path,
        )
        .unwrap();
        assert_eq!(video, PathBuf::from("videos/observation.images.top/e7.mp4"));
        for bad in [
            "data/{nope}.parquet",
            "data/{chunk_index:x}.parquet",
            "../{chunk_index}.parquet",
            "/abs/{chunk_index}.parquet",
            "data/{chunk_index",
        ] {
            assert!(
                fill_template(bad, &[("chunk_index", Slot::Number(0))], path).is_err(),
                "{bad}"
            );
        }
    }

    #[test]
    fn image_sizes_follow_the_axis_names() {
        let mut feature = Feature {
            key: "cam".into(),
            dtype: "image".into(),
            shape: vec![3, 480, 640],
            names: vec!["channels".into(), "height".into(), "width".into()],
        };
        assert_eq!(feature.image_size(), Some((480, 640)));
        feature.names.clear();
        assert_eq!(feature.image_size(), Some((480, 640)));
        feature.shape = vec![480, 640, 3];
        assert_eq!(feature.image_size(), Some((480, 640)));
        feature.shape = vec![8];
        assert_eq!(feature.image_size(), None);
    }
}
