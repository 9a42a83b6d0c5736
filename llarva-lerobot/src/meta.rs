//! The metadata beside the data: the features every reader needs, the tasks and episodes
//! tables of both versions, and where each episode's rows are.

use std::collections::BTreeMap;
use std::io::Read;
use std::path::{Path, PathBuf};

use parquet::record::Field;

use crate::error::{LeRobotError, Result};
use crate::info::{fill_template, Info, Slot};
use crate::table::{as_f64, as_i64, as_str_list, field, Table};
use crate::Limits;

/// The state feature: the history of an instruction.
pub const STATE: &str = "observation.state";
/// The action feature: the answer's actions.
pub const ACTION: &str = "action";
/// The columns every LeRobot data file has besides its features.
pub(crate) const INDEX_COLUMNS: [&str; 5] = [
    "timestamp",
    "frame_index",
    "episode_index",
    "index",
    "task_index",
];

/// One episode of the episodes table.
#[derive(Debug, Clone, PartialEq)]
pub struct Episode {
    /// The episode's index (`episode_index`).
    pub index: usize,
    /// Its tasks, as the episodes table lists them (one for every dataset LeRobot records).
    pub tasks: Vec<String>,
    /// Its frames (data rows).
    pub length: usize,
    pub(crate) location: Location,
    /// Where each video feature's frames of the episode are.
    pub(crate) videos: Vec<VideoSpan>,
}

/// An episode's frames of one video feature: the mp4 file and the time its first frame is at.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct VideoSpan {
    /// The video feature's key.
    pub(crate) key: String,
    /// The mp4 file, relative to the dataset folder.
    pub(crate) file: PathBuf,
    /// The episode's first frame's time in the file, seconds (0 in v2.1's per-episode files).
    pub(crate) from_s: f64,
}

/// A dataset's video feature keys.
fn video_keys(info: &Info) -> Vec<String> {
    info.cameras()
        .filter(|f| f.dtype == "video")
        .map(|f| f.key.clone())
        .collect()
}

/// The video path template, which a dataset with video features must have.
fn video_template<'a>(info: &'a Info, info_path: &Path) -> Result<&'a str> {
    info.video_path.as_deref().ok_or_else(|| {
        LeRobotError::invalid(
            info_path,
            None,
            "the dataset has video features but no video_path template",
        )
    })
}

impl Episode {
    /// The episode's task: the first of [`Episode::tasks`] (empty when it lists none).
    pub fn task(&self) -> &str {
        self.tasks.first().map_or("", String::as_str)
    }
}

/// Where an episode's rows are.
#[derive(Debug, Clone, PartialEq)]
pub(crate) enum Location {
    /// v3.0: the rows of global index `from..from + length` in a file that holds several
    /// episodes.
    Concatenated { data: PathBuf, from: u64 },
    /// v2.1: the whole file.
    PerEpisode { data: PathBuf },
}

pub(crate) fn to_usize(value: u64) -> usize {
    usize::try_from(value).unwrap_or(usize::MAX)
}

/// The features every reader of this crate needs: a state and an action vector, and the
/// index columns.
pub(crate) fn check_features(info: &Info, path: &Path) -> Result<()> {
    let keys: Vec<&str> = info.features.iter().map(|f| f.key.as_str()).collect();
    for key in [STATE, ACTION].into_iter().chain(INDEX_COLUMNS) {
        let feature = info.feature(key).ok_or_else(|| {
            LeRobotError::invalid(
                path,
                None,
                format!("no feature {key:?}; the features are {keys:?}"),
            )
        })?;
        let vector = key == STATE || key == ACTION;
        if vector && (feature.shape.len() != 1 || feature.shape[0] == 0) {
            return Err(LeRobotError::shape(
                path,
                None,
                format!(
                    "{key} has the shape {:?}; a state or action is a vector, shape [n]",
                    feature.shape
                ),
            ));
        }
    }
    Ok(())
}

