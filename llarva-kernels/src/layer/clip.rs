//! A CLIP-style vision encoder layer for inference ([`encoder_layer_inference`]): pre-norm
//! attention over every position and the MLP, its weights read in place, the same values as
//! the vision encoder's per-op forward. No backward pass (training takes the per-op path).
use candle_core::{Result, Tensor};
use gemm::Parallelism;

use super::gemm::{matmul, Mat};
use super::kernels::{simd, SoftmaxRows};
use super::with_slices;

/// The sizes of a CLIP-style encoder layer ([`encoder_layer_inference`]).
#[derive(Debug, Clone, Copy)]
pub struct EncoderDims {
    /// Width.
    pub d: usize,
    /// Attention heads (`d / heads` wide).
    pub heads: usize,
    /// MLP width.
    pub ffn: usize,
    /// LayerNorm epsilon.
    pub eps: f32,
    /// The MLP's activation.
    pub act: crate::Activation,
}

/// An encoder layer's weights, in this order: layer norm 1 weight and bias, q, k, v and out
/// projections (weight, bias each), layer norm 2 weight and bias, fc1 and fc2 (weight, bias).
pub type EncoderTensors<'a> = [&'a Tensor; 16];

/// LayerNorm of each row of `x` (width `d`) with weight `w` and bias `b`.
pub(super) fn layer_norm(x: &[f32], w: &[f32], b: &[f32], d: usize, eps: f32) -> Vec<f32> {
    let mut y = vec![0f32; x.len()];
    for (yr, xr) in y.chunks_exact_mut(d).zip(x.chunks_exact(d)) {
        let mean = xr.iter().sum::<f32>() / d as f32;
        let var = xr.iter().map(|v| (v - mean) * (v - mean)).sum::<f32>() / d as f32;
        let inv = 1.0 / (var + eps).sqrt();
        for (((y, &x), &w), &b) in yr.iter_mut().zip(xr).zip(w).zip(b) {
            *y = (x - mean) * inv * w + b;
        }
    }
    y
}

/// `x Wᵀ + b` for the rows of `x` (`rows x w.len() / b.len()`), one serial `gemm` call (the
/// encoder's products of 65 rows gain nothing from the thread pool), optionally added to `out`.
pub(super) fn linear_rows(out: &mut [f32], x: &[f32], w: &[f32], b: &[f32], accumulate: bool) {
    let (m, k) = (b.len(), w.len() / b.len().max(1));
    let rows = x.len() / k.max(1);
    if !accumulate {
        for row in out.chunks_exact_mut(m) {
            row.copy_from_slice(b);
        }
    } else {
        for row in out.chunks_exact_mut(m) {
            row.iter_mut().zip(b).for_each(|(o, b)| *o += b);
        }
    }
    matmul(
        out,
        m,
        Mat::rows(x, rows, k),
        Mat::rows(w, m, k).t(),
        true,
        Parallelism::None,
    );
}

/// A pre-norm encoder layer (`x + attn(ln1(x))`, then `x + mlp(ln2(x))`, full attention) over
/// `batch` sequences of `t` positions (`x`: `batch * t x d`), without a backward pass, its
/// weights read in place: the same values as the per-op forward of the vision encoder.
pub fn encoder_layer_inference(
    x: &[f32],
    t: usize,
    weights: &EncoderTensors,
    dims: &EncoderDims,
) -> Result<Vec<f32>> {
    let EncoderDims {
        d,
        heads,
        ffn,
        eps,
        act,
    } = *dims;
    if d == 0 || heads == 0 || d % heads != 0 || t == 0 || !x.len().is_multiple_of(t * d) {
        candle_core::bail!(
            "encoder layer: {} values for {t} positions of {dims:?}",
            x.len()
        );
    }
    let sizes = [
        d,
        d,
        d * d,
        d,
        d * d,
        d,
        d * d,
        d,
        d * d,
        d,
        d,
        d,
        ffn * d,
        ffn,
        d * ffn,
        d,
    ];
    for (tensor, &size) in weights.iter().zip(&sizes) {
        if tensor.elem_count() != size {
            candle_core::bail!(
                "encoder layer: a weight of {:?} for {dims:?}",
                tensor.dims()
            );
        }
    }
    let (n, hd) = (x.len() / d, d / heads);
    let scale = 1.0 / (hd as f32).sqrt();
    with_slices(weights, |w| {
        let h = layer_norm(x, w[0], w[1], d, eps);
        let mut qkv = vec![0f32; 3 * n * d];
        for (i, chunk) in qkv.chunks_exact_mut(n * d).enumerate() {
            linear_rows(chunk, &h, w[2 + 2 * i], w[3 + 2 * i], false);
        }
        let (q, kv) = qkv.split_at(n * d);
        let (k, v) = kv.split_at(n * d);
        let mut y = vec![0f32; n * d];
        let mut p = vec![0f32; t * t];
        for s in 0..n / t {
            let rows = s * t * d;
            for head in 0..heads {
                let col = rows + head * hd;
                let qb = Mat::block(&q[col..], t, hd, d);
                let kb = Mat::block(&k[col..], t, hd, d);
                let vb = Mat::block(&v[col..], t, hd, d);
                matmul(&mut p, t, qb, kb.t(), false, Parallelism::None);
                simd(SoftmaxRows {
                    rows: &mut p,
                    stride: t,
                    visible: t,
                    causal: false,
                    scale,
                });
                matmul(
                    &mut y[col..],
                    d,
                    Mat::rows(&p, t, t),
                    vb,
                    false,
                    Parallelism::None,
                );
            }
        }
        let mut out = x.to_vec();
        linear_rows(&mut out, &y, w[8], w[9], true);
        let h = layer_norm(&out, w[10], w[11], d, eps);
        let mut f = vec![0f32; n * ffn];
        linear_rows(&mut f, &h, w[12], w[13], false);
        f.iter_mut()
            .for_each(|v| *v = crate::fused::activate(act, *v));
        linear_rows(&mut out, &f, w[14], w[15], true);
        Ok(out)
    })
}
