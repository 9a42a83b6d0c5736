//! Validating a LLaVA dataset on disk, as `llarva data check` does: every record parsed by
//! the grammar of llarva-prompt and, where asked, its image decoded by llarva-model's reader
//! and its trace checked against the image's size. The check needs both crates, so it is here.
//! A LeRobot dataset folder is checked the same way, its frames mapped to records as
//! `llarva data import lerobot` maps them ([`check_lerobot`]).

use std::io::Write;
use std::path::{Path, PathBuf};

use llarva_lerobot::import::ImportOptions;
use llarva_lerobot::records::episode_records;
use llarva_lerobot::Dataset;
use llarva_prompt::{read_dataset, ImageSize, PromptError, Sample};
use serde::Serialize;

/// One failed record of a [`DatasetReport`].
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
pub struct RecordFailure {
    /// Position of the record in the file, from 0.
    pub index: usize,
    /// The record's id as written (`?` when it has none).
    pub id: String,
    /// Byte offset where the record starts in the file.
    pub file_offset: Option<usize>,
    /// Byte offset of the fault inside the failing text, for parse errors.
    pub offset: Option<usize>,
    /// Why it failed.
    pub reason: String,
}

/// What [`check_dataset`] found.
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
pub struct DatasetReport {
    /// The annotation file.
    pub file: PathBuf,
    /// Records in it.
    pub records: usize,
    /// Records that passed.
    pub ok: usize,
    /// Records that failed.
    pub failed: usize,
    /// The failures, in file order.
    pub failures: Vec<RecordFailure>,
}

impl DatasetReport {
    /// Writes the report as `llarva data check` prints it: `N ok, M failed`, then a line per
    /// failure (index, id, byte offset in the file where known, reason); or as JSON.
    ///
    /// # Errors
    /// When `out` fails.
    pub fn write(&self, out: &mut dyn Write, json: bool) -> std::io::Result<()> {
        if json {
            serde_json::to_writer_pretty(&mut *out, self).map_err(std::io::Error::from)?;
            return writeln!(out);
        }
        writeln!(out, "{} ok, {} failed", self.ok, self.failed)?;
        for f in &self.failures {
            // The reason of a parse error names the byte inside the failing text already.
            let at = f
                .file_offset
                .map_or_else(String::new, |o| format!(" (file byte {o})"));
            writeln!(out, "#{} id {}{at}: {}", f.index, f.id, f.reason)?;
        }
        Ok(())
    }
}

/// Checks `path`: a LeRobot dataset ([`check_lerobot`]; a folder with `meta/info.json`, or
/// `lerobot:DIR[#camera=KEY,robot=R,control=C,history=H,steps=N]` as `--data` takes it;
/// `image_root` must be `None`, its frames are inside it) or an annotation file
/// ([`check_dataset`]).
///
/// # Errors
/// When the file or the dataset cannot be read at all, or an option after `#` is not one a
/// LeRobot dataset takes.
pub fn check_path(path: &Path, image_root: Option<&Path>) -> anyhow::Result<DatasetReport> {
    let data = match crate::lerobot::LeRobotData::parse(path) {
        None => return Ok(check_dataset(path, image_root)?),
        Some(Err(message)) => anyhow::bail!("{}: {message}", path.display()),
        Some(Ok(data)) => data,
    };
    if image_root.is_some() {
        anyhow::bail!(
            "{} is a LeRobot dataset, whose frames are inside it: drop --image-root",
            path.display()
        );
    }
    Ok(check_lerobot(&Dataset::open(&data.dir)?, &data.options)?)
}

