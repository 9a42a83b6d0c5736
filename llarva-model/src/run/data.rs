//! Reading what a training run learns from: the records of LLaVA datasets (as `llarva demos`
//! writes them) and the grounding questions of `grounding.json` files, with each record's
//! episode for the validation split.
//!
//! Only the paths and texts are read here; images are decoded batch by batch when their
//! step comes ([`crate::read_rgb`]), so a data set of any size trains in constant memory.
//! Items may also carry their image in memory ([`ImageSource::Encoded`],
//! [`ImageSource::Decoded`]): what a caller that reads another format (a LeRobot dataset, in
//! llarva-bridge) supplies through [`read_items_with`].

use std::fmt;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use image::RgbImage;

use llarva_prompt::{read_dataset, Instruction, Point, Response};
use serde::{Deserialize, Serialize};

use crate::error::{ModelError, Result};

/// Where a training item's camera image comes from; it is decoded when its batch comes.
///
/// ```
/// use std::sync::Arc;
/// use llarva_model::run::ImageSource;
///
/// let mut png = Vec::new();
/// image::RgbImage::from_pixel(4, 3, image::Rgb([9, 8, 7]))
///     .write_to(&mut std::io::Cursor::new(&mut png), image::ImageFormat::Png)?;
/// let source = ImageSource::Encoded { bytes: Arc::from(png), name: "episode 0 frame 0".into() };
/// assert_eq!(source.read_rgb()?.get_pixel(3, 2).0, [9, 8, 7]);
/// assert_eq!((source.to_string(), source.path()), ("episode 0 frame 0".to_string(), None));
/// let file = ImageSource::from(std::path::PathBuf::from("d/episodes/0/front_rgb/0.png"));
/// assert!(file.path().is_some());
/// # Ok::<(), Box<dyn std::error::Error>>(())
/// ```
#[derive(Debug, Clone, PartialEq)]
pub enum ImageSource {
    /// A PNG or JPEG file, read with the file checks of [`crate::read_rgb`].
    File(PathBuf),
    /// An encoded PNG or JPEG held in memory (a frame of a LeRobot dataset), shared by the
    /// clones of the item.
    Encoded {
        /// The file's bytes.
        bytes: Arc<[u8]>,
        /// Where the frame is from, for error messages.
        name: String,
    },
    /// Pixels already decoded.
    Decoded {
        /// The image.
        image: Arc<RgbImage>,
        /// Where the frame is from, for error messages.
        name: String,
    },
}

impl ImageSource {
    /// The image as 8-bit RGB (an encoded one refused over [`llarva_nn::MAX_IMAGE_SIDE_PX`]
    /// a side, before its pixels are decoded).
    ///
    /// # Errors
    /// As [`crate::read_rgb`] for a file; [`ModelError::Data`] naming the frame for bytes that
    /// do not decode.
    pub fn read_rgb(&self) -> Result<RgbImage> {
        let (bytes, name) = match self {
            ImageSource::File(path) => return Ok(llarva_nn::read_rgb(path)?),
            ImageSource::Decoded { image, .. } => return Ok(RgbImage::clone(image)),
            ImageSource::Encoded { bytes, name } => (bytes, name),
        };
        let fault = |e: image::ImageError| ModelError::Data(format!("{name}: {e}"));
        let mut reader = image::ImageReader::new(std::io::Cursor::new(&bytes[..]))
            .with_guessed_format()
            .map_err(|e| fault(e.into()))?;
        let mut limits = image::Limits::default();
        limits.max_image_width = Some(llarva_nn::MAX_IMAGE_SIDE_PX);
        limits.max_image_height = Some(llarva_nn::MAX_IMAGE_SIDE_PX);
        reader.limits(limits);
        Ok(reader.decode().map_err(fault)?.to_rgb8())
    }

    /// The file, for an image read from one.
    pub fn path(&self) -> Option<&Path> {
        match self {
            ImageSource::File(path) => Some(path),
            _ => None,
        }
    }
}

impl From<PathBuf> for ImageSource {
    fn from(path: PathBuf) -> Self {
        ImageSource::File(path)
    }
}

/// The file's path, or the in-memory frame's name.
impl fmt::Display for ImageSource {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            ImageSource::File(path) => write!(f, "{}", path.display()),
            ImageSource::Encoded { name, .. } | ImageSource::Decoded { name, .. } => {
                f.write_str(name)
            }
        }
    }
}

