//! The decoder layer and the vision encoder layer as whole-layer CPU functions: a Llama decoder
//! layer as one candle op with a hand-written backward pass (training), the same layer without
//! it for a prompt's prefill and for the decoding step, and a CLIP encoder layer for inference.
//!
//! The per-op fused kernels of [`crate::fused`] removed the passes of a softmax built from
//! separate ops, but a training step still spent about half its time outside the matmuls:
//! candle's autograd gives every node a fresh gradient tensor and adds into it, every
//! elementwise op and every transposed copy allocates, and each of them is a pass over memory.
//! The training op computes the layer (RMSNorm, the q/k/v projections, rotary embeddings,
//! causal grouped-query attention, the output projection and residual, RMSNorm, the SwiGLU MLP
//! and residual) in plain loops around `gemm` calls that read strided operands in place, keeps
//! the activations its backward pass needs, and computes the gradients of the input and of
//! every weight in one pass, accumulating straight into their buffers.
//!
//! The weights enter as one packed vector (`Tensor::cat` of the flattened weights: candle's
//! autograd splits the packed gradient back onto each weight), so the op is an ordinary
//! two-input custom op and every gradient reaches `backward()` as with any other op.
//! [`crate::Kernels::Layer`] selects it; layers with LoRA adapters or biases use the per-op
//! kernels. The tests compare values and gradients with the plain-op reference.
//!
//! Two things keep the loops between the products cheap. They are compiled once per
//! instruction set and picked at run time (`pulp`), since a default build targets baseline
//! x86-64 and its SSE2 loops are a quarter as wide as AVX-512's. And the large buffers of a
//! pass are reused from one pass to the next on a thread, unzeroed: a training step's buffers
//! recur with the same sizes, and zeroing fresh ones cost a tenth of the step. In unoptimised
//! builds a reused buffer is filled with NaN, so that the tests catch a value read before it
//! was written.
//!
//! One concept per module:
//! - `gemm`: strided matrix products on `gemm`, the crate's one `unsafe`;
//! - `scratch`: the spare-buffer pool (`take`, `give`);
//! - `kernels`: the row loops compiled per instruction set (RMSNorm, RoPE, softmax, SwiGLU,
//!   dot and matrix-vector products, one query's attention over a cache);
//! - `op`: the training op (forward, backward, the candle op around them);
//! - `decode`: the prompt's prefill and the decoding step of a few new tokens;
//! - `helper`: the decoding step's optional second thread ([`DecodeThreads`]);
//! - `clip`: a vision encoder layer for inference.
//!
//! This module holds no weights and no cache (those are `llarva_model::layers::Llama`'s
//! and `llarva_model::layers::KvCache`'s), and it never decides on its own how many
//! threads to use: the matmuls follow candle's thread count, the decoding helper the caller's
//! [`DecodeThreads`].
use candle_core::{Result, Tensor};

use crate::softmax::f32_slice;

mod clip;
mod decode;
pub(crate) mod gemm;
mod helper;
pub(crate) mod kernels;
mod op;
pub(crate) mod scratch;

pub use clip::{encoder_layer_inference, EncoderDims};
pub use decode::{
    decode_qkv, decode_rest, linear_rows_in_place, prefill, prefill_keys, DECODE_MAX_TOKENS,
};
pub use helper::DecodeHelper;
pub use helper::DecodeThreads;
pub use op::decoder_layer;

/// The dimensions of one decoder layer.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LayerDims {
    /// Model width.
    pub d: usize,
    /// Query heads.
    pub heads: usize,
    /// Key/value heads (a divisor of `heads`).
    pub kv_heads: usize,
    /// Width of one head.
    pub head_dim: usize,
    /// MLP width.
    pub ffn: usize,
    /// RMSNorm epsilon.
    pub eps: f32,
}

impl LayerDims {
    fn qw(&self) -> usize {
        self.heads * self.head_dim
    }

    fn kvw(&self) -> usize {
        self.kv_heads * self.head_dim
    }

    /// Sizes of the packed weights, in order: input norm, q, k, v, o, post-attention norm,
    /// gate, up, down (each Linear `out x in`, row-major).
    pub fn sizes(&self) -> [usize; 9] {
        let (d, qw, kvw, f) = (self.d, self.qw(), self.kvw(), self.ffn);
        [d, qw * d, kvw * d, kvw * d, d * qw, d, f * d, f * d, d * f]
    }