/// Checks a LeRobot dataset as the records `llarva data import lerobot` would write from it
/// with `options` (the camera given, else the first image feature; the robot given, else its
/// `robot_type`, or `LeRobot` where it names none; h and n as given): every episode read, each
/// of its frames decoded in full, every record made and parsed back. An episode that cannot
/// be read is one failure (id `episode_E`, the reason naming the file); a record whose image
/// does not decode is one too.
///
/// # Errors
/// When the dataset has no camera (or not the one named), or `options` do not apply to it.
pub fn check_lerobot(
    dataset: &Dataset,
    options: &ImportOptions,
) -> llarva_lerobot::Result<DatasetReport> {
    let mut options = options.clone();
    if options.robot.is_none() && dataset.info().robot_type.is_none() {
        options.robot = Some("LeRobot".into());
    }
    let (camera, options) = options.resolve(dataset)?;
    let side = llarva_lerobot::Limits::default().image_side;
    let (mut records, mut failures) = (0, Vec::new());
    let failure = |index: usize, id: String, reason: String| RecordFailure {
        index,
        id,
        file_offset: None,
        offset: None,
        reason,
    };
    for episode in dataset.episodes() {
        let made = dataset
            .read_episode(episode.index, Some(&camera))
            .and_then(|frames| {
                let (made, _) =
                    episode_records(dataset, episode, &frames, |t| t.to_string(), &options)?;
                Ok((made, frames))
            });
        match made {
            Err(e) => {
                let id = format!("episode_{}", episode.index);
                failures.push(failure(records + failures.len(), id, e.to_string()));
            }
            Ok((made, frames)) => {
                for (record, frame) in made.iter().zip(&frames) {
                    match frame.image.as_ref().map(|i| i.decode_rgb(side)) {
                        Some(Err(reason)) => failures.push(failure(
                            records + failures.len(),
                            record.id.to_string(),
                            format!(
                                "{reason} (episode {}, frame {})",
                                episode.index, frame.frame_index
                            ),
                        )),
                        _ => records += 1,
                    }
                }
            }
        }
    }
    Ok(DatasetReport {
        file: dataset.root().to_path_buf(),
        records: records + failures.len(),
        ok: records,
        failed: failures.len(),
        failures,
    })
}

/// Checks every record of the annotation file `file` (a JSON array or JSON Lines): that it
/// parses, and with `image_root` that its image exists under that folder, decodes in full,
/// and holds its trace.
///
/// # Errors
/// When the file cannot be read at all (a bad record is a [`RecordFailure`], not an error).
pub fn check_dataset(file: &Path, image_root: Option<&Path>) -> Result<DatasetReport, PromptError> {
    let samples = read_dataset(file)?;
    let mut failures = Vec::new();
    for (index, sample) in samples.iter().enumerate() {
        let result = match sample {
            Ok(sample) => match image_root {
                Some(root) => check_image(sample, root).map_err(|reason| RecordFailure {
                    index,
                    id: sample.id.to_string(),
                    file_offset: None,
                    offset: None,
                    reason,
                }),
                None => Ok(()),
            },
            Err(err) => Err(failure(index, err)),
        };
        if let Err(failure) = result {
            failures.push(failure);
        }
    }
    Ok(DatasetReport {
        file: file.to_path_buf(),
        records: samples.len(),
        ok: samples.len() - failures.len(),
        failed: failures.len(),
        failures,
    })
}

fn failure(index: usize, err: &PromptError) -> RecordFailure {
    match err {
        PromptError::Record {
            index,
            id,
            file_offset,
            source,
        } => RecordFailure {
            index: *index,
            id: id.clone(),
            file_offset: *file_offset,
            offset: source.offset(),
            reason: source.to_string(),
        },
        other => RecordFailure {
            index,
            id: "?".into(),
            file_offset: None,
            offset: other.offset(),
            reason: other.to_string(),
        },
    }
}

