//! Fused CPU kernels for llarva-rs, as candle ops with their own backward passes.
//!
//! candle 0.11's own fused `rms_norm`, `softmax_last_dim` and `rope` have no backward pass,
//! and a decoder built from separate ops spends most of a training step making passes over
//! memory. This crate holds the kernels that llarva-rs's models train and generate with:
//! - [`fused`]: one op per norm, rotation, attention and activation, and the AdamW step, each
//!   with its plain-op reference ([`Kernels::Reference`]);
//! - [`layer`]: a whole Llama decoder layer as one op with a hand-written backward pass, the
//!   same layer for prefill and decoding, and a CLIP encoder layer for inference;
//! - [`conv`]: the keyframe U-Net's 3 x 3 convolution, BatchNorm + ReLU + FiLM and
//!   upsampling with its skip sum, each one op with its own backward pass;
//! - [`scaled_softmax`]: the softmax the attention ops share.
//!
//! It promises: every op gives the values of its reference to float rounding, and every
//! gradient that of the reference's autograd (the tests check both, and finite differences).
//! It holds no weights, no model and no file format: those are `llarva-nn`'s and
//! `llarva-model`'s. Its one `unsafe` is the bounds-checked `gemm` call of [`layer`].
#![warn(missing_docs)]

mod activation;
pub mod conv;
pub mod fused;
pub mod layer;
mod softmax;

pub use activation::Activation;
pub use fused::Kernels;
pub use layer::DecodeThreads;
pub use softmax::scaled_softmax;

/// Which kernels one pass of a model runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum KernelPath {
    /// Differentiable, with the given kernels.
    Train(Kernels),
    /// The fastest kernels for generation: the whole-layer op where the layer allows, else
    /// candle's fused RMSNorm and RoPE (no backward) and the fused attention.
    Inference,
}
