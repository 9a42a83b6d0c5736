//! Inference through a KV cache: a prompt's prefill ([`prefill`], and [`prefill_keys`] for the
//! last layer when only the last position's output is wanted) and the decoding step of a few
//! new tokens ([`decode_qkv`], then [`decode_rest`] once their keys and values are cached),
//! with the weights read in place. No backward pass; the cache itself is
//! `llarva_model::layers::KvCache`'s.
use candle_core::{Result, Tensor};

use super::gemm::{matmul, threads, Mat};
use super::helper::{shared_matvecs, DecodeHelper};
use super::kernels::{rms_forward, rope_in_place, sigmoid, simd256, Attend};
use super::op::{forward, tensor_values};
use super::scratch::{give, take};
use super::{check, with_slices, LayerDims, LayerTensors, Weights};

/// [`decoder_layer`](super::decoder_layer) without a backward pass, for a prompt's first pass through a KV cache,
/// its weights read in place: the output and the layer's rotated keys and values (`batch x
/// kv_heads x t x head_dim` each).
pub fn prefill(
    x: &Tensor,
    weights: &LayerTensors,
    dims: LayerDims,
    cos: &Tensor,
    sin: &Tensor,
) -> Result<(Tensor, Tensor, Tensor)> {
    let (b, t, d) = x.dims3()?;
    check(&dims, t, d, cos, sin)?;
    let xs = tensor_values(x)?;
    let cos = cos.flatten_all()?.to_vec1::<f32>()?;
    let sin = sin.flatten_all()?.to_vec1::<f32>()?;
    let (out, saved) = with_slices(weights, |parts| {
        forward(&xs, &Weights::new(parts, &dims)?, &dims, t, &cos, &sin)
    })?;
    let (qw, kvw) = (dims.qw(), dims.kvw());
    let (k, v) = heads_first(&saved.qkv, qw + 2 * kvw, qw, &dims, b, t, x.device())?;
    Ok((Tensor::from_vec(out, x.shape(), x.device())?, k, v))
}

/// The keys and values of `batch * t` rows (stride `stride`; keys from column `col`, values
/// right after them) as the cache's `batch x kv_heads x t x head_dim` tensors.
pub(super) fn heads_first(
    rows: &[f32],
    stride: usize,
    col: usize,
    dims: &LayerDims,
    batch: usize,
    t: usize,
    device: &candle_core::Device,
) -> Result<(Tensor, Tensor)> {
    let (kvw, kvh, hd) = (dims.kvw(), dims.kv_heads, dims.head_dim);
    let mut k = vec![0f32; batch * kvw * t];
    let mut v = vec![0f32; batch * kvw * t];
    for (row, src) in rows.chunks_exact(stride).enumerate() {
        let (bi, pos) = (row / t, row % t);
        for j in 0..kvh {
            let at = ((bi * kvh + j) * t + pos) * hd;
            let (ks, vs) = (col + j * hd, col + kvw + j * hd);
            k[at..at + hd].copy_from_slice(&src[ks..ks + hd]);
            v[at..at + hd].copy_from_slice(&src[vs..vs + hd]);
        }
    }
    let shape = (batch, kvh, t, hd);
    Ok((
        Tensor::from_vec(k, shape, device)?,
        Tensor::from_vec(v, shape, device)?,
    ))
}

