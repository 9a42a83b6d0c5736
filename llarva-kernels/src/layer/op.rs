//! The training op: a whole decoder layer's forward pass ([`forward`]), which keeps what the
//! backward pass needs, its hand-written backward pass ([`backward`]), and the candle op that
//! joins them ([`decoder_layer`]). The prefill reuses the forward pass; the decoding step does
//! not (it reads a cache instead).
use candle_core::{CpuStorage, CustomOp2, Layout, Result, Shape, Tensor};
use gemm::Parallelism;
use rayon::prelude::*;

use super::gemm::{matmul, threads, Mat};
use super::kernels::{
    rms_backward, rms_forward, rope_in_place, simd, SoftmaxBackRows, SoftmaxRows, SwigluBackRows,
    SwigluRows, ROW_CHUNK,
};
use super::scratch::{give, take};
use super::{check, LayerDims, Weights};
use crate::fused::Kept;
use crate::softmax::f32_slice;

/// Copies per-head blocks (`batch x heads x t x hd`) into columns `col..col + heads * hd` of
/// rows of stride `stride` (`batch * t` rows).
pub(super) fn heads_to_rows(
    blocks: &[f32],
    out: &mut [f32],
    stride: usize,
    col: usize,
    heads: usize,
    t: usize,
    hd: usize,
) {
    out.par_chunks_mut(stride * t)
        .zip(blocks.par_chunks(heads * t * hd))
        .for_each(|(rows, bl)| {
            for h in 0..heads {
                for i in 0..t {
                    let src = &bl[(h * t + i) * hd..(h * t + i + 1) * hd];
                    let at = i * stride + col + h * hd;
                    rows[at..at + hd].copy_from_slice(src);
                }
            }
        });
}

/// Query rows per block of the causal attention: block `i` reads keys `0..(i + 1) * QB` only,
/// so the products skip most of the masked half.
pub(super) const QB: usize = 64;

/// The query blocks of `t` positions: `(first row, rows, visible keys)`.
pub(super) fn query_blocks(t: usize) -> impl Iterator<Item = (usize, usize, usize)> {
    (0..t.div_ceil(QB)).map(move |i| {
        let r0 = i * QB;
        let rows = QB.min(t - r0);
        (r0, rows, r0 + rows)
    })
}

/// One head's forward attention: `p` (`t x t`) gets the causal probabilities, `y` (`t x hd`)
/// the output.
pub(super) fn head_forward(p: &mut [f32], y: &mut [f32], q: Mat, k: Mat, v: Mat, scale: f32) {
    let (t, hd) = (q.rows, q.cols);
    for (r0, rows, keys) in query_blocks(t) {
        let qb = Mat::block(&q.data[r0 * q.rs..], rows, hd, q.rs);
        let kb = Mat::block(k.data, keys, hd, k.rs);
        matmul(&mut p[r0 * t..], t, qb, kb.t(), false, Parallelism::None);
        simd(SoftmaxRows {
            rows: &mut p[r0 * t..(r0 + rows) * t],
            stride: t,
            visible: r0 + 1,
            causal: true,
            scale,
        });
        let pb = Mat::block(&p[r0 * t..], rows, keys, t);
        let vb = Mat::block(v.data, keys, hd, v.rs);
        matmul(&mut y[r0 * hd..], hd, pb, vb, false, Parallelism::None);
    }
}

/// One head's backward attention. `dy` is the output's gradient; `dq` (`t x hd`) is written,
/// `dk` and `dv` (`t x hd`) are accumulated into (`accumulate`) or written. `ds` is scratch of
/// `t x t`.
#[allow(clippy::too_many_arguments)]
pub(super) fn head_backward(
    p: &[f32],
    dy: Mat,
    q: Mat,
    k: Mat,
    v: Mat,
    dq: &mut [f32],
    dk: &mut [f32],
    dv: &mut [f32],
    ds: &mut [f32],
    accumulate: bool,
    scale: f32,
) {
    let (t, hd) = (q.rows, q.cols);
    if !accumulate {
        dk.iter_mut().for_each(|x| *x = 0.0);
        dv.iter_mut().for_each(|x| *x = 0.0);
    }
    for (r0, rows, keys) in query_blocks(t) {
        let pb = Mat::block(&p[r0 * t..], rows, keys, t);
        let dyb = Mat::block(&dy.data[r0 * dy.rs..], rows, hd, dy.rs);
        let qb = Mat::block(&q.data[r0 * q.rs..], rows, hd, q.rs);
        let kb = Mat::block(k.data, keys, hd, k.rs);
        let vb = Mat::block(v.data, keys, hd, v.rs);
        // dv[..keys] += p_b^T dy_b; ds_b = p_b (dy_b v^T - rowsum(.. p_b)) scale.
        matmul(dv, hd, pb.t(), dyb, true, Parallelism::None);
        matmul(ds, keys, dyb, vb.t(), false, Parallelism::None);
        simd(SoftmaxBackRows {
            ds: &mut ds[..rows * keys],
            p: &p[r0 * t..],
            keys,
            stride: t,
            scale,
        });
        let dsb = Mat::rows(&ds[..rows * keys], rows, keys);
        matmul(&mut dq[r0 * hd..], hd, dsb, kb, false, Parallelism::None);
        matmul(dk, hd, dsb.t(), qb, true, Parallelism::None);
    }
}

