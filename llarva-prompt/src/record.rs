//! Dataset records: LLaVA conversation JSON, as the LLARVA release writes it.
//!
//! ```json
//! {"id": "0", "image": "episode0/front_rgb/95.png",
//!  "conversations": [{"from": "human", "value": "<image>\nYou are a Franka robot ..."},
//!                    {"from": "gpt", "value": "The next action step: [...]"}]}
//! ```
//!
//! A file holds a JSON array of records or one record per line (JSON Lines). Image paths are
//! relative to an image root that the caller knows. An array may also hold bare instruction
//! strings (the release's evaluation questions), which load as samples without an answer.
//!
//! Reading never lets a bad record stop the others: [`parse_dataset`] gives one result per
//! record, each error naming the record's index and id. Writing is atomic: a file is written
//! beside its destination and renamed over it, so a crash never leaves half a dataset.

use std::fmt;

use serde::{Deserialize, Serialize};

use crate::error::{PromptError, Result};
use crate::format::Format;
use crate::instruction::Instruction;
use crate::response::Response;

/// A record's `id`: the release writes numbers in some files and strings in others.
///
/// ```
/// use llarva_prompt::RecordId;
/// assert_eq!(RecordId::Number(7).to_string(), "7");
/// assert_eq!(RecordId::from("ep0_12").to_string(), "ep0_12");
/// ```
#[derive(Debug, Clone, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(untagged)]
pub enum RecordId {
    /// A numeric id.
    Number(i64),
    /// A text id.
    Text(String),
}

impl fmt::Display for RecordId {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            RecordId::Number(n) => write!(f, "{n}"),
            RecordId::Text(s) => f.write_str(s),
        }
    }
}

impl From<&str> for RecordId {
    fn from(text: &str) -> Self {
        RecordId::Text(text.to_string())
    }
}

impl From<i64> for RecordId {
    fn from(n: i64) -> Self {
        RecordId::Number(n)
    }
}

/// One turn of a conversation.
///
/// ```
/// use llarva_prompt::Turn;
/// let turn = Turn { from: "gpt".into(), value: "The next action step: [1.0]".into() };
/// assert!(turn.is_assistant());
/// ```
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct Turn {
    /// Who speaks: `human` (or `user`) for the instruction, `gpt` (or `assistant`) for the
    /// answer.
    pub from: String,
    /// What is said. The human turn starts with `<image>\n`.
    pub value: String,
}

impl Turn {
    /// Whether the speaker is the user (`human` or `user`).
    pub fn is_human(&self) -> bool {
        matches!(self.from.as_str(), "human" | "user")
    }

    /// Whether the speaker is the model (`gpt` or `assistant`).
    pub fn is_assistant(&self) -> bool {
        matches!(self.from.as_str(), "gpt" | "assistant")
    }
}

/// A LLaVA conversation record.
///
/// ```
/// use llarva_prompt::{Format, Instruction, Record, Response};
/// let record = Record::new(3.into(), Some("ep0/0.png".into()), &Instruction::example(),
///                          &Response::example(), &Format::default());
/// assert!(record.conversations[0].value.starts_with("<image>\nYou are a Franka robot"));
/// let sample = record.to_sample().unwrap();
/// assert_eq!(sample.instruction, Instruction::example());
/// ```
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Record {
    /// The record's id.
    pub id: RecordId,
    /// The image path, relative to the dataset's image root.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub image: Option<String>,
    /// The instruction (human) turn, then the answer (gpt) turn.
    pub conversations: Vec<Turn>,
}

/// A parsed training or evaluation example.
///
/// ```
/// use llarva_prompt::{Instruction, Response, Sample};
/// let sample = Sample { id: 0.into(), image: None, instruction: Instruction::example(),
///                       response: Some(Response::example()) };
/// assert!(sample.response.is_some());
/// ```
#[derive(Debug, Clone, PartialEq)]
pub struct Sample {
    /// The record's id.
    pub id: RecordId,
    /// The image path, relative to the dataset's image root.
    pub image: Option<String>,
    /// The parsed instruction.
    pub instruction: Instruction,
    /// The parsed answer; `None` for a question without one (an evaluation prompt).
    pub response: Option<Response>,
}

impl Record {
    /// A record with `<image>\n` and the instruction as the human turn and the answer as the
    /// gpt turn, both written in `format`.
    pub fn new(
        id: RecordId,
        image: Option<String>,
        instruction: &Instruction,
        response: &Response,
        format: &Format,
    ) -> Record {
        Record {
            id,
            image,
            conversations: vec![
                Turn {
                    from: "human".into(),
                    value: format!("<image>\n{}", instruction.to_text(format)),
                },
                Turn {
                    from: "gpt".into(),
                    value: response.to_text(format),
                },
            ],
        }
    }

