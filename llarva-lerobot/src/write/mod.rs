//! Writing LeRobot datasets: codebase v3.0, image mode, as LeRobot 0.4 to 0.7 load them.
//!
//! [`DatasetWriter`] takes episodes one at a time (frames, states, actions and the task's
//! words) and writes the folder LeRobot's `LeRobotDataset(repo_id, root=DIR)` reads:
//!
//! ```text
//! DIR/meta/info.json                             features, fps, path templates, totals
//! DIR/meta/stats.json                            min, max, mean, std, count, q01..q99 per feature
//! DIR/meta/tasks.parquet                         task_index, with the task text as a pandas index
//! DIR/meta/episodes/chunk-000/file-000.parquet   per episode: tasks, length, data file, row range
//! DIR/data/chunk-000/file-000.parquet            the frames: PNG bytes, state, action, indices
//! ```
//!
//! Each episode is one row group of the data file, written as it is added, so memory holds one
//! episode's frames; a data file is closed at LeRobot's 100 MB and the next one begun
//! (`file-001`, ...; 1 000 files a chunk). The data file's footer carries the `huggingface`
//! features that `datasets` reads the columns by, and the tasks table the `pandas` metadata
//! that makes its text column the index: without it LeRobot returns a task's number where its
//! text should be. The per-episode statistics LeRobot also writes into the episodes table
//! (which its loader drops) are left out; `stats.json` holds exact figures over all frames.
//!
//! The folder is written as a hidden sibling and renamed into place by
//! [`DatasetWriter::finish`], so a reader never sees half a dataset, and a writer dropped
//! before it finishes (an error, a panic) removes its files.
//!
//! ```
//! use image::RgbImage;
//! use llarva_lerobot::{Dataset, DatasetWriter, FrameToWrite, WriterOptions};
//!
//! let dir = tempfile::tempdir()?;
//! let out = dir.path().join("demos");
//! let options = WriterOptions::new(10, 32, 32, vec!["q".into()], vec!["dq".into()]);
//! let mut writer = DatasetWriter::create(&out, options)?;
//! let image = RgbImage::from_pixel(32, 32, image::Rgb([200, 30, 30]));
//! let frames: Vec<FrameToWrite> = (0..3)
//!     .map(|i| FrameToWrite { image: &image, state: vec![i as f32], action: vec![-(i as f32)] })
//!     .collect();
//! writer.add_episode("open the top drawer", &frames)?;
//! writer.finish()?;
//!
//! let dataset = Dataset::open(&out)?;
//! assert_eq!(dataset.episodes()[0].task(), "open the top drawer");
//! assert_eq!(dataset.read_episode(0, None)?[2].action, [-2.0]);
//! # Ok::<(), Box<dyn std::error::Error>>(())
//! ```

mod columns;
mod stats;

use std::collections::HashMap;
use std::fs;
use std::path::{Path, PathBuf};

use image::RgbImage;
use serde::ser::SerializeMap;
use serde::{Serialize, Serializer};
use serde_json::json;

use crate::error::{LeRobotError, Result};
use columns::{Kind, TableWriter, Values};
use stats::{ImageStats, NumberStats};

/// Files in a chunk folder, as LeRobot writes them (`chunks_size`).
pub const CHUNKS_SIZE: usize = 1000;
/// The size at which a data file is closed and the next begun, megabytes
/// (`data_files_size_in_mb`).
pub const DATA_FILE_MB: usize = 100;

/// What a dataset holds: its frame rate, robot, camera and the names of the state's and the
/// action's elements.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct WriterOptions {
    /// Frames per second (`fps`); a frame's timestamp is its index in the episode over it.
    pub fps: u32,
    /// `robot_type` in `info.json`; `null` when `None`.
    pub robot_type: Option<String>,
    /// The camera's feature key. Default `observation.images.front`.
    pub camera: String,
    /// The frames' width, pixels.
    pub width: u32,
    /// The frames' height, pixels.
    pub height: u32,
    /// One name per element of `observation.state`.
    pub state_names: Vec<String>,
    /// One name per element of `action`.
    pub action_names: Vec<String>,
}