/// What the forward pass keeps for the backward pass (its buffers go back to [`give`] when
/// dropped).
#[derive(Debug)]
pub(super) struct Saved {
    /// Normed input, `n x d`.
    pub(super) a: Vec<f32>,
    /// 1 / rms of the input rows.
    pub(super) s1: Vec<f32>,
    /// Rotated queries, rotated keys and values side by side, `n x (qw + 2 kvw)`.
    pub(super) qkv: Vec<f32>,
    /// Attention probabilities, `batch x heads x t x t`.
    pub(super) p: Vec<f32>,
    /// Attention output before `o_proj`, `n x qw`.
    pub(super) y: Vec<f32>,
    /// The residual stream after attention, `n x d`, its 1 / rms and its normed version.
    pub(super) h: Vec<f32>,
    pub(super) s2: Vec<f32>,
    pub(super) c: Vec<f32>,
    /// Gate and up projections side by side, `n x 2 ffn`, and `silu(gate) * up`, `n x ffn`.
    pub(super) gu: Vec<f32>,
    pub(super) m: Vec<f32>,
}

impl Drop for Saved {
    fn drop(&mut self) {
        for v in [
            &mut self.a,
            &mut self.s1,
            &mut self.qkv,
            &mut self.p,
            &mut self.y,
            &mut self.h,
            &mut self.s2,
            &mut self.c,
            &mut self.gu,
            &mut self.m,
        ] {
            give(std::mem::take(v));
        }
    }
}

/// The layer's forward pass over `batch` sequences of `t` positions (`x`: `batch * t x d`).
pub(super) fn forward(
    x: &[f32],
    w: &Weights,
    dims: &LayerDims,
    t: usize,
    cos: &[f32],
    sin: &[f32],
) -> Result<(Vec<f32>, Saved)> {
    let LayerDims {
        d,
        heads,
        kv_heads,
        head_dim: hd,
        ffn: f,
        eps,
    } = *dims;
    let (qw, kvw) = (dims.qw(), dims.kvw());
    let w3 = qw + 2 * kvw;
    let n = x.len() / d;
    if !n.is_multiple_of(t) || !x.len().is_multiple_of(d) {
        candle_core::bail!(
            "decoder layer: {} values for rows of {d} in sequences of {t}",
            x.len()
        );
    }
    let batch = n / t;
    let rep = heads / kv_heads;
    let par = threads();
    let scale = 1.0 / (hd as f32).sqrt();

    let (a, s1) = rms_forward(x, w.ln1, d, eps);
    // q, k and v side by side in one buffer (rows of `w3`), gate and up likewise.
    let mut qkv = take(n * w3);
    let am = Mat::rows(&a, n, d);
    match w.wqkv {
        Some(wqkv) => matmul(&mut qkv, w3, am, Mat::rows(wqkv, w3, d).t(), false, par),
        None => {
            for (col, wm, rows) in [(0, w.wq, qw), (qw, w.wk, kvw), (qw + kvw, w.wv, kvw)] {
                let wm = Mat::rows(wm, rows, d).t();
                matmul(&mut qkv[col..], w3, am, wm, false, par);
            }
        }
    }
    rope_in_place(&mut qkv, w3, heads + kv_heads, hd, t, cos, sin, false);

    // One task per (sequence, query head).
    let mut p = take(batch * heads * t * t);
    let mut y_heads = take(batch * heads * t * hd);
    p.par_chunks_mut(t * t)
        .zip(y_heads.par_chunks_mut(t * hd))
        .enumerate()
        .for_each(|(task, (ps, ys))| {
            let (bi, h) = (task / heads, task % heads);
            let j = h / rep;
            let rows = &qkv[bi * t * w3..];
            let qb = Mat::block(&rows[h * hd..], t, hd, w3);
            let kb = Mat::block(&rows[qw + j * hd..], t, hd, w3);
            let vb = Mat::block(&rows[qw + kvw + j * hd..], t, hd, w3);
            head_forward(ps, ys, qb, kb, vb, scale);
        });
    let mut y = take(n * qw);
    heads_to_rows(&y_heads, &mut y, qw, 0, heads, t, hd);
    give(y_heads);

    let mut h = take(n * d);
    h.copy_from_slice(x);
    matmul(
        &mut h,
        d,
        Mat::rows(&y, n, qw),
        Mat::rows(w.wo, d, qw).t(),
        true,
        par,
    );
    let (c, s2) = rms_forward(&h, w.ln2, d, eps);
    let mut gu = take(n * 2 * f);
    let cm = Mat::rows(&c, n, d);
    match w.wgu {
        Some(wgu) => matmul(&mut gu, 2 * f, cm, Mat::rows(wgu, 2 * f, d).t(), false, par),
        None => {
            for (col, wm) in [(0, w.wg), (f, w.wu)] {
                let wm = Mat::rows(wm, f, d).t();
                matmul(&mut gu[col..], 2 * f, cm, wm, false, par);
            }
        }
    }
    let mut m = take(n * f);
    m.par_chunks_mut(f * ROW_CHUNK)
        .zip(gu.par_chunks(2 * f * ROW_CHUNK))
        .for_each(|(m, gu)| simd(SwigluRows { m, gu, f }));
    let mut out = h.clone();
    matmul(
        &mut out,
        d,
        Mat::rows(&m, n, f),
        Mat::rows(w.wd, d, f).t(),
        true,
        par,
    );
    let saved = Saved {
        a,
        s1,
        qkv,
        p,
        y,
        h,
        s2,
        c,
        gu,
        m,
    };
    Ok((out, saved))
}