    /// Parses and checks the record's turns: the instruction, the answer, and the answer
    /// against the instruction ([`Response::check`] without an image size).
    ///
    /// # Errors
    /// [`PromptError::MalformedRecord`] when the turns are not a human turn optionally followed
    /// by a gpt turn, else the first parse or check error.
    pub fn to_sample(&self) -> Result<Sample> {
        let (human, gpt) = match self.conversations.as_slice() {
            [human] if human.is_human() => (human, None),
            [human, gpt] if human.is_human() && gpt.is_assistant() => (human, Some(gpt)),
            turns => {
                let speakers: Vec<&str> = turns.iter().map(|t| t.from.as_str()).collect();
                return Err(PromptError::MalformedRecord(format!(
                    "expected a human turn followed by a gpt turn, found {speakers:?}"
                )));
            }
        };
        let instruction = Instruction::parse(&human.value)?;
        instruction.check()?;
        let response = match gpt {
            Some(turn) => {
                let response = Response::parse(&turn.value)?;
                response.check(&instruction, None)?;
                Some(response)
            }
            None => None,
        };
        Ok(Sample {
            id: self.id.clone(),
            image: self.image.clone(),
            instruction,
            response,
        })
    }
}

/// How [`write_dataset`] lays records out.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Layout {
    /// One JSON array (what the release writes).
    #[default]
    Array,
    /// One record per line (JSON Lines).
    Lines,
}

#[cfg(feature = "json")]
pub use json::{parse_dataset, read_dataset, write_dataset};

#[cfg(feature = "json")]
mod json {
    use std::io::Write;
    use std::path::{Path, PathBuf};

    use serde::Deserialize;
    use serde_json::value::RawValue;

    use super::{Layout, Record, RecordId, Sample};
    use crate::error::{PromptError, Result};
    use crate::instruction::Instruction;

    /// What an element of a dataset file may be.
    #[derive(Deserialize)]
    #[serde(untagged)]
    enum Element {
        Record(Record),
        Question(String),
    }

    /// Enough of a record to name it in an error.
    #[derive(Deserialize)]
    struct IdOnly {
        id: Option<RecordId>,
    }

    /// Parses a dataset held in memory: a JSON array or JSON Lines (detected from the first
    /// character that is not white space).
    ///
    /// Returns one result per record, in file order; each error is a
    /// [`PromptError::Record`] naming the record's index, id and byte offset in `text`.
    ///
    /// ```
    /// use llarva_prompt::parse_dataset;
    /// let text = r#"[{"id": 0, "image": "a.png", "conversations": [
    ///     {"from": "human", "value": "<image>\nYou are a Franka robot using joint velocity control. The task is \"x\", and the previous 1 steps are [[0.0]]. Can you predict the action of the next 1 steps?"},
    ///     {"from": "gpt", "value": "The next action step: [0.5]"}]},
    ///   {"id": 1, "conversations": []}]"#;
    /// let samples = parse_dataset(text).unwrap();
    /// assert!(samples[0].is_ok());
    /// assert!(samples[1].is_err());
    /// ```
    ///
    /// # Errors
    /// [`PromptError::Json`] when an array file is not valid JSON as a whole (JSON Lines files
    /// report bad lines as record errors instead), and when the text is empty (white space or
    /// a byte-order mark only).
    pub fn parse_dataset(text: &str) -> Result<Vec<Result<Sample>>> {
        parse_dataset_at(text, Path::new("<memory>"))
    }

    /// Reads a dataset file; see [`parse_dataset`].
    ///
    /// # Errors
    /// [`PromptError::Io`] when the file cannot be read, [`PromptError::Json`] when an array
    /// file is not valid JSON.
    pub fn read_dataset(path: impl AsRef<Path>) -> Result<Vec<Result<Sample>>> {
        let path = path.as_ref();
        let io = |message: String| PromptError::Io {
            path: path.to_path_buf(),
            message,
        };
        // Only a regular file is opened: a FIFO would block the open, a device never end.
        let metadata =
            std::fs::metadata(path).map_err(|e| io(format!("cannot read the dataset ({e})")))?;
        if !metadata.is_file() {
            return Err(io(
                "not a regular file (a folder, FIFO or device): a dataset is read from a file"
                    .into(),
            ));
        }
        let mut text = String::new();
        std::fs::File::open(path)
            .and_then(|file| {
                // No more than the size the metadata gave, whatever the file does since.
                std::io::Read::read_to_string(
                    &mut std::io::Read::take(file, metadata.len().saturating_add(1)),
                    &mut text,
                )
            })
            .map_err(|e| io(format!("cannot read the dataset ({e})")))?;
        parse_dataset_at(&text, path)
    }