/// The digest of a run's records ([`llarva_nn::ContentDigest`]) that its checkpoints record, so
/// that a resume on other records of the same counts is refused: each record's instruction
/// and answer texts and its image's name, each grounding question's object, point and image.
/// An image file is named by its last four path components (`<task>/<seed>/<camera>/<frame>`
/// in the layout `llarva demos` writes), and an image held in memory (a LeRobot dataset's
/// frame) by its bytes, so that the same data given through another path, from another
/// working directory or as `lerobot:DIR` rather than `DIR`, digests the same.
pub fn content_digest(
    train: &[TrainingItem],
    val: &[TrainingItem],
    grounding: &[GroundingItem],
) -> String {
    let name = |path: &Path| {
        let parts: Vec<_> = path.components().map(|c| c.as_os_str()).collect();
        let tail = &parts[parts.len().saturating_sub(4)..];
        tail.iter()
            .map(|p| p.to_string_lossy())
            .collect::<Vec<_>>()
            .join("/")
    };
    let mut digest = llarva_nn::ContentDigest::default();
    for item in train.iter().chain(val) {
        digest.add(item.instruction.to_string().as_bytes());
        digest.add(item.response.to_string().as_bytes());
        match &item.image {
            ImageSource::File(path) => digest.add(name(path).as_bytes()),
            ImageSource::Encoded { bytes, .. } => digest.add(bytes),
            ImageSource::Decoded { image, .. } => digest.add(image.as_raw()),
        }
    }
    for item in grounding {
        digest.add(item.object.as_bytes());
        digest.add(format!("{} {}", item.at.x, item.at.y).as_bytes());
        digest.add(name(&item.image).as_bytes());
    }
    digest.finish()
}

/// One training record, its image decoded when its batch comes.
#[derive(Debug, Clone)]
pub struct TrainingItem {
    /// The camera image.
    pub image: ImageSource,
    /// The record's episode ([`episode_key`]), for the validation split.
    pub episode: String,
    /// The question.
    pub instruction: Instruction,
    /// The answer to learn.
    pub response: Response,
}

/// One named object seen in one frame of a `grounding.json`: the example of a grounding
/// question ("where is the purple sphere in the image?").
#[derive(Debug, Clone)]
pub struct GroundingItem {
    /// The frame.
    pub image: PathBuf,
    /// The frame's episode, for the validation split ([`episode_key`]).
    pub episode: String,
    /// The object's name.
    pub object: String,
    /// Where it is seen, floored to whole pixels (labels are centres of visible pixels).
    pub at: Point,
    /// Where it is, world frame, metres ([`SeenObject::position`]), when the file says.
    pub position: Option<[f64; 3]>,
}

/// The key that groups a dataset's records by episode for the validation split: records of one
/// episode share their image's grandparent folder (`episodes/<task>/<seed>/front_rgb/<frame>.png`).
///
/// ```
/// use std::path::Path;
/// let a = llarva_model::run::episode_key(Path::new("d/records.json"), "reach/0/front_rgb/0.png");
/// let b = llarva_model::run::episode_key(Path::new("d/records.json"), "reach/0/front_rgb/9.png");
/// assert_eq!(a, b);
/// ```
pub fn episode_key(dataset: &Path, image: &str) -> String {
    Path::new(image)
        .parent()
        .and_then(Path::parent)
        .map(|p| format!("{}:{}", dataset.display(), p.display()))
        .unwrap_or_else(|| format!("{}:{image}", dataset.display()))
}

/// The folder of the episode a frame belongs to (`.../<task>/<seed>` above `front_rgb/`).
pub(crate) fn episode_dir(image: &Path) -> Option<&Path> {
    image.parent()?.parent()
}

/// Reads every dataset (images relative to each file's folder and confined to it:
/// [`llarva_prompt::resolve_image`]); records without an answer are skipped.
///
/// # Errors
/// [`ModelError::Dataset`] naming the file and the first bad record or missing image;
/// [`ModelError::Context`] for a file that cannot be read; [`ModelError::Data`] when no
/// record has an answer.
pub fn read_items(paths: &[PathBuf]) -> Result<Vec<TrainingItem>> {
    read_items_with(paths, &|_| None)
}

/// Reads the items of one `--data` argument that is not a records file (a LeRobot dataset
/// folder, say): `None` when it is one, which [`read_items`] then reads.
pub type DataReader<'a> = &'a dyn Fn(&Path) -> Option<Result<Vec<TrainingItem>>>;