/// The backward pass: the input's gradient and the packed weights' gradient.
#[allow(clippy::too_many_arguments)]
pub(super) fn backward(
    x: &[f32],
    packed: &[f32],
    dims: &LayerDims,
    t: usize,
    cos: &[f32],
    sin: &[f32],
    sv: &Saved,
    dout: &[f32],
) -> Result<(Vec<f32>, Vec<f32>)> {
    let w = Weights::split(packed, dims)?;
    let LayerDims {
        d,
        heads,
        kv_heads,
        head_dim: hd,
        ffn: f,
        ..
    } = *dims;
    let (qw, kvw) = (dims.qw(), dims.kvw());
    let w3 = qw + 2 * kvw;
    let n = x.len() / d;
    let batch = n / t;
    let rep = heads / kv_heads;
    let par = threads();
    let scale = 1.0 / (hd as f32).sqrt();
    let (s_q, s_gu) = dims.offsets();
    let wqkv = &packed[s_q..s_q + w3 * d];
    let wgu = &packed[s_gu..s_gu + 2 * f * d];
    let mut dpacked = vec![0f32; dims.packed_len()];
    let doutm = Mat::rows(dout, n, d);

    // MLP: out = h + down(silu(g) * u).
    let s_d = s_gu + 2 * f * d;
    matmul(
        &mut dpacked[s_d..],
        f,
        doutm.t(),
        Mat::rows(&sv.m, n, f),
        false,
        par,
    );
    let mut dm = take(n * f);
    matmul(&mut dm, f, doutm, Mat::rows(w.wd, d, f), false, par);
    let mut dgu = take(n * 2 * f);
    dgu.par_chunks_mut(2 * f * ROW_CHUNK)
        .zip(dm.par_chunks(f * ROW_CHUNK))
        .zip(sv.gu.par_chunks(2 * f * ROW_CHUNK))
        .for_each(|((dgu, dm), gu)| simd(SwigluBackRows { dgu, dm, gu, f }));
    give(dm);
    let dgum = Mat::rows(&dgu, n, 2 * f);
    matmul(
        &mut dpacked[s_gu..],
        d,
        dgum.t(),
        Mat::rows(&sv.c, n, d),
        false,
        par,
    );
    let mut dc = take(n * d);
    matmul(&mut dc, d, dgum, Mat::rows(wgu, 2 * f, d), false, par);
    give(dgu);
    let mut dh = dout.to_vec();
    let g2 = rms_backward(&sv.h, &sv.s2, w.ln2, &dc, &mut dh, d);
    give(dc);

    // Attention: h = x + o(attention(rope(q), rope(k), v)).
    let dhm = Mat::rows(&dh, n, d);
    let s_o = s_q + w3 * d;
    matmul(
        &mut dpacked[s_o..],
        qw,
        dhm.t(),
        Mat::rows(&sv.y, n, qw),
        false,
        par,
    );
    let mut dy = take(n * qw);
    matmul(&mut dy, qw, dhm, Mat::rows(w.wo, d, qw), false, par);
    // One task per (sequence, key head) and its `rep` query heads: dq blocks for those heads,
    // dk and dv blocks accumulated over them.
    let mut dq_heads = take(batch * heads * t * hd);
    let mut dk_heads = take(batch * kv_heads * t * hd);
    let mut dv_heads = take(batch * kv_heads * t * hd);
    dq_heads
        .par_chunks_mut(rep * t * hd)
        .zip(dk_heads.par_chunks_mut(t * hd))
        .zip(dv_heads.par_chunks_mut(t * hd))
        .enumerate()
        .for_each(|(task, ((dqs, dks), dvs))| {
            let (bi, j) = (task / kv_heads, task % kv_heads);
            let rows = &sv.qkv[bi * t * w3..];
            let kb = Mat::block(&rows[qw + j * hd..], t, hd, w3);
            let vb = Mat::block(&rows[qw + kvw + j * hd..], t, hd, w3);
            let mut ds = vec![0f32; QB.min(t) * t];
            for r in 0..rep {
                let h = j * rep + r;
                let ps = &sv.p[(bi * heads + h) * t * t..(bi * heads + h + 1) * t * t];
                let dyb = Mat::block(&dy[bi * t * qw + h * hd..], t, hd, qw);
                let qb = Mat::block(&rows[h * hd..], t, hd, w3);
                head_backward(
                    ps,
                    dyb,
                    qb,
                    kb,
                    vb,
                    &mut dqs[r * t * hd..(r + 1) * t * hd],
                    dks,
                    dvs,
                    &mut ds,
                    r > 0,
                    scale,
                );
            }
        });
    give(dy);
    let mut dqkv = take(n * w3);
    heads_to_rows(&dq_heads, &mut dqkv, w3, 0, heads, t, hd);
    heads_to_rows(&dk_heads, &mut dqkv, w3, qw, kv_heads, t, hd);
    heads_to_rows(&dv_heads, &mut dqkv, w3, qw + kvw, kv_heads, t, hd);
    give(dq_heads);
    give(dk_heads);
    give(dv_heads);
    rope_in_place(&mut dqkv, w3, heads + kv_heads, hd, t, cos, sin, true);
    let dqkvm = Mat::rows(&dqkv, n, w3);
    matmul(
        &mut dpacked[s_q..],
        d,
        dqkvm.t(),
        Mat::rows(&sv.a, n, d),
        false,
        par,
    );
    let mut da = take(n * d);
    matmul(&mut da, d, dqkvm, Mat::rows(wqkv, w3, d), false, par);
    give(dqkv);
    let mut dx = dh;
    let g1 = rms_backward(x, &sv.s1, w.ln1, &da, &mut dx, d);
    give(da);
    dpacked[..d].copy_from_slice(&g1);
    dpacked[s_gu - d..s_gu].copy_from_slice(&g2);
    Ok((dx, dpacked))
}

