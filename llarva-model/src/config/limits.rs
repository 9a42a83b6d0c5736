//! Upper bounds on a model config's sizes, checked before anything is allocated from them
//! (issue 42): a `config.json` is third-party input, and a width, a layer count or a
//! position count from it sizes tensors (the RoPE table has `max_position_embeddings` rows)
//! and loops. The bounds are far above any released Llama or CLIP/SigLIP tower (Llama 3.1:
//! vocabulary 128 256, width 16 384, MLP 53 248, 126 layers, 131 072 positions).
//! `llarva-model/tests/folder_fuzz.rs` found the need: a vocabulary of 2^64-1 overflowed an
//! addition at load.

use super::{TextConfig, VisionConfig};
use crate::error::{ModelError, Result};

/// The largest vocabulary a config may give.
pub const MAX_VOCAB: usize = 1 << 20;
/// The largest width (hidden or MLP size, head count, image side) a config may give.
pub const MAX_WIDTH: usize = 1 << 18;
/// The most layers a tower or decoder may have.
pub const MAX_LAYERS: usize = 1 << 10;
/// The most positions a decoder may be configured for.
pub const MAX_POSITIONS: usize = 1 << 20;

/// The first of `sizes` (name, value, bound) past its bound, as the error naming it.
fn first_past(part: &str, sizes: &[(&str, usize, usize)]) -> Result<()> {
    match sizes.iter().find(|(_, value, bound)| value > bound) {
        Some((name, value, bound)) => Err(ModelError::Config(format!(
            "{part}.{name} {value} is above the {bound} accepted"
        ))),
        None => Ok(()),
    }
}

/// The decoder's sizes within their bounds.
pub(crate) fn text_sizes(c: &TextConfig) -> Result<()> {
    first_past(
        "text_config",
        &[
            ("vocab_size", c.vocab_size, MAX_VOCAB),
            ("hidden_size", c.hidden_size, MAX_WIDTH),
            ("intermediate_size", c.intermediate_size, MAX_WIDTH),
            ("num_hidden_layers", c.num_hidden_layers, MAX_LAYERS),
            ("num_attention_heads", c.num_attention_heads, MAX_WIDTH),
            (
                "num_key_value_heads",
                c.num_key_value_heads.unwrap_or(0),
                MAX_WIDTH,
            ),
            ("head_dim", c.head_dim.unwrap_or(0), MAX_WIDTH),
            (
                "max_position_embeddings",
                c.max_position_embeddings,
                MAX_POSITIONS,
            ),
        ],
    )
}

/// The vision tower's sizes within their bounds.
pub(crate) fn vision_sizes(c: &VisionConfig) -> Result<()> {
    let widest_stem = c.stem_channels.iter().copied().max().unwrap_or(0);
    first_past(
        "vision_config",
        &[
            ("hidden_size", c.hidden_size, MAX_WIDTH),
            ("intermediate_size", c.intermediate_size, MAX_WIDTH),
            ("num_hidden_layers", c.num_hidden_layers, MAX_LAYERS),
            ("num_attention_heads", c.num_attention_heads, MAX_WIDTH),
            ("image_size", c.image_size, MAX_WIDTH),
            ("patch_size", c.patch_size, MAX_WIDTH),
            ("stem_channels", widest_stem, MAX_WIDTH),
        ],
    )
}