    fn packed_len(&self) -> usize {
        self.sizes().iter().sum()
    }

    /// Where `q` (then `k`, `v`) and where `gate` (then `up`) start in the packed weights.
    fn offsets(&self) -> (usize, usize) {
        let s = self.sizes();
        (s[0], s[..6].iter().sum())
    }
}

/// The layer's weights as nine slices (input norm, q, k, v, o, post-attention norm, gate, up,
/// down; each Linear `out x in`, row-major): parts of the packed vector, or the weight
/// tensors' own storage.
struct Weights<'a> {
    ln1: &'a [f32],
    wq: &'a [f32],
    wk: &'a [f32],
    wv: &'a [f32],
    wo: &'a [f32],
    ln2: &'a [f32],
    wg: &'a [f32],
    wu: &'a [f32],
    wd: &'a [f32],
    /// q, k and v side by side (`(qw + 2 kvw) x d`), and gate and up (`2 ffn x d`), when they
    /// lie so in memory (the packed vector): one product each instead of three and two.
    wqkv: Option<&'a [f32]>,
    wgu: Option<&'a [f32]>,
}

impl<'a> Weights<'a> {
    /// The nine slices of `parts`, checked against the layer's sizes.
    fn new(parts: &[&'a [f32]], dims: &LayerDims) -> Result<Weights<'a>> {
        let sizes = dims.sizes();
        if parts.len() != 9 || parts.iter().zip(sizes).any(|(p, n)| p.len() != n) {
            candle_core::bail!(
                "decoder layer: weights of {:?} for a layer of {sizes:?}",
                parts.iter().map(|p| p.len()).collect::<Vec<_>>()
            );
        }
        Ok(Weights {
            ln1: parts[0],
            wq: parts[1],
            wk: parts[2],
            wv: parts[3],
            wo: parts[4],
            ln2: parts[5],
            wg: parts[6],
            wu: parts[7],
            wd: parts[8],
            wqkv: None,
            wgu: None,
        })
    }

    /// The slices of the packed vector.
    fn split(packed: &'a [f32], dims: &LayerDims) -> Result<Weights<'a>> {
        if packed.len() != dims.packed_len() {
            candle_core::bail!(
                "decoder layer: {} packed weights for a layer of {}",
                packed.len(),
                dims.packed_len()
            );
        }
        let mut parts = Vec::with_capacity(9);
        let mut rest = packed;
        for n in dims.sizes() {
            let (head, tail) = rest.split_at(n);
            parts.push(head);
            rest = tail;
        }
        let (s_q, s_gu) = dims.offsets();
        let (w3, f) = (dims.qw() + 2 * dims.kvw(), dims.ffn);
        Ok(Weights {
            wqkv: Some(&packed[s_q..s_q + w3 * dims.d]),
            wgu: Some(&packed[s_gu..s_gu + 2 * f * dims.d]),
            ..Weights::new(&parts, dims)?
        })
    }
}

fn check(dims: &LayerDims, t: usize, d: usize, cos: &Tensor, sin: &Tensor) -> Result<()> {
    if d != dims.d
        || dims.kv_heads == 0
        || !dims.heads.is_multiple_of(dims.kv_heads)
        || !dims.head_dim.is_multiple_of(2)
    {
        candle_core::bail!("decoder layer: {dims:?} for rows of {d}");
    }
    let half = dims.head_dim / 2;
    if cos.dims2()? != (t, half) || sin.dims2()? != (t, half) {
        candle_core::bail!(
            "decoder layer: rotary tables {:?} for {t} positions",
            cos.dims()
        );
    }
    Ok(())
}

/// A decoder layer's weights, read in place during a decoding step (input norm, q, k, v, o,
/// post-attention norm, gate, up, down).
pub type LayerTensors<'a> = [&'a Tensor; 9];

/// The slices of `tensors` (each contiguous f32 on the CPU) while their read guards live.
fn with_slices<R>(tensors: &[&Tensor], f: impl FnOnce(&[&[f32]]) -> Result<R>) -> Result<R> {
    let guards: Vec<_> = tensors.iter().map(|t| t.storage_and_layout()).collect();
    let mut slices = Vec::with_capacity(guards.len());
    for (guard, layout) in &guards {
        match &**guard {
            candle_core::Storage::Cpu(storage) => {
                slices.push(f32_slice(storage, layout, "decode")?)
            }
            _ => candle_core::bail!("the decoding step runs on the CPU only"),
        }
    }
    f(&slices)
}
