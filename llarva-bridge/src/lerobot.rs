//! LeRobot datasets as training data: `llarva pretrain --data lerobot:DIR` and `llarva
//! fine-tune --data lerobot:DIR` train on a LeRobot dataset folder (image or video mode) without an
//! import first.
//!
//! A `--data` argument is a LeRobot dataset when it starts with `lerobot:`, or when it is a
//! folder holding `meta/info.json`. After a `#`, comma-separated `key=value` options choose
//! what `llarva data import lerobot` takes as flags: `camera`, `robot`, `control`,
//! `history` and `steps` (`lerobot:DIR#camera=observation.images.wrist,robot=Franka`); the
//! defaults are the import's (the first camera, `robot_type`, absolute joint positions,
//! h = 5, n = 1).
//!
//! The frames map to records exactly as the import maps them
//! ([`llarva_lerobot::import::for_each_episode`]), and each record is read back from its
//! text, so a run on `lerobot:DIR` trains on the very records of `data import` then
//! `--data RECORDS/annotations.json`. The images stay encoded in memory
//! ([`ImageSource::Encoded`], the dataset's own PNG bytes: the encoded size of the camera's
//! frames) and are decoded batch by batch.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use llarva_lerobot::import::{for_each_episode, ImportOptions};
use llarva_lerobot::{is_lerobot_dataset, Dataset, LeRobotError};
use llarva_model::run::{episode_key, ImageSource, TrainingItem};
use llarva_model::ModelError;

/// The prefix that marks a `--data` argument as a LeRobot dataset folder.
pub const PREFIX: &str = "lerobot:";

/// A LeRobot dataset named as training data, and how its frames map to records.
#[derive(Debug, Clone, PartialEq)]
pub struct LeRobotData {
    /// The dataset folder.
    pub dir: PathBuf,
    /// The camera, robot, control mode, h and n (`data import`'s flags).
    pub options: ImportOptions,
}

impl LeRobotData {
    /// The LeRobot dataset `arg` names (`lerobot:DIR[#options]`, or `DIR[#options]` for a
    /// folder with `meta/info.json`); `None` when it names none (a records file).
    ///
    /// ```
    /// use std::path::Path;
    /// use llarva_bridge::lerobot::LeRobotData;
    ///
    /// let data = LeRobotData::parse(Path::new("lerobot:ds#camera=observation.images.wrist,steps=4"))
    ///     .expect("a LeRobot argument")?;
    /// assert_eq!(data.dir, Path::new("ds"));
    /// assert_eq!(data.options.camera.as_deref(), Some("observation.images.wrist"));
    /// assert_eq!((data.options.history, data.options.steps), (5, 4));
    /// assert!(LeRobotData::parse(Path::new("demos/annotations.json")).is_none());
    /// assert!(LeRobotData::parse(Path::new("lerobot:ds#frames=3")).expect("LeRobot").is_err());
    /// # Ok::<(), String>(())
    /// ```
    ///
    /// # Errors
    /// An option that is not one of `camera`, `robot`, `control`, `history`, `steps`, or an h
    /// or n that is not a whole number of at least 1, as text naming it.
    pub fn parse(arg: &Path) -> Option<Result<LeRobotData, String>> {
        let text = arg.to_str()?;
        let (explicit, rest) = match text.strip_prefix(PREFIX) {
            Some(rest) => (true, rest),
            None => (false, text),
        };
        if !explicit && is_lerobot_dataset(rest) {
            return Some(Ok(LeRobotData::plain(rest)));
        }
        let (dir, options) = match rest.rsplit_once('#') {
            Some((dir, options)) if options.contains('=') => (dir, Some(options)),
            _ => (rest, None),
        };
        if !explicit && !is_lerobot_dataset(dir) {
            return None;
        }
        let mut data = LeRobotData::plain(dir);
        Some(match options {
            None => Ok(data),
            Some(options) => data.set_options(options).map(|()| data),
        })
    }

    fn plain(dir: &str) -> LeRobotData {
        LeRobotData {
            dir: PathBuf::from(dir),
            options: ImportOptions::default(),
        }
    }

    fn set_options(&mut self, options: &str) -> Result<(), String> {
        for pair in options.split(',').filter(|p| !p.trim().is_empty()) {
            let (key, value) = pair.split_once('=').unwrap_or((pair, ""));
            let (key, value) = (key.trim(), value.trim().to_string());
            let count = |name: &str| match value.parse::<usize>() {
                Ok(n) if n >= 1 => Ok(n),
                _ => Err(format!(
                    "{name}={value} must be a whole number of at least 1"
                )),
            };
            match key {
                "camera" => self.options.camera = Some(value),
                "robot" => self.options.robot = Some(value),
                "control" => self.options.control = Some(value),
                "history" => self.options.history = count(key)?,
                "steps" => self.options.steps = count(key)?,
                _ => {
                    return Err(format!(
                    "unknown option {key:?} after `#`: a LeRobot dataset takes camera, robot, control, history and steps (lerobot:DIR#camera=KEY,steps=1)"
                ))
                }
            }
        }
        Ok(())
    }

