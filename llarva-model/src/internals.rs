//! The building blocks under [`Llarva`](crate::Llarva): the decoder's and the vision encoder's
//! layers, the KV cache, the fused CPU kernels, preprocessing, and file helpers.
//!
//! Public for the crate's own tests and benchmarks, for research probes that run a part of the
//! model alone, and for the `llarva` binary; a program that loads, trains or runs the model
//! needs none of them (the crate root has what it calls). They follow the model's needs and
//! make no promise of stability.
pub use crate::checkpoint::{write_atomic, PEFT_PREFIX};
pub use crate::gguf::read_gguf_llama;
pub use crate::keyframe::layers::{pointwise, upsample2, BatchNormNhwc, Conv3x3, ConvBlock};
pub use crate::layers::{LayerNorm, RmsNorm};
pub use crate::llama::{Attention, DecoderLayer, KvCache, Llama, LoraSource, Mlp, Rotary};
pub use crate::lora::{Linear, LoraAdapter};
pub use crate::preprocess::{expand_to_square, preprocess};
pub use crate::softmax::scaled_softmax;
pub use crate::vision::{Projector, VisionTransformer};

pub mod fused {
    //! The fused CPU kernels as candle ops with their own backward passes (RMSNorm, RoPE,
    //! attention, the MLP activations, SwiGLU) and the AdamW step, with the plain-op reference
    //! of attention. [`Kernels`](crate::Kernels) chooses between them and the whole-layer op.
    pub use crate::fused::{
        activation, adamw_step, attention, attention_reference, rms_norm, rope, swiglu, AdamWStep,
    };
}
