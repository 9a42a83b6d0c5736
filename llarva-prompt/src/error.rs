//! The crate's one error type.

use std::path::PathBuf;

/// Which text a parse error is in.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Grammar {
    /// The instruction (the human turn).
    Instruction,
    /// The answer (the assistant turn).
    Response,
    /// A grounding question ([`crate::Grounding`]).
    Grounding,
}

impl std::fmt::Display for Grammar {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Grammar::Instruction => "instruction",
            Grammar::Response => "answer",
            Grammar::Grounding => "grounding question",
        })
    }
}

/// Everything that can go wrong in this crate.
///
/// Parse errors carry the byte offset at which the text stopped matching the grammar, what the
/// grammar expected there, and a short excerpt of the text from that point. Check errors name
/// the value at fault. Record errors name the record's index and id in its file.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum PromptError {
    /// The text does not follow the grammar.
    #[error("{grammar} does not parse at byte {offset}: expected {expected}, found {excerpt:?}")]
    Parse {
        /// The grammar that was parsed.
        grammar: Grammar,
        /// Byte offset into the parsed text where matching stopped.
        offset: usize,
        /// What the grammar expected at `offset`.
        expected: String,
        /// Up to 32 characters of the text from `offset` (empty at the end of the text).
        excerpt: String,
    },
    /// The instruction says `h` previous states but lists another number of them.
    #[error("the instruction says {stated} previous steps but lists {listed}")]
    HistoryLength {
        /// The number written in the text.
        stated: usize,
        /// The number of states in the list.
        listed: usize,
    },
    /// Two history states have different lengths.
    #[error("history state {index} has {found} values, state 0 has {expected}")]
    RaggedHistory {
        /// Index of the first state whose length differs from state 0.
        index: usize,
        /// Length of state 0.
        expected: usize,
        /// Length of the state at `index`.
        found: usize,
    },
    /// The answer holds another number of actions than the instruction asked for.
    #[error("the answer has {found} actions, the instruction asks for {expected}")]
    ActionCount {
        /// The instruction's `n`.
        expected: usize,
        /// The number of actions in the answer.
        found: usize,
    },
    /// Two actions of the answer have different dimensions (or an action has the wrong one).
    #[error("action {index} has {found} values, expected {expected}")]
    ActionDimension {
        /// Index of the action at fault.
        index: usize,
        /// The expected dimension (that of action 0, or the one asked for).
        expected: usize,
        /// The dimension of the action at `index`.
        found: usize,
    },
    /// A number is NaN or infinite.
    #[error("{field} holds a non-finite number ({value}) at {location}")]
    NonFinite {
        /// `"history"` or `"actions"`.
        field: &'static str,
        /// `[row, column]` of the value.
        location: String,
        /// The value as written.
        value: f64,
    },
    /// The instruction asks for a trace and the answer has none.
    #[error("the instruction asks for a trace but the answer has none")]
    MissingTrace,
    /// A trace point lies outside the image.
    #[error("trace point {index} ({x}, {y}) lies outside the {width}x{height} image")]
    TraceOutOfImage {
        /// Index of the point in the trace.
        index: usize,
        /// Column in pixels.
        x: i64,
        /// Row in pixels.
        y: i64,
        /// Image width in pixels.
        width: u32,
        /// Image height in pixels.
        height: u32,
    },
    /// The answer's trace has more points than the answer shape allows.
    #[error("the trace has {found} points, at most {max} are allowed")]
    TraceTooLong {
        /// The number of points in the trace.
        found: usize,
        /// The maximum allowed.
        max: usize,
    },
    /// An [`AnswerShape`](crate::AnswerShape) that no answer has.
    #[error("invalid answer shape: {0}")]
    InvalidShape(String),
    /// A dataset record is malformed or its texts fail to parse or check.
    #[error("record {index} (id {id}): {source}")]
    Record {
        /// Position of the record in its file, from 0.
        index: usize,
        /// The record's `id`, as written (`?` when the record has none).
        id: String,
        /// Byte offset in the file where the record starts, when known.
        file_offset: Option<usize>,
        /// What is wrong with it.
        source: Box<PromptError>,
    },
    /// A record's shape is not a LLaVA conversation (missing field, wrong turns).
    #[error("malformed record: {0}")]
    MalformedRecord(String),
    /// A dataset file could not be read or written.
    #[error("{}: {message}", path.display())]
    Io {
        /// The file at fault.
        path: PathBuf,
        /// What went wrong.
        message: String,
    },
    /// A dataset file is not JSON or JSON Lines.
    #[error("{}: not a JSON array or JSON Lines file: {message}", path.display())]
    Json {
        /// The file at fault.
        path: PathBuf,
        /// The JSON reader's message, with line and column.
        message: String,
    },
}

impl PromptError {
    /// The byte offset of a parse error inside the text that was parsed, if this is one
    /// (looking through [`PromptError::Record`]).
    ///
    /// ```
    /// use llarva_prompt::Response;
    /// let err = Response::parse("The next action step: [0.1, oops]").unwrap_err();
    /// assert_eq!(err.offset(), Some(28));
    /// ```
    pub fn offset(&self) -> Option<usize> {
        match self {
            PromptError::Parse { offset, .. } => Some(*offset),
            PromptError::Record { source, .. } => source.offset(),
            _ => None,
        }
    }

    /// The innermost error: the cause of a [`PromptError::Record`], or `self`.
    ///
    /// ```
    /// use llarva_prompt::{PromptError, Response};
    /// let err = Response::parse("nope").unwrap_err();
    /// assert!(matches!(err.root(), PromptError::Parse { .. }));
    /// ```
    pub fn root(&self) -> &PromptError {
        match self {
            PromptError::Record { source, .. } => source.root(),
            other => other,
        }
    }
}

/// The crate's result type.
pub type Result<T, E = PromptError> = std::result::Result<T, E>;