    fn parse_dataset_at(text: &str, path: &Path) -> Result<Vec<Result<Sample>>> {
        let text = text.strip_prefix('\u{feff}').unwrap_or(text);
        if text.trim().is_empty() {
            // An empty file is a mistake (a failed download, a truncated copy), not a data
            // set of no records: say so rather than report "0 ok".
            return Err(PromptError::Json {
                path: path.to_path_buf(),
                message: "the file is empty: no records, not even `[]`".into(),
            });
        }
        if text.trim_start().starts_with('[') {
            let elements: Vec<&RawValue> =
                serde_json::from_str(text).map_err(|e| PromptError::Json {
                    path: path.to_path_buf(),
                    message: e.to_string(),
                })?;
            Ok(elements
                .iter()
                .enumerate()
                .map(|(index, raw)| {
                    let offset = raw.get().as_ptr() as usize - text.as_ptr() as usize;
                    element(index, raw.get(), offset)
                })
                .collect())
        } else {
            let mut offset = 0;
            let mut samples = Vec::new();
            for line in text.split_inclusive('\n') {
                let start = offset;
                offset += line.len();
                if !line.trim().is_empty() {
                    samples.push(element(samples.len(), line.trim_end(), start));
                }
            }
            Ok(samples)
        }
    }

    /// Parses one element of a dataset file.
    fn element(index: usize, json: &str, file_offset: usize) -> Result<Sample> {
        let wrap = |id: String, source: PromptError| PromptError::Record {
            index,
            id,
            file_offset: Some(file_offset),
            source: Box::new(source),
        };
        match serde_json::from_str::<Element>(json) {
            Ok(Element::Record(record)) => record
                .to_sample()
                .map_err(|e| wrap(record.id.to_string(), e)),
            Ok(Element::Question(question)) => {
                let parsed = Instruction::parse(&question)
                    .and_then(|instruction| instruction.check().map(|()| instruction));
                match parsed {
                    Ok(instruction) => Ok(Sample {
                        id: RecordId::Number(index as i64),
                        image: None,
                        instruction,
                        response: None,
                    }),
                    Err(e) => Err(wrap(index.to_string(), e)),
                }
            }
            Err(e) => {
                let id = serde_json::from_str::<IdOnly>(json)
                    .ok()
                    .and_then(|r| r.id.map(|id| id.to_string()))
                    .or_else(|| sniff_id(json))
                    .unwrap_or_else(|| "?".to_string());
                let message = if serde_json::from_str::<&RawValue>(json).is_ok() {
                    "not a LLaVA conversation record (id, image, conversations of from/value) \
                     nor an instruction string"
                        .to_string()
                } else {
                    format!("not valid JSON: {e}")
                };
                Err(wrap(id, PromptError::MalformedRecord(message)))
            }
        }
    }

    /// The `id` of a record too broken to deserialize, read off its text: `"id": 12` or
    /// `"id": "ep0_3"`.
    fn sniff_id(json: &str) -> Option<String> {
        let after_key = &json[json.find("\"id\"")? + 4..];
        let value = after_key.trim_start().strip_prefix(':')?.trim_start();
        if let Some(text) = value.strip_prefix('"') {
            return Some(text[..text.find('"')?].to_string());
        }
        let digits = value
            .char_indices()
            .take_while(|(i, c)| c.is_ascii_digit() || (*i == 0 && *c == '-'))
            .count();
        (digits > 0).then(|| value[..digits].to_string())
    }

    /// Writes `records` to `path` atomically: into a temporary file beside it, then renamed
    /// over it, so readers see the old file or the whole new one.
    ///
    /// ```
    /// use llarva_prompt::{read_dataset, write_dataset, Format, Instruction, Layout, Record, Response};
    /// let dir = std::env::temp_dir().join(format!("llarva-doc-{}", std::process::id()));
    /// std::fs::create_dir_all(&dir).unwrap();
    /// let path = dir.join("train.jsonl");
    /// let record = Record::new(0.into(), Some("0.png".into()), &Instruction::example(),
    ///                          &Response::example(), &Format::default());
    /// write_dataset(&path, &[record], Layout::Lines).unwrap();
    /// let samples = read_dataset(&path).unwrap();
    /// assert_eq!(samples.len(), 1);
    /// # std::fs::remove_dir_all(&dir).unwrap();
    /// ```
    ///
    /// # Errors
    /// [`PromptError::Io`] naming the file that could not be written.
    pub fn write_dataset(path: impl AsRef<Path>, records: &[Record], layout: Layout) -> Result<()> {
        let path = path.as_ref();
        let io = |p: &Path, e: std::io::Error| PromptError::Io {
            path: p.to_path_buf(),
            message: format!("cannot write the dataset ({e})"),
        };
        let mut bytes = Vec::with_capacity(records.len() * 1024);
        match layout {
            Layout::Array => {
                serde_json::to_writer(&mut bytes, records).map_err(|e| PromptError::Json {
                    path: path.to_path_buf(),
                    message: e.to_string(),
                })?;
                bytes.push(b'\n');
            }
            Layout::Lines => {
                for record in records {
                    serde_json::to_writer(&mut bytes, record).map_err(|e| PromptError::Json {
                        path: path.to_path_buf(),
                        message: e.to_string(),
                    })?;
                    bytes.push(b'\n');
                }
            }
        }
        let temp = temp_path(path);
        let result = (|| {
            let mut file = std::fs::File::create(&temp).map_err(|e| io(&temp, e))?;
            file.write_all(&bytes).map_err(|e| io(&temp, e))?;
            file.sync_all().map_err(|e| io(&temp, e))?;
            std::fs::rename(&temp, path).map_err(|e| io(path, e))
        })();
        if result.is_err() {
            let _ = std::fs::remove_file(&temp);
        }
        result
    }

