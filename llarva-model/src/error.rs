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
    /// A state of the instruction's history has another number of values than the states the
    /// model was trained on for this robot and control mode.
    #[error(
        "state {index} of the history has {found} values, but the model's {robot} states with \
         {control} control have {expected}"
    )]
    StateDimension {
        /// Which state of the history (from 0, oldest first).
        index: usize,
        /// Values it has.
        found: usize,
        /// Values the model's states have.
        expected: usize,
        /// The robot of the instruction.
        robot: String,
        /// The control mode of the instruction.
        control: String,
    },
    /// Constrained generation found no token that keeps the answer valid, or ran out of tokens.
    #[error("generation failed: {0}")]
    Generation(String),
    /// A training batch was empty or malformed.
    #[error("invalid training data: {0}")]
    Data(String),
    /// A model or adapter folder that was named does not exist.
    #[error("{what} folder {} does not exist", path.display())]
    MissingFolder {
        /// What the folder should hold: "model" or "adapter".
        what: &'static str,
        /// The folder.
        path: PathBuf,
    },
    /// An adapter was asked for by a path or name that is neither a folder nor the name of
    /// one under the model's `adapters/`.
    #[error("adapter folder {} does not exist (nor does {})", given.display(), named.display())]
    MissingAdapter {
        /// The path or name given.
        given: PathBuf,
        /// Where it was looked for under the model's `adapters/`.
        named: PathBuf,
    },
    /// A model folder's `default_adapter` file names a folder that is not there.
    #[error(
        "{} names the default adapter {name:?}, but {} is not a folder (name another adapter, or none for the bare model)",
        file.display(),
        dir.display()
    )]
    DefaultAdapter {
        /// The `default_adapter` file.
        file: PathBuf,
        /// The name it holds.
        name: String,
        /// The folder that name points to.
        dir: PathBuf,
    },
    /// A dataset file, or a record in it, cannot be trained on.
    #[error("{}: {message}", path.display())]
    Dataset {
        /// The dataset (or `grounding.json`) file.
        path: PathBuf,
        /// What is wrong, naming the record or image at fault.
        message: String,
    },
    /// The training loss stopped being a finite number.
    #[error("the loss became {loss} at step {step}; lower the learning rate (now {peak_lr}) and resume from the last checkpoint")]
    Diverged {
        /// The step whose loss is not finite.
        step: usize,
        /// The loss.
        loss: f32,
        /// The schedule's peak learning rate.
        peak_lr: f64,
    },
    /// A training run's output folder holds files and was not to be resumed or overwritten.
    #[error("the output folder {} is not empty; resume its run, overwrite it, or choose another folder", out.display())]
    OutputOccupied {
        /// The output folder.
        out: PathBuf,
    },
    /// A run to resume has no checkpoint in its output folder.
    #[error("{} holds no checkpoint to resume (checkpoints/last)", out.display())]
    NoCheckpoint {
        /// The output folder.
        out: PathBuf,
    },
    /// The encoder a run was to start its vision tower from does not load or fit.
    #[error("cannot start the vision tower from {}: {source}", path.display())]
    VisionInit {
        /// The encoder's weights file.
        path: PathBuf,
        /// Why it failed.
        source: Box<ModelError>,
    },
    /// An operation on a named file or folder failed; `context` says which and what.
    #[error("{context}: {source}")]
    Context {
        /// What was being done, naming the file or folder ("cannot load the model in DIR").
        context: String,
        /// Why it failed.
        source: Box<ModelError>,
    },
    /// An error of the layers, files or training loop (`llarva-nn`).
    #[error(transparent)]
    Nn(#[from] llarva_nn::NnError),
}

/// The crate's result type.
pub type Result<T> = std::result::Result<T, ModelError>;

impl ModelError {
    /// This error with `context` before it (a sentence fragment naming the file or folder).
    pub fn context(self, context: impl Into<String>) -> ModelError {
        ModelError::Context {
            context: context.into(),
            source: Box::new(self),
        }
    }

    pub(crate) fn io(path: impl Into<PathBuf>, source: std::io::Error) -> ModelError {
        ModelError::Io {
            path: path.into(),
            source,
        }
    }
}