    /// The dataset's frames as training items, grouped by episode under the name `name`
    /// (the `--data` argument, which the validation split and the checkpoints record): one
    /// item per record that `llarva data import lerobot` would write with these options, in
    /// the same order, its image the frame's encoded bytes.
    ///
    /// ```
    /// use std::path::Path;
    /// use llarva_bridge::lerobot::LeRobotData;
    ///
    /// let dir = concat!(env!("CARGO_MANIFEST_DIR"), "/../llarva-lerobot/tests/fixtures/lerobot-0.4.4/image");
    /// let arg = format!("lerobot:{dir}");
    /// let data = LeRobotData::parse(Path::new(&arg)).expect("LeRobot")?;
    /// let items = data.items(Path::new(&arg))?;
    /// assert_eq!(items.len(), 60);
    /// assert_eq!(items[0].instruction.task, "open the top drawer");
    /// assert_eq!(items[0].image.read_rgb()?.dimensions(), (128, 128));
    /// # Ok::<(), Box<dyn std::error::Error>>(())
    /// ```
    ///
    /// # Errors
    /// What [`Dataset::open`], [`ImportOptions::resolve`] and
    /// [`llarva_lerobot::import::for_each_episode`] refuse, each naming the file and the
    /// episode; [`LeRobotError::Invalid`] when no frame makes a record (every episode shorter
    /// than n).
    pub fn items(&self, name: &Path) -> Result<Vec<TrainingItem>, LeRobotError> {
        let dataset = Dataset::open(&self.dir)?;
        let (camera, options) = self.options.resolve(&dataset)?;
        let mut items = Vec::new();
        for_each_episode(&dataset, &camera, &options, |episode, frames, records| {
            for (t, record) in records.iter().enumerate() {
                let fault = |message: String| LeRobotError::Invalid {
                    path: dataset.root().to_path_buf(),
                    episode: Some(episode.index),
                    message,
                };
                let sample = record
                    .to_sample()
                    .map_err(|e| fault(format!("frame {t}: {e}")))?;
                let (Some(response), Some(image), Some(encoded)) =
                    (sample.response, &record.image, &frames[t].image)
                else {
                    return Err(fault(format!("frame {t} has no answer or no image")));
                };
                items.push(TrainingItem {
                    image: ImageSource::Encoded {
                        bytes: Arc::from(encoded.bytes.as_slice()),
                        name: format!(
                            "{} episode {} frame {t} ({camera})",
                            self.dir.display(),
                            episode.index
                        ),
                    },
                    episode: episode_key(name, image),
                    instruction: sample.instruction,
                    response,
                });
            }
            Ok(())
        })?;
        if items.is_empty() {
            return Err(LeRobotError::Invalid {
                path: dataset.root().to_path_buf(),
                episode: None,
                message: format!(
                    "no episode has a frame with {} actions from it on to make a record of (steps={})",
                    options.steps, options.steps
                ),
            });
        }
        Ok(items)
    }
}

/// The training items of `arg` when it names a LeRobot dataset ([`LeRobotData::parse`]),
/// `None` for a records file: the reader that `llarva pretrain` and `fine-tune` give
/// [`llarva_model::run::LlarvaTraining::run_with`].
///
/// ```
/// use std::path::Path;
/// let dir = concat!(env!("CARGO_MANIFEST_DIR"), "/../llarva-lerobot/tests/fixtures/lerobot-0.3.3/image");
/// let items = llarva_bridge::lerobot::read(Path::new(&format!("{dir}#steps=2"))).expect("LeRobot")?;
/// assert_eq!(items.len(), 57); // 3 episodes of 20 frames, the last of each with 1 action left
/// assert!(llarva_bridge::lerobot::read(Path::new("records.json")).is_none());
/// # Ok::<(), llarva_model::ModelError>(())
/// ```
///
/// # Errors
/// [`ModelError::Dataset`] naming `arg`, with the option or the reader's error (which names
/// the file and the episode).
pub fn read(arg: &Path) -> Option<llarva_model::Result<Vec<TrainingItem>>> {
    let fault = |message: String| ModelError::Dataset {
        path: arg.to_path_buf(),
        message,
    };
    Some(match LeRobotData::parse(arg)? {
        Ok(data) => data.items(arg).map_err(|e| fault(e.to_string())),
        Err(message) => Err(fault(message)),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn parse(arg: &str) -> Option<Result<LeRobotData, String>> {
        LeRobotData::parse(Path::new(arg))
    }

    #[test]
    fn arguments_read_as_lerobot_datasets_or_not() {
        // Without the prefix only a folder with meta/info.json is one.
        assert!(parse("no/such/folder").is_none());
        assert!(parse("no/such/folder#steps=2").is_none());
        // A `#` without `=` after it is part of the folder's name.
        let data = parse("lerobot:a#b").and_then(Result::ok);
        assert_eq!(data.map(|d| d.dir), Some(PathBuf::from("a#b")));
        // The last `#` followed by options starts them; spaces around them are trimmed.
        let data = parse("lerobot:a#b=c#control=joint velocity, robot = Sawyer ,history=3,")
            .and_then(Result::ok);
        let data = data.unwrap_or_else(|| LeRobotData::plain("none"));
        assert_eq!(data.dir, PathBuf::from("a#b=c"));
        assert_eq!(data.options.control.as_deref(), Some("joint velocity"));
        assert_eq!(data.options.robot.as_deref(), Some("Sawyer"));
        assert_eq!((data.options.history, data.options.steps), (3, 1));
        for (arg, needle) in [
            (
                "lerobot:a#history=two",
                "history=two must be a whole number",
            ),
            ("lerobot:a#steps=-1", "steps=-1 must be a whole number"),
            ("lerobot:a#fps=10", "unknown option \"fps\""),
        ] {
            let err = parse(arg).and_then(Result::err).unwrap_or_default();
            assert!(err.contains(needle), "{arg}: {err}");
        }
    }
}