    /// `dir/.name.tmp-PID`, beside `path` so that the rename stays on one file system.
    fn temp_path(path: &Path) -> PathBuf {
        let name = path
            .file_name()
            .map_or_else(|| "dataset".into(), |n| n.to_string_lossy().into_owned());
        path.with_file_name(format!(".{name}.tmp-{}", std::process::id()))
    }

    #[cfg(test)]
    mod tests {
        use super::*;
        use crate::{Format, Response};

        fn record(id: i64) -> Record {
            Record::new(
                id.into(),
                Some(format!("{id}.png")),
                &Instruction::example(),
                &Response::example(),
                &Format::default(),
            )
        }

        #[test]
        fn empty_text_is_an_error_not_an_empty_dataset() {
            for text in ["", "  \n\t", "\u{feff}", "\u{feff}\n\n"] {
                match parse_dataset(text) {
                    Err(PromptError::Json { message, .. }) => {
                        assert!(message.contains("empty"), "{message}")
                    }
                    other => panic!("{text:?}: {other:?}"),
                }
            }
            // An explicit empty array is a data set of no records.
            assert!(parse_dataset("[]").is_ok_and(|samples| samples.is_empty()));
        }

        #[test]
        fn bad_records_do_not_stop_the_others() {
            let good = serde_json::to_string(&record(0)).unwrap();
            let mut broken = record(1);
            broken.conversations[1].value = "The next action step: [1.0, oops]".into();
            let broken = serde_json::to_string(&broken).unwrap();
            let text = format!("[{good}, {broken}, {{\"id\": \"x\"}}, {good}]");
            let samples = parse_dataset(&text).unwrap();
            assert_eq!(samples.len(), 4);
            assert!(samples[0].is_ok() && samples[3].is_ok());
            match &samples[1] {
                Err(PromptError::Record {
                    index,
                    id,
                    file_offset,
                    source,
                }) => {
                    assert_eq!((*index, id.as_str()), (1, "1"));
                    assert_eq!(*file_offset, Some(good.len() + 3));
                    assert!(matches!(**source, PromptError::Parse { .. }));
                }
                other => panic!("{other:?}"),
            }
            match &samples[2] {
                Err(PromptError::Record { id, source, .. }) => {
                    assert_eq!(id, "x");
                    assert!(matches!(**source, PromptError::MalformedRecord(_)));
                }
                other => panic!("{other:?}"),
            }
        }

        #[test]
        fn json_lines_with_a_broken_line() {
            let good = serde_json::to_string(&record(0)).unwrap();
            let text = format!("{good}\n\n{{\"id\": 5, \"conv\n{good}\n");
            let samples = parse_dataset(&text).unwrap();
            assert_eq!(samples.len(), 3);
            assert!(samples[0].is_ok() && samples[2].is_ok());
            let err = samples[1].as_ref().unwrap_err();
            assert!(err.to_string().contains("not valid JSON"), "{err}");
        }

        #[test]
        fn a_broken_array_is_a_file_error() {
            assert!(matches!(
                parse_dataset("[{\"id\": 0,"),
                Err(PromptError::Json { .. })
            ));
        }

        #[test]
        fn write_then_read_both_layouts() {
            let dir =
                std::env::temp_dir().join(format!("llarva-prompt-test-{}", std::process::id()));
            std::fs::create_dir_all(&dir).unwrap();
            for layout in [Layout::Array, Layout::Lines] {
                let path = dir.join(format!("{layout:?}.json"));
                write_dataset(&path, &[record(0), record(1)], layout).unwrap();
                let samples = read_dataset(&path).unwrap();
                assert_eq!(samples.len(), 2);
                let first = samples[0].as_ref().unwrap();
                assert_eq!(first.response.as_ref().unwrap(), &Response::example());
                assert_eq!(first.image.as_deref(), Some("0.png"));
            }
            let missing = read_dataset(dir.join("missing.json")).unwrap_err();
            assert!(missing.to_string().contains("missing.json"));
            std::fs::remove_dir_all(&dir).unwrap();
        }
    }
}