/// One decoder layer over `x` (`batch x t x d`, positions `0..t`) with its weights packed in
/// the order of [`LayerDims::sizes`]; `cos` and `sin` are the rotary tables of those positions
/// (`t x head_dim / 2`). Differentiable in `x` and in `packed`.
pub fn decoder_layer(
    x: &Tensor,
    packed: &Tensor,
    dims: LayerDims,
    cos: &Tensor,
    sin: &Tensor,
) -> Result<Tensor> {
    let (_, t, d) = x.dims3()?;
    check(&dims, t, d, cos, sin)?;
    let op = LayerOp {
        dims,
        t,
        cos: cos.flatten_all()?.to_vec1()?,
        sin: sin.flatten_all()?.to_vec1()?,
        saved: Kept::new(),
    };
    x.contiguous()?.apply_op2(&packed.contiguous()?, op)
}

pub(super) struct LayerOp {
    pub(super) dims: LayerDims,
    pub(super) t: usize,
    pub(super) cos: Vec<f32>,
    pub(super) sin: Vec<f32>,
    /// The activations of the forward pass.
    pub(super) saved: Kept<Saved>,
}

pub(super) fn tensor_values(t: &Tensor) -> Result<Vec<f32>> {
    t.detach().flatten_all()?.to_vec1::<f32>()
}

impl CustomOp2 for LayerOp {
    fn name(&self) -> &'static str {
        "fused-decoder-layer"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let x = f32_slice(s1, l1, self.name())?;
        let packed = f32_slice(s2, l2, self.name())?;
        let w = Weights::split(packed, &self.dims)?;
        let (out, saved) = forward(x, &w, &self.dims, self.t, &self.cos, &self.sin)?;
        self.saved.keep(saved);
        Ok((CpuStorage::F32(out), l1.shape().clone()))
    }

    fn bwd(
        &self,
        x: &Tensor,
        packed: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let saved = self.saved.get(self.name())?;
        let xs = tensor_values(x)?;
        let ps = tensor_values(packed)?;
        let dout = tensor_values(grad)?;
        let (dx, dpacked) = backward(
            &xs, &ps, &self.dims, self.t, &self.cos, &self.sin, &saved, &dout,
        )?;
        Ok((
            Some(Tensor::from_vec(dx, x.shape(), x.device())?),
            Some(Tensor::from_vec(dpacked, packed.shape(), packed.device())?),
        ))
    }
}
