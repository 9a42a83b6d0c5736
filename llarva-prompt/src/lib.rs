//! The LLARVA instruction grammar.
//!
//! LLARVA (Niu et al., CoRL 2024) is a vision-language model for robots that reads one camera
//! image and a structured instruction, and answers in text with the 2-D visual trace of the
//! end-effector and the next actions. This crate is that text: it parses and prints
//! [`Instruction`]s and [`Response`]s, checks an answer against its instruction, reads and writes
//! LLaVA-format dataset records, and provides [`ResponsePrefix`], an automaton that lets a
//! decoder write only answers that parse.
//!
//! It promises: `parse(print(x)) == x` for values on the [`Format`]'s grid, `print(parse(s)) ==
//! s` for canonical text, every phrasing of the public LLARVA release accepted, and no panic on
//! any input: every failure is a [`PromptError`] with the byte offset and what was expected.
//!
//! ```
//! use llarva_prompt::{Instruction, Response};
//!
//! let instruction = Instruction::parse(
//!     "<image>\nYou are a Franka robot using joint velocity control. The task is \"open the \
//!      top drawer\", and the previous 2 steps are [[0.0, -0.7854], [0.0012, -0.7801]]. Can you \
//!      predict the trajectory of the end-effector and the action of the next 1 steps?",
//! )?;
//! assert_eq!(instruction.robot, "Franka");
//! assert_eq!(instruction.horizon, Some(1));
//!
//! let answer = Response::parse("The trajectory: [[64, 40], [60, 52]]. The next action step: [0.01, -0.02]")?;
//! answer.check(&instruction, None)?;
//! assert_eq!(answer.actions[0], vec![0.01, -0.02]);
//! # Ok::<(), llarva_prompt::PromptError>(())
//! ```
//!
//! Constrained decoding: after each token, ask the automaton which characters may follow.
//!
//! ```
//! use llarva_prompt::{AnswerShape, ImageSize, ResponsePrefix};
//!
//! let shape = AnswerShape::new(1, 8).with_trace(59, ImageSize { width: 128, height: 128 });
//! let mut prefix = ResponsePrefix::new(shape)?;
//! prefix.push_str("The trajectory: [[64, ").unwrap();
//! assert!(prefix.allowed().contains('1'));
//! assert!(!prefix.allowed().contains('-')); // pixels are never negative
//! # Ok::<(), llarva_prompt::PromptError>(())
//! ```
//!
//! [`Grounding`] is an auxiliary question outside the release's grammar, "where is the purple
//! sphere in the image?", answered with one point, for co-training a model to find what a task
//! names.
//!
//! `cargo run -p llarva-prompt --example parse_instruction [-- TEXT]` parses a release-format
//! instruction (or `TEXT`), prints its fields and canonical text, and checks an answer
//! against it.
//!
//! # Features
//! - `json` (default): [`read_dataset`], [`parse_dataset`] and [`write_dataset`], with
//!   `serde_json`. Without it the crate depends on nom, serde and thiserror only.
#![warn(missing_docs)]

mod error;
mod format;
mod grammar;
mod grounding;
mod instruction;
pub mod paths;
mod prefix;
mod record;
mod response;

pub use error::{Grammar, PromptError, Result};
pub use format::{AnswerOrder, Format};
pub use grounding::Grounding;
pub use instruction::{ControlPhrase, Instruction};
pub use paths::{resolve_image, ImagePathError};
pub use prefix::{AnswerShape, CharSet, ResponsePrefix};
#[cfg(feature = "json")]
pub use record::{parse_dataset, read_dataset, write_dataset};
pub use record::{Layout, Record, RecordId, Sample, Turn};
pub use response::{ImageSize, Point, Response};
