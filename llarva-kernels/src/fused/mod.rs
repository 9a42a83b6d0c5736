//! Fused CPU kernels with their own backward passes, as candle custom ops: causal or full
//! attention (scores, mask, numerically stable softmax and weighted sum in one op), RMSNorm,
//! rotary position embeddings, the MLP activations and Llama's SwiGLU gate, and the AdamW step.
//!
//! candle's own fused `rms_norm`, `softmax_last_dim` and `rope` have no backward pass, so a
//! decoder that trains had to be built from separate ops, which make many passes over every
//! activation: measured on a prototype of llarva-tiny's decoder (d = 256, 4 layers, 256
//! positions, batch 8, 2 cores), 65-70% of a training step went to the attention core, whose
//! softmax from separate max/subtract/exp/sum/divide ops made some 20 passes over each score
//! tensor, while the matmuls alone took a fifth of the step. Each op here makes one pass forward and one or
//! two backward, and keeps the plain-op version as its reference ([`Kernels::Reference`]): the
//! tests check values and gradients of one against the other and against finite differences.
//!
//! The matrix products inside [`attention`] run on candle's own `gemm` (parallel over the
//! machine's cores); the softmax, norms and rotations are plain loops over f32 slices. One op
//! family per module: `norm` (RMSNorm), `rotary` (RoPE), `attention`, `activation` (the MLP
//! activations and SwiGLU), `adamw` (the optimizer step). The whole-layer op lives in
//! `fused_layer`; this module has no layer of its own.
use std::sync::{Arc, Mutex};

use candle_core::{Result, Tensor};
use serde::{Deserialize, Serialize};

mod activation;
mod adamw;
mod attention;
mod norm;
mod rotary;

pub use activation::activate;
pub use activation::{activation, swiglu};
pub use adamw::{adamw_step, AdamWStep};
pub use attention::{attention, attention_reference};
pub use norm::rms_norm;
pub use rotary::rope;

/// Which implementation of attention, RMSNorm and RoPE a model uses. Both are differentiable
/// and give the same values to float rounding.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Kernels {
    /// Each decoder layer as one op with a hand-written backward pass (the default): norms,
    /// projections, rotations, attention, MLP and residuals in plain loops around strided
    /// matrix products, every gradient in one pass. Layers with LoRA adapters or biases, the vision
    /// tower and every cached (generation) pass use the ops of [`Kernels::Fused`].
    #[default]
    Layer,
    /// The fused custom ops of this module, one per norm, rotation, attention and activation.
    Fused,
    /// The same maths from separate candle ops (`rms_norm_slow`, `rope_slow`, scores plus an
    /// additive mask through `ops::softmax`): the reference the fused path is tested against.
    Reference,
}

/// What an op's forward pass keeps for its backward pass. Kept, not taken, so that a graph can
/// be differentiated more than once; freed with the graph.
#[derive(Debug)]
pub(crate) struct Kept<T>(Mutex<Option<Arc<T>>>);

impl<T> Kept<T> {
    pub(crate) fn new() -> Kept<T> {
        Kept(Mutex::new(None))
    }

    pub(crate) fn keep(&self, value: T) {
        *self.0.lock().unwrap_or_else(|e| e.into_inner()) = Some(Arc::new(value));
    }

    /// The kept value, or an error naming `op` when its forward pass has not run.
    pub(crate) fn get(&self, op: &str) -> Result<Arc<T>> {
        self.0
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .clone()
            .ok_or_else(|| candle_core::Error::Msg(format!("{op}: backward before forward")))
    }
}

/// A tensor's f32 values as a vector (one copy).
fn values(t: &Tensor) -> Result<Vec<f32>> {
    t.flatten_all()?.to_vec1::<f32>()
}