impl WriterOptions {
    /// Options for `fps` frames a second of `width` x `height` frames from the camera
    /// `observation.images.front`, no robot type, and states and actions of these elements.
    pub fn new(
        fps: u32,
        width: u32,
        height: u32,
        state_names: Vec<String>,
        action_names: Vec<String>,
    ) -> WriterOptions {
        WriterOptions {
            fps,
            robot_type: None,
            camera: "observation.images.front".into(),
            width,
            height,
            state_names,
            action_names,
        }
    }
}

/// One frame to write: the camera image, the measured state and the action taken after it.
#[derive(Debug, Clone, PartialEq)]
pub struct FrameToWrite<'a> {
    /// The camera frame, of the options' size.
    pub image: &'a RgbImage,
    /// `observation.state`, one value per state name.
    pub state: Vec<f32>,
    /// `action`, one value per action name.
    pub action: Vec<f32>,
}

/// What [`DatasetWriter::finish`] wrote.
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
pub struct WriteSummary {
    /// The dataset folder.
    pub dir: PathBuf,
    /// Episodes written.
    pub episodes: usize,
    /// Frames written.
    pub frames: usize,
    /// Distinct tasks.
    pub tasks: usize,
    /// Data files (`data/chunk-*/file-*.parquet`).
    pub data_files: usize,
}

/// One row of the episodes table.
struct EpisodeRow {
    task: String,
    length: usize,
    chunk: usize,
    file: usize,
    from: usize,
}

/// Writes a LeRobot v3.0 dataset, an episode at a time (the module's example).
pub struct DatasetWriter {
    dir: PathBuf,
    tmp: PathBuf,
    options: WriterOptions,
    data: Option<TableWriter>,
    data_file: usize,
    data_files: usize,
    episodes: Vec<EpisodeRow>,
    tasks: Vec<String>,
    task_index: HashMap<String, usize>,
    frames: usize,
    stats: Stats,
    finished: bool,
}

/// The statistics of every feature, in `info.json`'s order.
struct Stats {
    image: ImageStats,
    state: NumberStats,
    action: NumberStats,
    timestamp: NumberStats,
    frame_index: NumberStats,
    episode_index: NumberStats,
    index: NumberStats,
    task_index: NumberStats,
}

/// The columns of a data file, in order.
const SCALARS: [(&str, &str); 5] = [
    ("timestamp", "float32"),
    ("frame_index", "int64"),
    ("episode_index", "int64"),
    ("index", "int64"),
    ("task_index", "int64"),
];