/// The first half of [`prefill`] for a model's last layer, when only the last position's
/// output is wanted (a prompt before its first generated token): every position's rotated
/// keys and values (`1 x kv_heads x t x head_dim` each) for the cache, and the last
/// position's rotated query (`heads x head_dim` values) for [`decode_rest`]. Nothing else of
/// the other positions is used after the last layer, and that layer is a quarter of a
/// 4-layer model's prefill.
pub fn prefill_keys(
    x: &Tensor,
    weights: &LayerTensors,
    dims: LayerDims,
    cos: &Tensor,
    sin: &Tensor,
    helper: Option<&DecodeHelper>,
) -> Result<(Vec<f32>, Tensor, Tensor)> {
    let (b, t, d) = x.dims3()?;
    check(&dims, t, d, cos, sin)?;
    if b != 1 || t == 0 {
        candle_core::bail!("prefill of the last layer: {b} sequences of {t}, not one");
    }
    let xs = tensor_values(x)?;
    let cos = cos.flatten_all()?.to_vec1::<f32>()?;
    let sin = sin.flatten_all()?.to_vec1::<f32>()?;
    let (qw, kvw, hd, kvh) = (dims.qw(), dims.kvw(), dims.head_dim, dims.kv_heads);
    let half = hd / 2;
    let (q, kv) = with_slices(weights, |w| {
        let (a, s) = rms_forward(&xs, w[0], d, dims.eps);
        give(s);
        // Keys then values in each row, rotated keys.
        let mut kv = take(t * 2 * kvw);
        let am = Mat::rows(&a, t, d);
        for (col, wm) in [(0, w[2]), (kvw, w[3])] {
            let wm = Mat::rows(wm, kvw, d).t();
            matmul(&mut kv[col..], 2 * kvw, am, wm, false, threads());
        }
        rope_in_place(&mut kv, 2 * kvw, kvh, hd, t, &cos, &sin, false);
        let mut q = shared_matvecs(helper, weights[1], w[1], &a[(t - 1) * d..], 1);
        let at = (t - 1) * half;
        rope_in_place(&mut q, qw, dims.heads, hd, 1, &cos[at..], &sin[at..], false);
        give(a);
        Ok((q, kv))
    })?;
    let (k, v) = heads_first(&kv, 2 * kvw, 0, &dims, 1, t, x.device())?;
    give(kv);
    Ok((q, k, v))
}

/// `x Wᵀ` for the rows of `x` (`t x in`) and a weight tensor `W` (`out x in`) read in place:
/// the `t x out` product, by `matvecs` (a decoding step's language-model head: `gemm` would
/// pack the whole weight for one row).
pub fn linear_rows_in_place(
    weight: &Tensor,
    x: &[f32],
    t: usize,
    helper: Option<&DecodeHelper>,
) -> Result<Vec<f32>> {
    let (_, n) = weight.dims2()?;
    if t == 0 || x.len() != t * n {
        candle_core::bail!(
            "decoding step: {} values in {t} rows for a weight of {:?}",
            x.len(),
            weight.dims()
        );
    }
    with_slices(&[weight], |w| {
        Ok(shared_matvecs(helper, weight, w[0], x, t))
    })
}

/// The most new tokens a decoding step takes ([`decode_qkv`], [`decode_rest`]); longer
/// chunks are products that `gemm` does better.
pub const DECODE_MAX_TOKENS: usize = 8;

/// The first half of a layer's decoding step for `t` new tokens `x` (`t x d` values) at
/// positions `offset..offset + t`, whose rotary tables (`t x head_dim / 2`) are `cos` and
/// `sin`: the rotated queries (`t x heads x head_dim`), and the rotated keys and values
/// (`t x kv_heads x head_dim` each) to append to the cache. With a `helper`, it computes half
/// the rows of each product.
pub fn decode_qkv(
    x: &[f32],
    t: usize,
    weights: &LayerTensors,
    dims: &LayerDims,
    cos: &[f32],
    sin: &[f32],
    helper: Option<&DecodeHelper>,
) -> Result<(Vec<f32>, Vec<f32>, Vec<f32>)> {
    let (qw, kvw, hd) = (dims.qw(), dims.kvw(), dims.head_dim);
    if t == 0 || x.len() != t * dims.d || cos.len() != t * hd / 2 || sin.len() != cos.len() {
        candle_core::bail!(
            "decoding step: {} values and tables of {} for {t} tokens of {dims:?}",
            x.len(),
            cos.len()
        );
    }
    with_slices(&weights[..4], |w| {
        let (a, _) = rms_forward(x, w[0], dims.d, dims.eps);
        let mut q = shared_matvecs(helper, weights[1], w[1], &a, t);
        let mut k = shared_matvecs(helper, weights[2], w[2], &a, t);
        let v = shared_matvecs(helper, weights[3], w[3], &a, t);
        rope_in_place(&mut q, qw, dims.heads, hd, t, cos, sin, false);
        rope_in_place(&mut k, kvw, dims.kv_heads, hd, t, cos, sin, false);
        Ok((q, k, v))
    })
}