/// Checks that the sample's image exists under `root` and that its trace lies inside it.
fn check_image(sample: &Sample, root: &Path) -> Result<(), String> {
    let Some(relative) = &sample.image else {
        return Ok(());
    };
    // Confined to the root (a leading `/` is the root), as every reader of a dataset does.
    let path = llarva_prompt::resolve_image(root, relative).map_err(|e| e.to_string())?;
    // Decode in full: a dataset with a truncated frame should fail here, not mid-training.
    let image = llarva_model::read_rgb(&path).map_err(|e| e.to_string())?;
    let size = ImageSize {
        width: image.width(),
        height: image.height(),
    };
    match &sample.response {
        Some(response) => response
            .check(&sample.instruction, Some(size))
            .map_err(|e| format!("{e} ({})", path.display())),
        None => Ok(()),
    }
}

/// `llarva data import lerobot`: [`llarva_lerobot::import::import`] holding the output
/// folder's lock ([`llarva_nn::OutLock`]) for the whole import, so that a second import into
/// the same `out` is refused naming the first one's pid.
///
/// # Errors
/// [`llarva_nn::NnError::OutputLocked`] while another process writes `out`; as
/// [`llarva_lerobot::import::import`].
pub fn import_lerobot(
    dir: &Path,
    out: &Path,
    options: &llarva_lerobot::import::ImportOptions,
    progress: impl FnMut(llarva_lerobot::import::ImportEvent),
) -> anyhow::Result<llarva_lerobot::import::ImportSummary> {
    let _lock = llarva_nn::OutLock::acquire(out)?;
    Ok(llarva_lerobot::import::import(dir, out, options, progress)?)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// An episode that cannot be read is one failure naming its file; the others check.
    #[test]
    fn a_broken_lerobot_episode_is_one_failure() {
        let fixture = Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("../llarva-lerobot/tests/fixtures/lerobot-0.3.3/image");
        let temp = tempfile::tempdir().unwrap();
        let dir = temp.path().join("dataset");
        let copy = |relative: &str| {
            let target = dir.join(relative);
            std::fs::create_dir_all(target.parent().unwrap()).unwrap();
            std::fs::write(&target, std::fs::read(fixture.join(relative)).unwrap()).unwrap();
        };
        for file in ["meta/info.json", "meta/tasks.jsonl", "meta/episodes.jsonl"] {
            copy(file);
        }
        for e in 0..3 {
            copy(&format!("data/chunk-000/episode_{e:06}.parquet"));
        }
        let torn = dir.join("data/chunk-000/episode_000001.parquet");
        let bytes = std::fs::read(&torn).unwrap();
        std::fs::write(&torn, &bytes[..bytes.len() / 2]).unwrap();
        let report = check_path(&dir, None).unwrap();
        assert_eq!((report.ok, report.failed, report.records), (40, 1, 41));
        let failure = &report.failures[0];
        assert_eq!((failure.index, failure.id.as_str()), (20, "episode_1"));
        assert!(
            failure.reason.contains("episode_000001.parquet"),
            "{}",
            failure.reason
        );
        assert!(check_path(&dir, Some(&dir)).is_err());
    }

    /// `data check` takes a dataset as `--data` spells it: `lerobot:DIR`, with options.
    #[test]
    fn a_lerobot_dataset_is_checked_as_data_spells_it() {
        let dir = concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/../llarva-lerobot/tests/fixtures/lerobot-0.4.4/image"
        );
        // 3 episodes of 20 frames; with n = 3 the last 2 frames of each have no 3 actions.
        for (arg, records) in [
            (dir.to_string(), 60),
            (format!("lerobot:{dir}"), 60),
            (format!("lerobot:{dir}#history=2,steps=3"), 54),
        ] {
            let report = check_path(Path::new(&arg), None).unwrap();
            assert_eq!((report.ok, report.failed), (records, 0), "{arg}");
        }
        let camera = format!("lerobot:{dir}#camera=observation.images.wrist");
        let refused = check_path(Path::new(&camera), None).unwrap_err();
        assert!(
            refused.to_string().contains("observation.images.wrist"),
            "{refused}"
        );
        let unknown = format!("lerobot:{dir}#frames=3");
        let refused = check_path(Path::new(&unknown), None).unwrap_err();
        assert!(refused.to_string().contains("frames"), "{refused}");
    }
}