/// A metadata text file, its size checked before it is read.
pub(crate) fn read_text(path: &Path, limits: &Limits) -> Result<String> {
    let file = std::fs::File::open(path).map_err(|e| LeRobotError::io(path, "cannot open", &e))?;
    let size = file
        .metadata()
        .map_err(|e| LeRobotError::io(path, "cannot read the size", &e))?
        .len();
    if size > limits.metadata_bytes {
        return Err(LeRobotError::TooLarge {
            path: path.to_path_buf(),
            episode: None,
            what: "the metadata file (bytes)".into(),
            size,
            limit: limits.metadata_bytes,
        });
    }
    let mut text = String::new();
    file.take(limits.metadata_bytes)
        .read_to_string(&mut text)
        .map_err(|e| LeRobotError::io(path, "cannot read as UTF-8 text", &e))?;
    Ok(text)
}

/// The lines of a JSON Lines file, each parsed, with their line numbers (from 1).
fn read_jsonl<T: serde::de::DeserializeOwned>(
    path: &Path,
    limits: &Limits,
    max_lines: usize,
) -> Result<Vec<T>> {
    let text = read_text(path, limits)?;
    let mut out = Vec::new();
    for (number, line) in text.lines().enumerate() {
        if line.trim().is_empty() {
            continue;
        }
        if out.len() >= max_lines {
            return Err(LeRobotError::TooLarge {
                path: path.to_path_buf(),
                episode: None,
                what: "the table (lines)".into(),
                size: out.len() as u64 + 1,
                limit: max_lines as u64,
            });
        }
        out.push(serde_json::from_str(line).map_err(|e| LeRobotError::Json {
            path: path.to_path_buf(),
            message: format!("line {}: {e}", number + 1),
        })?);
    }
    Ok(out)
}

/// A tasks table, keyed by `task_index`, duplicates refused.
fn task_map(path: &Path, entries: Vec<(i64, String)>) -> Result<BTreeMap<usize, String>> {
    let mut tasks = BTreeMap::new();
    for (index, text) in entries {
        let index = usize::try_from(index).map_err(|_| {
            LeRobotError::invalid(path, None, format!("task_index {index} is negative"))
        })?;
        if tasks.insert(index, text).is_some() {
            return Err(LeRobotError::invalid(
                path,
                None,
                format!("task_index {index} appears twice"),
            ));
        }
    }
    Ok(tasks)
}

/// v2.1's `meta/tasks.jsonl`.
pub(crate) fn read_tasks_v2(path: &Path, limits: &Limits) -> Result<BTreeMap<usize, String>> {
    #[derive(serde::Deserialize)]
    struct Line {
        task_index: i64,
        task: String,
    }
    let lines: Vec<Line> = read_jsonl(path, limits, limits.tasks)?;
    task_map(
        path,
        lines.into_iter().map(|l| (l.task_index, l.task)).collect(),
    )
}

/// v3.0's `meta/tasks.parquet`: `task_index` and the task text, which pandas wrote as the
/// frame's index (a column named `__index_level_0__` by LeRobot 0.4, `task` by 0.7; the
/// `pandas` metadata names it).
pub(crate) fn read_tasks_v3(path: &Path, limits: &Limits) -> Result<BTreeMap<usize, String>> {
    let table = Table::open(path, None, limits)?;
    check_rows(&table, limits.tasks as u64, "tasks")?;
    let columns = table.columns();
    let from_pandas = table
        .metadata_value("pandas")
        .and_then(|text| serde_json::from_str::<serde_json::Value>(text).ok())
        .and_then(|meta| {
            meta.get("index_columns")?
                .as_array()?
                .iter()
                .filter_map(|c| c.as_str())
                .find(|c| columns.iter().any(|col| col == c))
                .map(str::to_string)
        });
    let text_column = from_pandas
        .or_else(|| {
            ["task", "__index_level_0__"]
                .into_iter()
                .find(|c| columns.iter().any(|col| col == c))
                .map(str::to_string)
        })
        .ok_or_else(|| {
            LeRobotError::invalid(
                path,
                None,
                format!(
                    "no task text column (`task` or the pandas index `__index_level_0__`); the columns are {columns:?}"
                ),
            )
        })?;
    let mut entries = Vec::new();
    table.for_rows(
        &["task_index", &text_column],
        0..table.num_rows(),
        limits,
        |at, row| {
            let index = field(&row, "task_index").and_then(as_i64);
            let text = match field(&row, &text_column) {
                Some(Field::Str(text)) => Some(text.clone()),
                _ => None,
            };
            match (index, text) {
                (Some(index), Some(text)) => {
                    entries.push((index, text));
                    Ok(())
                }
                _ => Err(LeRobotError::invalid(
                    path,
                    None,
                    format!("row {at}: no task_index or no task text"),
                )),
            }
        },
    )?;
    task_map(path, entries)
}