/// [`read_items`], each argument first offered to `other`: the items it gives for the
/// arguments it claims, the records of the others, in the order given.
///
/// ```
/// use std::path::{Path, PathBuf};
/// use llarva_model::run::{read_items_with, ImageSource, TrainingItem};
/// use llarva_prompt::{Instruction, Response};
///
/// let mine = |arg: &Path| {
///     arg.to_string_lossy().starts_with("mine:").then(|| Ok(vec![TrainingItem {
///         image: ImageSource::File("frame.png".into()),
///         episode: "mine:0".into(),
///         instruction: Instruction::example(),
///         response: Response::example(),
///     }]))
/// };
/// let items = read_items_with(&[PathBuf::from("mine:x")], &mine)?;
/// assert_eq!(items.len(), 1);
/// # Ok::<(), llarva_model::ModelError>(())
/// ```
///
/// # Errors
/// As [`read_items`], and what `other` returns.
pub fn read_items_with(paths: &[PathBuf], other: DataReader) -> Result<Vec<TrainingItem>> {
    let mut items = Vec::new();
    for path in paths {
        if let Some(claimed) = other(path) {
            items.extend(claimed?);
            continue;
        }
        let records = read_dataset(path).map_err(|e| {
            ModelError::from(e).context(format!("cannot read the dataset {}", path.display()))
        })?;
        let root = path.parent().unwrap_or(Path::new("."));
        let fault = |message: String| ModelError::Dataset {
            path: path.clone(),
            message,
        };
        let mut failures = 0usize;
        let mut first_failure = None;
        for record in records {
            match record {
                Ok(sample) => {
                    let Some(response) = sample.response else {
                        continue;
                    };
                    let Some(relative) = sample.image else {
                        return Err(fault(format!(
                            "record {} has no image; training needs one per record",
                            sample.id
                        )));
                    };
                    let image = llarva_prompt::resolve_image(root, &relative)
                        .map_err(|e| fault(format!("record {}: {e}", sample.id)))?;
                    items.push(TrainingItem {
                        episode: episode_key(path, &relative),
                        image: ImageSource::File(image),
                        instruction: sample.instruction,
                        response,
                    });
                }
                Err(err) => {
                    failures += 1;
                    first_failure.get_or_insert(err);
                }
            }
        }
        if let Some(err) = first_failure {
            return Err(fault(format!(
                "{failures} record(s) do not parse, the first: {err} (run `llarva data check {}`)",
                path.display()
            )));
        }
    }
    if items.is_empty() {
        return Err(ModelError::Data(
            "the datasets hold no record with an answer to train on".into(),
        ));
    }
    Ok(items)
}

/// One frame's entry in a demos folder's `grounding.json` (a JSON array of them): the image
/// (relative to the file, as in the records) and where each named object is seen in it.
/// `llarva demos` writes it ([`write_grounding`]); [`read_grounding_items`] reads it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct GroundingFrame {
    /// The frame, relative to the folder of `grounding.json`.
    pub image: String,
    /// The named objects the frame shows.
    pub objects: Vec<SeenObject>,
}

/// A named object of a frame: where the centre of its visible pixels is, and how many.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SeenObject {
    /// The object's name in the scene ("purple sphere").
    pub name: String,
    /// Column of the centre of its visible pixels.
    pub x: f64,
    /// Row of the centre of its visible pixels.
    pub y: f64,
    /// How many pixels show it.
    pub pixels: u32,
    /// Where its origin is (a sphere's centre), world frame, metres (absent in files written
    /// before it was recorded): with
    /// [`LlarvaConfig::fed_value_weight`](crate::LlarvaConfig::fed_value_weight), a target of
    /// the fed-value head at the object's token.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub position: Option<[f64; 3]>,
}

/// Writes `frames` as `grounding.json` to `path`, atomically (a reader never sees half a file).
///
/// # Errors
/// [`ModelError::Nn`] naming the file.
pub fn write_grounding(path: &Path, frames: &[GroundingFrame]) -> Result<()> {
    let bytes = serde_json::to_vec(frames).map_err(|source| ModelError::Json {
        path: path.to_path_buf(),
        source,
    })?;
    Ok(llarva_nn::write_atomic(path, &bytes)?)
}

/// The largest `grounding.json` [`read_grounding_items`] reads, bytes (`llarva demos` writes
/// about 3 KB a frame).
pub const MAX_GROUNDING_BYTES: u64 = 8 << 30;

