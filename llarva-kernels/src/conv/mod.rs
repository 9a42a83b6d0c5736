//! The keyframe U-Net's layers as fused CPU ops with hand-written backward passes, on
//! channels-last tensors `(batch, height, width, channels)`.
//!
//! Built from plain candle ops, a 3 x 3 convolution was nine shifted copies of its input, one
//! concatenation and a matrix product, and its backward pass as many again (the gradient of
//! every copy, narrow and pad is a fresh tensor); BatchNorm, ReLU and FiLM were a dozen
//! elementwise passes each way. A training step of the shipped keyframe model spent about
//! three quarters of its time outside the matrix products. The ops here make one pass where
//! those made many:
//! - [`conv3x3`]: im2col into a reused buffer and one `gemm` forward; backward
//!   `dW = colsᵀ dY`, `db = Σ dY`, `dX = col2im(dY W)`;
//! - [`batch_norm_relu`]: BatchNorm (batch or running statistics), ReLU and optionally FiLM's
//!   per-image scale and shift, one op each way;
//! - [`upsample2_add`]: nearest-neighbour upsampling by 2 plus a skip input;
//! - [`keyframe_unet`]: the whole trunk of the keyframe U-Net (patch embedding, the six
//!   blocks with their FiLMs and skip sums, the head) as one op, so that candle's autograd,
//!   which zeroes and adds a fresh gradient tensor for every op's every input, sees only the
//!   packed weights and the FiLM input.
//!
//! Each gives the values of its plain-op reference (in `llarva_keyframe::layers`) to float
//! rounding and the gradients of that reference's autograd; the tests here check them against
//! plain ops and finite differences. They hold no weights and no running statistics: the
//! caller owns both (the op returns the batch statistics for the caller's running update).
//!
//! One concept per module: `conv3x3` (the convolution), `norm` (BatchNorm + ReLU + FiLM),
//! `upsample` (upsampling with the skip sum), `unet` (the whole trunk, from the three).
use candle_core::{Result, Storage, Tensor};

use crate::softmax::f32_slice;

mod conv3x3;
mod norm;
mod unet;
mod upsample;

pub use conv3x3::conv3x3;
pub use norm::{batch_norm_relu, BatchStatistics, BnStatistics, BN_EPS};
pub use unet::{keyframe_unet, UnetDims, UNET_FILMS, UNET_NORMS};
pub use upsample::upsample2_add;

/// Calls `f` with the f32 values of `t` (row-major), without a copy when `t` is contiguous.
pub(crate) fn with_values<R>(
    t: &Tensor,
    op: &str,
    f: impl FnOnce(&[f32]) -> Result<R>,
) -> Result<R> {
    let t = t.contiguous()?;
    let (storage, layout) = t.storage_and_layout();
    match &*storage {
        Storage::Cpu(cs) => f(f32_slice(cs, layout, op)?),
        _ => candle_core::bail!("{op}: CPU tensors only"),
    }
}

#[cfg(test)]
mod tests;
