//! The crate's one error type.
use std::path::PathBuf;

/// Errors of the model crate. Each names the file, value or tensor at fault.
#[derive(Debug, thiserror::Error)]
pub enum ModelError {
    /// A tensor operation failed (shape mismatch, missing weight, ...).
    #[error("tensor error: {0}")]
    Candle(#[from] candle_core::Error),
    /// A file could not be read or written.
    #[error("{}: {source}", path.display())]
    Io {
        /// The file at fault.
        path: PathBuf,
        /// The underlying error.
        source: std::io::Error,
    },
    /// A JSON file did not deserialize.
    #[error("{}: invalid JSON: {source}", path.display())]
    Json {
        /// The file at fault.
        path: PathBuf,
        /// The underlying error.
        source: serde_json::Error,
    },
    /// The tokenizer failed to load, encode or decode.
    #[error("tokenizer: {0}")]
    Tokenizer(String),
    /// An image could not be read or decoded.
    #[error("image {}: {source}", path.display())]
    Image {
        /// The file at fault (empty for an in-memory image).
        path: PathBuf,
        /// The underlying error.
        source: image::ImageError,
    },
    /// A configuration value is out of range or inconsistent.
    #[error("invalid configuration: {0}")]
    Config(String),
    /// A prompt, answer or record did not parse or check.
    #[error(transparent)]
    Prompt(#[from] llarva_prompt::PromptError),
    /// The prompt has no `<image>` token, or more than one.
    #[error("the prompt must hold exactly one image token (id {token}), found {found}")]
    ImageToken {
        /// The image token's id.
        token: u32,
        /// How many the prompt holds.
        found: usize,
    },
    /// The checkpoint has no normalization statistics for this robot and control mode.
    #[error(
        "no normalization statistics for robot {robot:?} with {control:?} control; \
         the checkpoint knows: {known}"
    )]
    MissingStats {
        /// The robot of the instruction.
        robot: String,
        /// The control mode of the instruction.
        control: String,
        /// The robot/control pairs the checkpoint has statistics for.
        known: String,
    },
    /// Constrained generation found no token that keeps the answer valid, or ran out of tokens.
    #[error("generation failed: {0}")]
    Generation(String),
    /// A training batch was empty or malformed.
    #[error("invalid training data: {0}")]
    Data(String),
}

/// The crate's result type.
pub type Result<T> = std::result::Result<T, ModelError>;

impl ModelError {
    pub(crate) fn io(path: impl Into<PathBuf>, source: std::io::Error) -> ModelError {
        ModelError::Io {
            path: path.into(),
            source,
        }
    }
}