fn check_rows(table: &Table, limit: u64, what: &str) -> Result<()> {
    if table.num_rows() > limit {
        return Err(LeRobotError::TooLarge {
            path: table.path().to_path_buf(),
            episode: None,
            what: format!("the {what} table (rows)"),
            size: table.num_rows(),
            limit,
        });
    }
    Ok(())
}

/// v2.1's `meta/episodes.jsonl`; each episode's data file from the template.
pub(crate) fn read_episodes_v2(root: &Path, info: &Info, limits: &Limits) -> Result<Vec<Episode>> {
    #[derive(serde::Deserialize)]
    struct Line {
        episode_index: u64,
        tasks: Vec<String>,
        length: u64,
    }
    let path = root.join("meta/episodes.jsonl");
    let info_path = root.join("meta/info.json");
    let lines: Vec<Line> = read_jsonl(&path, limits, limits.episodes)?;
    let mut episodes = Vec::with_capacity(lines.len());
    for line in lines {
        let index = to_usize(line.episode_index);
        let data = fill_template(
            &info.data_path,
            &[
                ("episode_chunk", Slot::Number(index / info.chunks_size)),
                ("episode_index", Slot::Number(index)),
            ],
            &info_path,
        )?;
        let mut videos = Vec::new();
        for key in video_keys(info) {
            let file = fill_template(
                video_template(info, &info_path)?,
                &[
                    ("episode_chunk", Slot::Number(index / info.chunks_size)),
                    ("video_key", Slot::Text(&key)),
                    ("episode_index", Slot::Number(index)),
                ],
                &info_path,
            )?;
            videos.push(VideoSpan {
                key,
                file,
                from_s: 0.0,
            });
        }
        episodes.push(Episode {
            index,
            tasks: line.tasks,
            length: checked_length(&path, index, line.length, limits)?,
            location: Location::PerEpisode { data },
            videos,
        });
    }
    sorted(&path, episodes)
}