impl DatasetWriter {
    /// Begins a dataset at `dir`, which must not exist or be an empty folder (LeRobot, too,
    /// creates a dataset only in a new folder). Nothing appears at `dir` until
    /// [`DatasetWriter::finish`].
    ///
    /// # Errors
    /// [`LeRobotError::Invalid`] for options LeRobot cannot load (fps 0, an empty frame size,
    /// no state or action names, a camera key that is one of the index columns) or a `dir`
    /// that holds files; [`LeRobotError::Io`] when the folder cannot be made.
    pub fn create(dir: impl AsRef<Path>, options: WriterOptions) -> Result<DatasetWriter> {
        let dir = dir.as_ref().to_path_buf();
        let refuse = |message: String| LeRobotError::invalid(&dir, None, message);
        if options.fps == 0 {
            return Err(refuse(
                "fps 0: a dataset needs at least 1 frame a second".into(),
            ));
        }
        if options.width == 0 || options.height == 0 || options.width.max(options.height) > 8192 {
            return Err(refuse(format!(
                "frames of {} x {} pixels: each side must be 1 to 8192",
                options.width, options.height
            )));
        }
        if options.state_names.is_empty() || options.action_names.is_empty() {
            return Err(refuse(
                "the state and the action each need at least one element name".into(),
            ));
        }
        let reserved = ["observation.state", "action"];
        if options.camera.is_empty()
            || reserved.contains(&options.camera.as_str())
            || SCALARS.iter().any(|(k, _)| *k == options.camera)
        {
            return Err(refuse(format!(
                "camera key {:?}: it must be a new feature name, such as observation.images.front",
                options.camera
            )));
        }
        match fs::read_dir(&dir) {
            Ok(mut entries) => {
                if entries.next().is_some() {
                    return Err(refuse(
                        "already holds files: a LeRobot dataset is written into a new folder"
                            .into(),
                    ));
                }
            }
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
            Err(e) => return Err(LeRobotError::io(&dir, "cannot read the folder", &e)),
        }
        let name = dir
            .file_name()
            .map_or_else(|| "dataset".into(), |n| n.to_string_lossy().into_owned());
        let parent = dir
            .parent()
            .filter(|p| !p.as_os_str().is_empty())
            .unwrap_or_else(|| Path::new("."));
        let tmp = parent.join(format!(".{name}.tmp-{}", std::process::id()));
        if tmp.exists() {
            fs::remove_dir_all(&tmp)
                .map_err(|e| LeRobotError::io(&tmp, "cannot remove an earlier try", &e))?;
        }
        for sub in ["data/chunk-000", "meta/episodes/chunk-000"] {
            let path = tmp.join(sub);
            fs::create_dir_all(&path)
                .map_err(|e| LeRobotError::io(&path, "cannot create the folder", &e))?;
        }
        let stats = Stats {
            image: ImageStats::default(),
            state: NumberStats::new(options.state_names.len(), false),
            action: NumberStats::new(options.action_names.len(), false),
            timestamp: NumberStats::new(1, false),
            frame_index: NumberStats::new(1, true),
            episode_index: NumberStats::new(1, true),
            index: NumberStats::new(1, true),
            task_index: NumberStats::new(1, true),
        };
        Ok(DatasetWriter {
            dir,
            tmp,
            options,
            data: None,
            data_file: 0,
            data_files: 0,
            episodes: Vec::new(),
            tasks: Vec::new(),
            task_index: HashMap::new(),
            frames: 0,
            stats,
            finished: false,
        })
    }

    /// Episodes added so far.
    pub fn episodes(&self) -> usize {
        self.episodes.len()
    }

