//! How a model expects to be prompted: `llarva_prompt.json`, whose type and reading live in
//! the model crate ([`llarva_model::PromptSpec`]); this module keeps the names the commands
//! use.

pub use llarva_model::PromptSpec;