/// v3.0's episodes tables, `meta/episodes/chunk-*/file-*.parquet`, in file order.
pub(crate) fn read_episodes_v3(root: &Path, info: &Info, limits: &Limits) -> Result<Vec<Episode>> {
    let folder = root.join("meta/episodes");
    let info_path = root.join("meta/info.json");
    let mut files = Vec::new();
    for chunk in sorted_entries(&folder, "chunk-", "")? {
        files.extend(sorted_entries(&chunk, "file-", ".parquet")?);
    }
    if files.is_empty() {
        return Err(LeRobotError::Io {
            path: folder,
            message: "no episodes table (chunk-*/file-*.parquet)".into(),
        });
    }
    let keys = video_keys(info);
    let mut columns: Vec<String> = [
        "episode_index",
        "tasks",
        "length",
        "data/chunk_index",
        "data/file_index",
        "dataset_from_index",
        "dataset_to_index",
    ]
    .map(String::from)
    .to_vec();
    for key in &keys {
        for part in ["chunk_index", "file_index", "from_timestamp"] {
            columns.push(format!("videos/{key}/{part}"));
        }
    }
    let columns: Vec<&str> = columns.iter().map(String::as_str).collect();
    let mut episodes = Vec::new();
    for path in files {
        let table = Table::open(&path, None, limits)?;
        check_rows(
            &table,
            (limits.episodes - episodes.len()) as u64,
            "episodes",
        )?;
        table.for_rows(&columns, 0..table.num_rows(), limits, |at, row| {
            let int = |name: &str| -> Result<u64> {
                field(&row, name)
                    .and_then(as_i64)
                    .and_then(|v| u64::try_from(v).ok())
                    .ok_or_else(|| {
                        LeRobotError::invalid(&path, None, format!("row {at}: {name} is not an index"))
                    })
            };
            let index = to_usize(int("episode_index")?);
            let tasks = field(&row, "tasks").and_then(as_str_list).ok_or_else(|| {
                LeRobotError::invalid(&path, Some(index), "tasks is not a list of strings")
            })?;
            let length = checked_length(&path, index, int("length")?, limits)?;
            let (from, to) = (int("dataset_from_index")?, int("dataset_to_index")?);
            if to.checked_sub(from) != Some(length as u64) {
                return Err(LeRobotError::EpisodeRange {
                    path: path.clone(),
                    episode: index,
                    message: format!(
                        "dataset_from_index..dataset_to_index is {from}..{to}, which is not its length {length}"
                    ),
                });
            }
            let data = fill_template(
                &info.data_path,
                &[
                    ("chunk_index", Slot::Number(to_usize(int("data/chunk_index")?))),
                    ("file_index", Slot::Number(to_usize(int("data/file_index")?))),
                ],
                &info_path,
            )?;
            let mut videos = Vec::new();
            for key in &keys {
                let column = |part: &str| format!("videos/{key}/{part}");
                let from_s = field(&row, &column("from_timestamp"))
                    .and_then(as_f64)
                    .filter(|t| t.is_finite() && *t >= 0.0)
                    .ok_or_else(|| {
                        LeRobotError::invalid(
                            &path,
                            Some(index),
                            format!("{} is not a time in seconds", column("from_timestamp")),
                        )
                    })?;
                let file = fill_template(
                    video_template(info, &info_path)?,
                    &[
                        ("video_key", Slot::Text(key)),
                        ("chunk_index", Slot::Number(to_usize(int(&column("chunk_index"))?))),
                        ("file_index", Slot::Number(to_usize(int(&column("file_index"))?))),
                    ],
                    &info_path,
                )?;
                videos.push(VideoSpan {
                    key: key.clone(),
                    file,
                    from_s,
                });
            }
            episodes.push(Episode {
                index,
                tasks,
                length,
                location: Location::Concatenated { data, from },
                videos,
            });
            Ok(())
        })?;
    }
    sorted(&root.join("meta/episodes"), episodes)
}

fn checked_length(path: &Path, episode: usize, length: u64, limits: &Limits) -> Result<usize> {
    if length > limits.episode_frames as u64 {
        return Err(LeRobotError::TooLarge {
            path: path.to_path_buf(),
            episode: Some(episode),
            what: "the episode's length (frames)".into(),
            size: length,
            limit: limits.episode_frames as u64,
        });
    }
    Ok(to_usize(length))
}

/// Episodes by index, each index once.
fn sorted(path: &Path, mut episodes: Vec<Episode>) -> Result<Vec<Episode>> {
    episodes.sort_by_key(|e| e.index);
    if let Some(pair) = episodes.windows(2).find(|w| w[0].index == w[1].index) {
        return Err(LeRobotError::invalid(
            path,
            Some(pair[0].index),
            "the episode appears twice in the episodes table",
        ));
    }
    Ok(episodes)
}

/// The entries of `folder` named `prefix*suffix`, sorted by name (LeRobot's zero-padded
/// numbers sort in order).
fn sorted_entries(folder: &Path, prefix: &str, suffix: &str) -> Result<Vec<PathBuf>> {
    let entries =
        std::fs::read_dir(folder).map_err(|e| LeRobotError::io(folder, "cannot list", &e))?;
    let mut paths = Vec::new();
    for entry in entries {
        let entry = entry.map_err(|e| LeRobotError::io(folder, "cannot list", &e))?;
        let name = entry.file_name().to_string_lossy().into_owned();
        if name.starts_with(prefix) && name.ends_with(suffix) {
            paths.push(entry.path());
        }
        if paths.len() > 100_000 {
            return Err(LeRobotError::TooLarge {
                path: folder.to_path_buf(),
                episode: None,
                what: "the folder (entries)".into(),
                size: paths.len() as u64,
                limit: 100_000,
            });
        }
    }
    paths.sort();
    Ok(paths)
}