    /// Adds one episode of `frames` doing `task`, and returns its index.
    ///
    /// # Errors
    /// [`LeRobotError::Shape`] naming the episode and frame whose image size or state or
    /// action length differs from the options, [`LeRobotError::Invalid`] for no frames, an
    /// empty task or a value that is not finite; I/O and parquet errors naming the file.
    pub fn add_episode(&mut self, task: &str, frames: &[FrameToWrite<'_>]) -> Result<usize> {
        let episode = self.episodes.len();
        let dir = self.dir.clone();
        if frames.is_empty() {
            return Err(LeRobotError::invalid(&dir, Some(episode), "no frames"));
        }
        if task.trim().is_empty() {
            return Err(LeRobotError::invalid(&dir, Some(episode), "an empty task"));
        }
        let o = &self.options;
        for (i, f) in frames.iter().enumerate() {
            if f.image.dimensions() != (o.width, o.height) {
                return Err(LeRobotError::shape(
                    &dir,
                    Some(episode),
                    format!(
                        "frame {i}: a {} x {} image where the dataset's are {} x {}",
                        f.image.width(),
                        f.image.height(),
                        o.width,
                        o.height
                    ),
                ));
            }
            for (what, values, names) in [
                ("state", &f.state, &o.state_names),
                ("action", &f.action, &o.action_names),
            ] {
                if values.len() != names.len() {
                    return Err(LeRobotError::shape(
                        &dir,
                        Some(episode),
                        format!(
                            "frame {i}: {} {what} values for {} names",
                            values.len(),
                            names.len()
                        ),
                    ));
                }
                if let Some(bad) = values.iter().find(|v| !v.is_finite()) {
                    return Err(LeRobotError::invalid(
                        &dir,
                        Some(episode),
                        format!("frame {i}: {what} value {bad} is not finite"),
                    ));
                }
            }
        }
        let next = self.tasks.len();
        let task_index = *self.task_index.entry(task.to_string()).or_insert(next);
        if task_index == next {
            self.tasks.push(task.to_string());
        }
        let mut images = Vec::with_capacity(frames.len());
        for (i, f) in frames.iter().enumerate() {
            let mut png = Vec::new();
            f.image
                .write_to(&mut std::io::Cursor::new(&mut png), image::ImageFormat::Png)
                .map_err(|e| LeRobotError::Image {
                    path: dir.clone(),
                    episode,
                    frame: i,
                    message: format!("cannot encode the frame as PNG ({e})"),
                })?;
            images.push((png, format!("frame-{i:06}.png")));
        }
        let first = self.frames;
        let fps = f64::from(o.fps);
        let timestamps: Vec<f32> = (0..frames.len()).map(|i| (i as f64 / fps) as f32).collect();
        let columns = vec![
            Values::Image(images),
            Values::FloatList(frames.iter().map(|f| f.state.clone()).collect()),
            Values::FloatList(frames.iter().map(|f| f.action.clone()).collect()),
            Values::Float(timestamps.clone()),
            Values::Int64((0..frames.len() as i64).collect()),
            Values::Int64(vec![episode as i64; frames.len()]),
            Values::Int64((first as i64..(first + frames.len()) as i64).collect()),
            Values::Int64(vec![task_index as i64; frames.len()]),
        ];
        if self.data.is_none() {
            self.data = Some(self.open_data_file()?);
        }
        let (chunk, file) = (self.data_file / CHUNKS_SIZE, self.data_file % CHUNKS_SIZE);
        let data = self.data.as_mut().expect("opened above");
        data.write_row_group(&columns)?;
        if data.bytes_written() >= DATA_FILE_MB * 1_000_000 {
            self.data.take().expect("open").finish()?;
            self.data_file += 1;
        }
        for (i, f) in frames.iter().enumerate() {
            let s = &mut self.stats;
            s.image.push(f.image.as_raw());
            s.state.push(f.state.iter().map(|&v| f64::from(v)));
            s.action.push(f.action.iter().map(|&v| f64::from(v)));
            s.timestamp.push([f64::from(timestamps[i])]);
            s.frame_index.push([i as f64]);
            s.episode_index.push([episode as f64]);
            s.index.push([(first + i) as f64]);
            s.task_index.push([task_index as f64]);
        }
        self.frames += frames.len();
        self.episodes.push(EpisodeRow {
            task: task.to_string(),
            length: frames.len(),
            chunk,
            file,
            from: first,
        });
        Ok(episode)
    }

    fn data_columns(&self) -> Vec<(&str, Kind)> {
        let mut columns = vec![
            (self.options.camera.as_str(), Kind::Image),
            ("observation.state", Kind::FloatList),
            ("action", Kind::FloatList),
        ];
        columns.extend(SCALARS.iter().map(|&(k, dtype)| {
            (
                k,
                if dtype == "float32" {
                    Kind::Float
                } else {
                    Kind::Int64
                },
            )
        }));
        columns
    }

    fn open_data_file(&mut self) -> Result<TableWriter> {
        let (chunk, file) = (self.data_file / CHUNKS_SIZE, self.data_file % CHUNKS_SIZE);
        let folder = self.tmp.join(format!("data/chunk-{chunk:03}"));
        fs::create_dir_all(&folder)
            .map_err(|e| LeRobotError::io(&folder, "cannot create the folder", &e))?;
        let path = folder.join(format!("file-{file:03}.parquet"));
        let hf = json!({ "info": { "features": self.hf_features() } }).to_string();
        self.data_files += 1;
        TableWriter::create(
            &path,
            &self.data_columns(),
            vec![("huggingface".into(), hf)],
        )
    }

    /// The data file's columns as `datasets` features.
    fn hf_features(&self) -> serde_json::Value {
        let list = |n: usize| json!({"feature": {"dtype": "float32", "_type": "Value"}, "length": n, "_type": "List"});
        let mut features = serde_json::Map::new();
        features.insert(self.options.camera.clone(), json!({"_type": "Image"}));
        features.insert(
            "observation.state".into(),
            list(self.options.state_names.len()),
        );
        features.insert("action".into(), list(self.options.action_names.len()));
        for (key, dtype) in SCALARS {
            features.insert(key.into(), json!({"dtype": dtype, "_type": "Value"}));
        }
        serde_json::Value::Object(features)
    }

    /// Closes the data file, writes the metadata and renames the folder into place.
    ///
    /// # Errors
    /// [`LeRobotError::Invalid`] when no episode was added; I/O and parquet errors naming the
    /// file. The folder is not created then.
    pub fn finish(mut self) -> Result<WriteSummary> {
        if self.episodes.is_empty() {
            return Err(LeRobotError::invalid(
                &self.dir,
                None,
                "no episode was added: LeRobot loads no empty dataset",
            ));
        }
        if let Some(data) = self.data.take() {
            data.finish()?;
        }
        self.write_tasks()?;
        self.write_episodes()?;
        self.write_json("meta/stats.json", &self.stats_json())?;
        self.write_json("meta/info.json", &self.info())?;
        if self.dir.is_dir() {
            // An empty folder (checked at create), which the rename replaces.
            fs::remove_dir(&self.dir)
                .map_err(|e| LeRobotError::io(&self.dir, "cannot replace the empty folder", &e))?;
        }
        fs::rename(&self.tmp, &self.dir).map_err(|e| {
            LeRobotError::io(
                &self.dir,
                "cannot rename the finished dataset into place",
                &e,
            )
        })?;
        self.finished = true;
        Ok(WriteSummary {
            dir: self.dir.clone(),
            episodes: self.episodes.len(),
            frames: self.frames,
            tasks: self.tasks.len(),
            data_files: self.data_files,
        })
    }

    fn write_tasks(&self) -> Result<()> {
        let path = self.tmp.join("meta/tasks.parquet");
        let pandas = json!({
            "index_columns": ["__index_level_0__"],
            "column_indexes": [{"name": null, "field_name": null, "pandas_type": "unicode",
                "numpy_type": "object", "metadata": {"encoding": "UTF-8"}}],
            "columns": [
                {"name": "task_index", "field_name": "task_index", "pandas_type": "int64",
                    "numpy_type": "int64", "metadata": null},
                {"name": null, "field_name": "__index_level_0__", "pandas_type": "unicode",
                    "numpy_type": "object", "metadata": null}
            ],
            "attributes": {},
            "creator": {"library": "llarva-lerobot", "version": env!("CARGO_PKG_VERSION")},
            "pandas_version": "2.2.3"
        });
        let mut table = TableWriter::create(
            &path,
            &[
                ("task_index", Kind::Int64),
                ("__index_level_0__", Kind::Text),
            ],
            vec![("pandas".into(), pandas.to_string())],
        )?;
        table.write_row_group(&[
            Values::Int64((0..self.tasks.len() as i64).collect()),
            Values::Text(self.tasks.clone()),
        ])?;
        table.finish()
    }

    fn write_episodes(&self) -> Result<()> {
        let path = self.tmp.join("meta/episodes/chunk-000/file-000.parquet");
        let columns = [
            ("episode_index", Kind::Int64),
            ("tasks", Kind::TextList),
            ("length", Kind::Int64),
            ("data/chunk_index", Kind::Int64),
            ("data/file_index", Kind::Int64),
            ("dataset_from_index", Kind::Int64),
            ("dataset_to_index", Kind::Int64),
            ("meta/episodes/chunk_index", Kind::Int64),
            ("meta/episodes/file_index", Kind::Int64),
        ];
        let mut table = TableWriter::create(&path, &columns, Vec::new())?;
        let e = &self.episodes;
        let ints = |f: &dyn Fn(usize, &EpisodeRow) -> usize| {
            Values::Int64(e.iter().enumerate().map(|(i, r)| f(i, r) as i64).collect())
        };
        table.write_row_group(&[
            ints(&|i, _| i),
            Values::TextList(e.iter().map(|r| vec![r.task.clone()]).collect()),
            ints(&|_, r| r.length),
            ints(&|_, r| r.chunk),
            ints(&|_, r| r.file),
            ints(&|_, r| r.from),
            ints(&|_, r| r.from + r.length),
            ints(&|_, _| 0),
            ints(&|_, _| 0),
        ])?;
        table.finish()
    }

    fn stats_json(&self) -> serde_json::Value {
        let s = &self.stats;
        let mut out = serde_json::Map::new();
        out.insert(self.options.camera.clone(), s.image.to_json());
        out.insert("observation.state".into(), s.state.to_json());
        out.insert("action".into(), s.action.to_json());
        out.insert("timestamp".into(), s.timestamp.to_json());
        out.insert("frame_index".into(), s.frame_index.to_json());
        out.insert("episode_index".into(), s.episode_index.to_json());
        out.insert("index".into(), s.index.to_json());
        out.insert("task_index".into(), s.task_index.to_json());
        serde_json::Value::Object(out)
    }

    fn info(&self) -> Info<'_> {
        let o = &self.options;
        let mut features = vec![
            (
                o.camera.as_str(),
                FeatureEntry {
                    dtype: "image",
                    shape: vec![o.height as usize, o.width as usize, 3],
                    names: Some(vec!["height".into(), "width".into(), "channels".into()]),
                },
            ),
            (
                "observation.state",
                FeatureEntry {
                    dtype: "float32",
                    shape: vec![o.state_names.len()],
                    names: Some(o.state_names.clone()),
                },
            ),
            (
                "action",
                FeatureEntry {
                    dtype: "float32",
                    shape: vec![o.action_names.len()],
                    names: Some(o.action_names.clone()),
                },
            ),
        ];
        features.extend(SCALARS.iter().map(|&(key, dtype)| {
            (
                key,
                FeatureEntry {
                    dtype,
                    shape: vec![1],
                    names: None,
                },
            )
        }));
        Info {
            codebase_version: "v3.0",
            robot_type: o.robot_type.as_deref(),
            total_episodes: self.episodes.len(),
            total_frames: self.frames,
            total_tasks: self.tasks.len(),
            chunks_size: CHUNKS_SIZE,
            data_files_size_in_mb: DATA_FILE_MB,
            video_files_size_in_mb: 200,
            fps: o.fps,
            splits: json!({ "train": format!("0:{}", self.episodes.len()) }),
            data_path: "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
            video_path: None,
            features: Features(features),
        }
    }