/// The objects of `grounding.json` files (as `llarva demos` writes them) seen by at least
/// `min_pixels` pixels, one item each; an object whose name the frame gives another object
/// too is left out, as the question names no one of them.
///
/// # Errors
/// A file that does not read or parse, or a frame that does not exist, named; no object at
/// all ([`ModelError::Data`]).
pub fn read_grounding_items(paths: &[PathBuf], min_pixels: u32) -> Result<Vec<GroundingItem>> {
    let mut items = Vec::new();
    for path in paths {
        let root = path.parent().unwrap_or(Path::new("."));
        // A regular file only (a FIFO would block), of at most MAX_GROUNDING_BYTES.
        let text = llarva_nn::read_text_capped(path, MAX_GROUNDING_BYTES)?;
        let frames: Vec<GroundingFrame> =
            serde_json::from_str(&text).map_err(|e| ModelError::Dataset {
                path: path.clone(),
                message: format!("not a grounding.json of `llarva demos` ({e})"),
            })?;
        for frame in frames {
            let image = llarva_prompt::resolve_image(root, &frame.image).map_err(|e| {
                ModelError::Dataset {
                    path: path.clone(),
                    message: e.to_string(),
                }
            })?;
            let episode = episode_key(path, &frame.image);
            // A name the frame gives more than one object (three "button base"s, the two
            // "magenta block"s to stack) has no one answer: asked, it would teach the pointer
            // that either will do.
            let shared = |name: &str| frame.objects.iter().filter(|o| o.name == name).count() > 1;
            for object in frame
                .objects
                .iter()
                .filter(|o| o.pixels >= min_pixels && !shared(&o.name))
            {
                items.push(GroundingItem {
                    image: image.clone(),
                    episode: episode.clone(),
                    object: object.name.clone(),
                    at: Point {
                        x: object.x.floor() as i32,
                        y: object.y.floor() as i32,
                    },
                    position: object.position,
                });
            }
        }
    }
    if items.is_empty() {
        return Err(ModelError::Data(format!(
            "the grounding files name no object seen by {min_pixels} pixels or more"
        )));
    }
    Ok(items)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bytes_that_do_not_decode_are_an_error_naming_the_frame() {
        let source = ImageSource::Encoded {
            bytes: Arc::from(&b"\x89PNG\r\n\x1a\n not the rest"[..]),
            name: "DIR episode 2 frame 7 (observation.images.front)".into(),
        };
        let err = source.read_rgb().err().map(|e| e.to_string());
        assert!(
            err.as_deref()
                .is_some_and(|m| m.contains("episode 2 frame 7")),
            "{err:?}"
        );
        let pixels = Arc::new(RgbImage::from_pixel(2, 2, image::Rgb([1, 2, 3])));
        let decoded = ImageSource::Decoded {
            image: pixels.clone(),
            name: "memory".into(),
        };
        assert_eq!(decoded.read_rgb().ok().as_ref(), Some(&*pixels));
        assert_eq!(decoded.to_string(), "memory");
    }

    /// The same frames through another path digest the same; other frames do not.
    #[test]
    fn frames_in_memory_are_digested_by_their_bytes_not_their_names() {
        let item = |bytes: &[u8], name: &str| TrainingItem {
            image: ImageSource::Encoded {
                bytes: Arc::from(bytes),
                name: name.into(),
            },
            episode: "e0".into(),
            instruction: llarva_prompt::Instruction {
                robot: "Franka".into(),
                control: llarva_prompt::ControlPhrase::JointVelocity,
                task: "open the top drawer".into(),
                history: vec![vec![0.0; 2]],
                horizon: Some(1),
                ask_trace: false,
            },
            response: llarva_prompt::Response {
                trace: None,
                actions: vec![vec![0.5]],
            },
        };
        let digest = |i: TrainingItem| content_digest(&[i], &[], &[]);
        let here = digest(item(b"frame", "data/ds episode 0 frame 0 (front)"));
        let there = digest(item(b"frame", "/abs/data/ds episode 0 frame 0 (front)"));
        let other = digest(item(b"other frame", "data/ds episode 0 frame 0 (front)"));
        assert_eq!(here, there);
        assert_ne!(here, other);
    }

    #[test]
    fn grounding_files_give_one_item_per_object_seen_enough_and_named_once() {
        let dir = tempfile::tempdir().unwrap_or_else(|e| panic!("{e}"));
        let frame = dir.path().join("reach/0/front_rgb/0.png");
        std::fs::create_dir_all(frame.parent().unwrap_or(dir.path()))
            .unwrap_or_else(|e| panic!("{e}"));
        image::RgbImage::new(4, 4)
            .save(&frame)
            .unwrap_or_else(|e| panic!("{e}"));
        let file = dir.path().join("grounding.json");
        let text = r#"[{"image": "reach/0/front_rgb/0.png", "objects": [
            {"name": "red sphere", "x": 2.7, "y": 1.2, "pixels": 9, "position": [0.5, 0.1, 1.0]},
            {"name": "tiny cube", "x": 0.5, "y": 0.5, "pixels": 1},
            {"name": "button base", "x": 1.5, "y": 3.5, "pixels": 9},
            {"name": "button base", "x": 3.5, "y": 3.5, "pixels": 9}]}]"#;
        std::fs::write(&file, text).unwrap_or_else(|e| panic!("{e}"));
        let items =
            read_grounding_items(std::slice::from_ref(&file), 4).unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(items.len(), 1);
        assert_eq!(
            (items[0].object.as_str(), items[0].at),
            ("red sphere", Point { x: 2, y: 1 })
        );
        assert_eq!(items[0].position, Some([0.5, 0.1, 1.0]));
        let none = read_grounding_items(&[file], 100)
            .err()
            .map(|e| e.to_string());
        assert!(none.is_some_and(|m| m.contains("100 pixels")));
    }
}