/// The second half of a layer's decoding step: attention of the `t` new tokens' queries `q`
/// over the cached keys and values (`1 x kv_heads x len x head_dim` views whose last `t`
/// positions are the new tokens'; each token sees the cache and the new tokens up to itself),
/// then the output projection, the MLP and both residuals. Returns the layer's output
/// (`t x d` values).
pub fn decode_rest(
    x: &[f32],
    q: &[f32],
    weights: &LayerTensors,
    dims: &LayerDims,
    keys: &Tensor,
    values: &Tensor,
    helper: Option<&DecodeHelper>,
) -> Result<Vec<f32>> {
    let (d, hd) = (dims.d, dims.head_dim);
    let (qw, rep) = (dims.qw(), dims.heads / dims.kv_heads);
    let t = x.len() / d;
    let (_, kvh, len, _) = keys.dims4()?;
    let (ks, kl) = keys.storage_and_layout();
    let (vs, vl) = values.storage_and_layout();
    let (
        candle_core::Storage::Cpu(candle_core::CpuStorage::F32(kd)),
        candle_core::Storage::Cpu(candle_core::CpuStorage::F32(vd)),
    ) = (&*ks, &*vs)
    else {
        candle_core::bail!("the decoding step reads an f32 CPU cache only");
    };
    let (kst, vst) = (kl.stride(), vl.stride());
    if kvh != dims.kv_heads
        || kst[3] != 1
        || vst[3] != 1
        || kst[2] != hd
        || vst[2] != hd
        || t == 0
        || x.len() != t * d
        || q.len() != t * qw
        || len < t
    {
        candle_core::bail!(
            "decoding step: a cache of {:?} for {t} tokens of {dims:?}",
            keys.dims()
        );
    }
    let scale = 1.0 / (hd as f32).sqrt();
    let mut y = vec![0f32; t * qw];
    let mut p = vec![0f32; len];
    for (i, (yi, qi)) in y.chunks_exact_mut(qw).zip(q.chunks_exact(qw)).enumerate() {
        let visible = len - t + i + 1;
        for (h, yh) in yi.chunks_exact_mut(hd).enumerate() {
            let j = h / rep;
            let k0 = kl.start_offset() + j * kst[1];
            let v0 = vl.start_offset() + j * vst[1];
            let (Some(kb), Some(vb)) =
                (kd.get(k0..k0 + visible * hd), vd.get(v0..v0 + visible * hd))
            else {
                candle_core::bail!("decoding step: cache out of bounds");
            };
            simd256(Attend {
                q: &qi[h * hd..(h + 1) * hd],
                keys: kb,
                values: vb,
                p: &mut p[..visible],
                y: yh,
                scale,
            });
        }
    }
    drop((ks, vs));
    with_slices(&weights[4..], |w| {
        let mut h = shared_matvecs(helper, weights[4], w[0], &y, t);
        h.iter_mut().zip(x).for_each(|(h, x)| *h += x);
        let (c, _) = rms_forward(&h, w[1], d, dims.eps);
        let mut g = shared_matvecs(helper, weights[6], w[2], &c, t);
        let u = shared_matvecs(helper, weights[7], w[3], &c, t);
        g.iter_mut()
            .zip(&u)
            .for_each(|(g, u)| *g = *g * sigmoid(*g) * u);
        let mut out = shared_matvecs(helper, weights[8], w[4], &g, t);
        out.iter_mut().zip(&h).for_each(|(o, h)| *o += h);
        Ok(out)
    })
}