    fn write_json(&self, name: &str, value: &impl Serialize) -> Result<()> {
        let path = self.tmp.join(name);
        let text = serde_json::to_string_pretty(value).map_err(|e| LeRobotError::Json {
            path: path.clone(),
            message: format!("cannot serialize ({e})"),
        })?;
        fs::write(&path, text + "\n").map_err(|e| LeRobotError::io(&path, "cannot write", &e))
    }
}

impl Drop for DatasetWriter {
    fn drop(&mut self) {
        if !self.finished {
            // An unfinished dataset leaves nothing behind.
            let _ = fs::remove_dir_all(&self.tmp);
        }
    }
}

/// `meta/info.json`, in the key order LeRobot 0.4 writes.
#[derive(Serialize)]
struct Info<'a> {
    codebase_version: &'static str,
    robot_type: Option<&'a str>,
    total_episodes: usize,
    total_frames: usize,
    total_tasks: usize,
    chunks_size: usize,
    data_files_size_in_mb: usize,
    video_files_size_in_mb: usize,
    fps: u32,
    splits: serde_json::Value,
    data_path: &'static str,
    video_path: Option<&'static str>,
    features: Features<'a>,
}

#[derive(Serialize)]
struct FeatureEntry {
    dtype: &'static str,
    shape: Vec<usize>,
    names: Option<Vec<String>>,
}

/// The features as a map in their order.
struct Features<'a>(Vec<(&'a str, FeatureEntry)>);

impl Serialize for Features<'_> {
    fn serialize<S: Serializer>(&self, serializer: S) -> std::result::Result<S::Ok, S::Error> {
        let mut map = serializer.serialize_map(Some(self.0.len()))?;
        for (key, feature) in &self.0 {
            map.serialize_entry(key, feature)?;
        }
        map.end()
    }
}
