//! The LLARVA vision-action model (Niu et al., CoRL 2024) on candle.
//!
//! **Not built yet.** This crate will hold a LLaVA-style model: a vision encoder, an MLP
//! projector and a Llama decoder with LoRA adapters, trained with next-token cross-entropy on
//! the answer; constrained generation driven by
//! [`llarva_prompt::ResponsePrefix`](https://docs.rs/llarva-prompt), so the model can only write
//! answers that parse; Hugging Face style checkpoints (`config.json`, `model.safetensors`,
//! `tokenizer.json`) and PEFT-layout LoRA adapters.
//!
//! It will depend on `llarva-prompt` only among its siblings.
#![warn(missing_docs)]

/// Errors of the model crate.
#[derive(Debug, thiserror::Error)]
pub enum ModelError {
    /// The requested feature is not built yet.
    #[error("llarva-model is not built yet: {0}")]
    NotBuilt(&'static str),
}
