//! Fused CPU kernels with their own backward passes: causal or full attention (scores, mask,
//! numerically stable softmax and weighted sum in one op), RMSNorm, rotary position
//! embeddings, the MLP activations and Llama's SwiGLU gate, as candle custom ops.
//!
//! candle's own fused `rms_norm`, `softmax_last_dim` and `rope` have no backward pass, so a
//! decoder that trains had to be built from separate ops, which make many passes over every
//! activation (see DESIGN.md). Each op here makes one pass forward and one or two backward, and
//! keeps the plain-op version as its reference ([`Kernels::Reference`]): the tests check values
//! and gradients of one against the other and against finite differences.
//!
//! The matrix products inside [`attention`] run on candle's own `gemm` (parallel over the
//! machine's cores); the softmax, norms and rotations are plain loops over f32 slices.
use std::sync::{Arc, Mutex};

use candle_core::{CpuStorage, CustomOp1, CustomOp2, CustomOp3, Layout, Result, Shape, Tensor};
use serde::{Deserialize, Serialize};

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

use crate::layers::Activation;
use crate::softmax::{f32_slice, SoftmaxBackward};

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

// ---------------------------------------------------------------------------------------------
// RMSNorm

/// RMSNorm over the last dimension, `x / sqrt(mean(x^2) + eps) * weight`, as one op with a
/// backward pass for `x` and `weight`.
///
/// ```
/// use candle_core::{Device, Tensor};
/// let x = Tensor::new(&[[3f32, 4.0]], &Device::Cpu)?;
/// let w = Tensor::new(&[1f32, 2.0], &Device::Cpu)?;
/// let y = llarva_model::fused::rms_norm(&x, &w, 0.0)?.to_vec2::<f32>()?;
/// let r = (12.5f32).sqrt();
/// assert!((y[0][0] - 3.0 / r).abs() < 1e-6 && (y[0][1] - 8.0 / r).abs() < 1e-6);
/// # Ok::<(), candle_core::Error>(())
/// ```
///
/// # Errors
/// When the inputs are not f32 or the last dimension is not the weight's size.
pub fn rms_norm(x: &Tensor, weight: &Tensor, eps: f32) -> Result<Tensor> {
    let n = x.dim(candle_core::D::Minus1)?;
    if weight.dims1()? != n {
        candle_core::bail!("rms_norm: weight of {} for rows of {n}", weight.dims1()?);
    }
    x.contiguous()?
        .apply_op2(&weight.contiguous()?, RmsNormOp { eps })
}

#[derive(Debug, Clone, Copy)]
struct RmsNormOp {
    eps: f32,
}

fn inv_rms(row: &[f32], eps: f32) -> f32 {
    let ss: f32 = row.iter().map(|v| v * v).sum();
    1.0 / (ss / row.len() as f32 + eps).sqrt()
}

impl CustomOp2 for RmsNormOp {
    fn name(&self) -> &'static str {
        "fused-rms-norm"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let x = f32_slice(s1, l1, self.name())?;
        let w = f32_slice(s2, l2, self.name())?;
        let n = w.len().max(1);
        let mut y = vec![0f32; x.len()];
        for (xs, ys) in x.chunks_exact(n).zip(y.chunks_exact_mut(n)) {
            let r = inv_rms(xs, self.eps);
            for ((y, &x), &w) in ys.iter_mut().zip(xs).zip(w) {
                *y = x * r * w;
            }
        }
        Ok((CpuStorage::F32(y), l1.shape().clone()))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let n = w.dims1()?;
        let packed =
            x.apply_op3_no_bwd(w, &grad.contiguous()?, &RmsNormBackward { eps: self.eps })?;
        let rows = x.elem_count() / n.max(1);
        let dx = packed.narrow(0, 0, rows * n)?.reshape(x.shape())?;
        let dw = packed.narrow(0, rows * n, n)?;
        Ok((Some(dx), Some(dw)))
    }
}

/// `(x, w, dy)` to `[dx (flattened), dw]` in one buffer.
#[derive(Debug, Clone, Copy)]
struct RmsNormBackward {
    eps: f32,
}

impl CustomOp3 for RmsNormBackward {
    fn name(&self) -> &'static str {
        "fused-rms-norm-backward"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let x = f32_slice(s1, l1, self.name())?;
        let w = f32_slice(s2, l2, self.name())?;
        let dy = f32_slice(s3, l3, self.name())?;
        let n = w.len().max(1);
        let mut out = vec![0f32; x.len() + n];
        let (dx, dw) = out.split_at_mut(x.len());
        for ((xs, gs), ds) in x
            .chunks_exact(n)
            .zip(dy.chunks_exact(n))
            .zip(dx.chunks_exact_mut(n))
        {
            let r = inv_rms(xs, self.eps);
            // d/dx of x r w: r (dy w) - x r^3 / n * sum(dy w x).
            let dot: f32 = xs.iter().zip(gs).zip(w).map(|((x, g), w)| x * g * w).sum();
            let c = r * r * r * dot / n as f32;
            for (((d, &x), &g), (&w, dw)) in ds
                .iter_mut()
                .zip(xs)
                .zip(gs)
                .zip(w.iter().zip(dw.iter_mut()))
            {
                *d = r * g * w - c * x;
                *dw += g * x * r;
            }
        }
        Ok((CpuStorage::F32(out), Shape::from(x.len() + n)))
    }
}

// ---------------------------------------------------------------------------------------------
// RoPE

/// Rotary position embeddings in Llama's half-split layout, as candle's `rope_slow`:
/// `x` is `batch x heads x seq x head_dim`, `cos` and `sin` are `seq x head_dim / 2`. One op
/// with a backward pass for `x` (the tables are constants).
///
/// # Errors
/// When the inputs are not f32 or the shapes do not fit.
pub fn rope(x: &Tensor, cos: &Tensor, sin: &Tensor) -> Result<Tensor> {
    let (_, _, t, d) = x.dims4()?;
    if d % 2 != 0 || cos.dims2()? != (t, d / 2) || sin.dims2()? != (t, d / 2) {
        candle_core::bail!(
            "rope: tables {:?} and {:?} for x {:?}",
            cos.dims(),
            sin.dims(),
            x.dims()
        );
    }
    x.contiguous()?.apply_op3(
        &cos.contiguous()?,
        &sin.contiguous()?,
        RopeOp { inverse: false },
    )
}

#[derive(Debug, Clone, Copy)]
struct RopeOp {
    /// Rotate by minus the angle (the backward pass).
    inverse: bool,
}

impl CustomOp3 for RopeOp {
    fn name(&self) -> &'static str {
        "fused-rope"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let x = f32_slice(s1, l1, self.name())?;
        let cos = f32_slice(s2, l2, self.name())?;
        let sin = f32_slice(s3, l3, self.name())?;
        let dims = l1.shape().dims();
        let (t, d) = (dims[2], dims[3]);
        let half = d / 2;
        let sign = if self.inverse { -1f32 } else { 1.0 };
        let mut y = vec![0f32; x.len()];
        for (row, (xs, ys)) in x.chunks_exact(d).zip(y.chunks_exact_mut(d)).enumerate() {
            let pos = row % t;
            let (c, s) = (
                &cos[pos * half..(pos + 1) * half],
                &sin[pos * half..(pos + 1) * half],
            );
            let (x1, x2) = xs.split_at(half);
            let (y1, y2) = ys.split_at_mut(half);
            for i in 0..half {
                let si = sign * s[i];
                y1[i] = x1[i] * c[i] - x2[i] * si;
                y2[i] = x2[i] * c[i] + x1[i] * si;
            }
        }
        Ok((CpuStorage::F32(y), l1.shape().clone()))
    }

    fn bwd(
        &self,
        _x: &Tensor,
        cos: &Tensor,
        sin: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        // The rotation's transpose is the rotation by minus the angle.
        let dx = grad.contiguous()?.apply_op3_no_bwd(
            cos,
            sin,
            &RopeOp {
                inverse: !self.inverse,
            },
        )?;
        Ok((Some(dx), None, None))
    }
}

// ---------------------------------------------------------------------------------------------
// Attention

/// `softmax(scale * q k^T + mask) v` as one op with its own backward pass, for grouped-query
/// attention: `q` is `batch x heads x t x head_dim`, `k` and `v` are `batch x kv_heads x kv x
/// head_dim` with `heads` a multiple of `kv_heads` (query head `j * rep + r` reads key head
/// `j`, Hugging Face's `repeat_kv` order). With `causal`, the queries are the last `t` of the
/// `kv` positions and query `i` sees keys `0..=kv - t + i`; otherwise every key. Returns
/// `batch x heads x t x head_dim`.
///
/// The forward pass keeps the probabilities for the backward pass (`batch x heads x t x kv`
/// floats per call), which computes `dv = p^T do`, `dp = do v^T`, `ds = scale p (dp -
/// rowsum(dp p))`, `dq = ds k`, `dk = ds^T q`.
///
/// ```
/// use candle_core::{Device, Tensor};
/// let dev = Device::Cpu;
/// let q = Tensor::randn(0f32, 1.0, (1, 2, 3, 4), &dev)?;
/// let k = Tensor::randn(0f32, 1.0, (1, 1, 3, 4), &dev)?;
/// let v = Tensor::randn(0f32, 1.0, (1, 1, 3, 4), &dev)?;
/// let y = llarva_model::fused::attention(&q, &k, &v, 0.5, true)?;
/// assert_eq!(y.dims(), &[1, 2, 3, 4]);
/// // The first query sees the first key only: its output is v's first row.
/// let first = y.get(0)?.get(0)?.get(0)?.to_vec1::<f32>()?;
/// assert_eq!(first, v.get(0)?.get(0)?.get(0)?.to_vec1::<f32>()?);
/// # Ok::<(), candle_core::Error>(())
/// ```
///
/// # Errors
/// When the inputs are not f32, the shapes do not fit, or `t > kv` with `causal`.
pub fn attention(q: &Tensor, k: &Tensor, v: &Tensor, scale: f64, causal: bool) -> Result<Tensor> {
    let (b, h, t, d) = q.dims4()?;
    let (kb, kvh, kv, kd) = k.dims4()?;
    if kb != b || kd != d || v.dims4()? != (b, kvh, kv, d) || kvh == 0 || h % kvh != 0 {
        candle_core::bail!(
            "attention: q {:?}, k {:?}, v {:?} do not fit",
            q.dims(),
            k.dims(),
            v.dims()
        );
    }
    if causal && t > kv {
        candle_core::bail!("causal attention with {t} queries over {kv} keys");
    }
    q.contiguous()?.apply_op3(
        &row_contiguous(k)?,
        &row_contiguous(v)?,
        AttentionOp {
            scale: scale as f32,
            causal,
            probs: Arc::new(Kept::new()),
        },
    )
}

#[derive(Debug, Clone)]
struct AttentionOp {
    scale: f32,
    causal: bool,
    /// The probabilities of the forward pass, `(batch * kv_heads) x (rep * t) x kv`.
    probs: Arc<Kept<Tensor>>,
}

/// `softmax(scale * s)` per row of `kv` in place, rows cycling through `t` queries when
/// causal.
fn softmax_rows(s: &mut [f32], kv: usize, t: usize, causal: bool, scale: f32) {
    for (row, ys) in s.chunks_exact_mut(kv).enumerate() {
        let visible = if causal { kv - t + 1 + row % t } else { kv };
        let (ys, masked) = ys.split_at_mut(visible);
        masked.iter_mut().for_each(|y| *y = 0.0);
        let max = ys.iter().fold(f32::NEG_INFINITY, |m, &v| m.max(v));
        let mut sum = 0f32;
        for y in ys.iter_mut() {
            *y = ((*y - max) * scale).exp();
            sum += *y;
        }
        let inv = if sum > 0.0 { 1.0 / sum } else { 0.0 };
        ys.iter_mut().for_each(|y| *y *= inv);
    }
}

/// Problems up to this many multiply-adds per (batch, key head) run as plain loops.
const SMALL_ATTENTION: usize = 1 << 15;

/// The `batch * kv_heads` blocks of `kv x head_dim` contiguous values of a key or value
/// tensor: contiguous, or a view of the first positions of a longer buffer (a KV cache).
fn blocks<'a>(storage: &'a CpuStorage, layout: &Layout, op: &str) -> Result<Vec<&'a [f32]>> {
    let CpuStorage::F32(data) = storage else {
        candle_core::bail!("{op} supports f32 only");
    };
    let dims = layout.shape().dims();
    let stride = layout.stride();
    if dims.len() != 4 || stride[3] != 1 || (dims[2] > 1 && stride[2] != dims[3]) {
        candle_core::bail!("{op}: keys and values need contiguous rows");
    }
    let (b, h, kv, d) = (dims[0], dims[1], dims[2], dims[3]);
    let start = layout.start_offset();
    let mut out = Vec::with_capacity(b * h);
    for i in 0..b {
        for j in 0..h {
            let at = start + i * stride[0] + j * stride[1];
            let block = data
                .get(at..at + kv * d)
                .ok_or_else(|| candle_core::Error::Msg(format!("{op}: bad layout")))?;
            out.push(block);
        }
    }
    Ok(out)
}

/// `t` as attention reads it: as is when its rows of the last dimension are contiguous (a
/// KV-cache view), else a contiguous copy.
fn row_contiguous(t: &Tensor) -> Result<Tensor> {
    let stride = t.stride();
    let dims = t.dims();
    if t.rank() == 4 && stride[3] == 1 && (dims[2] <= 1 || stride[2] == dims[3]) {
        Ok(t.clone())
    } else {
        t.contiguous()
    }
}

impl CustomOp3 for AttentionOp {
    fn name(&self) -> &'static str {
        "fused-attention"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let q = f32_slice(s1, l1, self.name())?;
        let (kb, vb) = (blocks(s2, l2, self.name())?, blocks(s3, l3, self.name())?);
        let qd = l1.shape().dims();
        let kd = l2.shape().dims();
        let (b, h, t, d) = (qd[0], qd[1], qd[2], qd[3]);
        let (kvh, kv) = (kd[1], kd[2]);
        let groups = b * kvh;
        let rows = (h / kvh) * t;
        let dev = candle_core::Device::Cpu;
        let (p, y) = if rows * kv * d <= SMALL_ATTENTION {
            // Few queries (decoding): plain loops straight over the (cached) keys and values.
            let mut p = vec![0f32; groups * rows * kv];
            let mut y = vec![0f32; groups * rows * d];
            for g in 0..groups {
                let (ks, vs) = (kb[g], vb[g]);
                let ps = &mut p[g * rows * kv..(g + 1) * rows * kv];
                for (r, scores) in ps.chunks_exact_mut(kv).enumerate() {
                    let qr = &q[(g * rows + r) * d..(g * rows + r + 1) * d];
                    for (s, kr) in scores.iter_mut().zip(ks.chunks_exact(d)) {
                        *s = qr.iter().zip(kr).map(|(a, b)| a * b).sum();
                    }
                }
                softmax_rows(ps, kv, t, self.causal, self.scale);
                let ys = &mut y[g * rows * d..(g + 1) * rows * d];
                for (probs, yr) in ps.chunks_exact(kv).zip(ys.chunks_exact_mut(d)) {
                    for (&pj, vr) in probs.iter().zip(vs.chunks_exact(d)) {
                        if pj != 0.0 {
                            yr.iter_mut().zip(vr).for_each(|(y, v)| *y += pj * v);
                        }
                    }
                }
            }
            (Tensor::from_vec(p, (groups, rows, kv), &dev)?, y)
        } else {
            // The `rep` query heads of a key head are consecutive: one (rep * t) x d block each.
            let qt = Tensor::from_slice(q, (groups, rows, d), &dev)?;
            let kt = Tensor::from_vec(kb.concat(), (groups, kv, d), &dev)?;
            let vt = Tensor::from_vec(vb.concat(), (groups, kv, d), &dev)?;
            let scores = qt.matmul(&kt.t()?)?;
            let mut p = values(&scores)?;
            drop(scores);
            softmax_rows(&mut p, kv, t, self.causal, self.scale);
            let p = Tensor::from_vec(p, (groups, rows, kv), &dev)?;
            let y = values(&p.matmul(&vt)?)?;
            (p, y)
        };
        self.probs.keep(p);
        Ok((CpuStorage::F32(y), l1.shape().clone()))
    }

    fn bwd(
        &self,
        q: &Tensor,
        k: &Tensor,
        v: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let p = self.probs.get(self.name())?;
        let (groups, rows, kv) = p.dims3()?;
        let d = q.dim(3)?;
        let qg = q.detach().reshape((groups, rows, d))?;
        let kg = k.detach().contiguous()?.reshape((groups, kv, d))?;
        let vg = v.detach().contiguous()?.reshape((groups, kv, d))?;
        let dout = grad.detach().contiguous()?.reshape((groups, rows, d))?;
        let dv = p.t()?.matmul(&dout)?;
        let dp = dout.matmul(&vg.t()?)?;
        let ds = p.apply_op2_no_bwd(&dp, &SoftmaxBackward { scale: self.scale })?;
        let dq = ds.matmul(&kg)?;
        let dk = ds.t()?.matmul(&qg)?;
        Ok((
            Some(dq.reshape(q.shape())?),
            Some(dk.reshape(k.shape())?),
            Some(dv.reshape(v.shape())?),
        ))
    }
}

/// [`attention`] from separate candle ops (scores, additive mask, `ops::softmax`, product):
/// the reference of the fused op, differentiable through candle's autograd.
///
/// # Errors
/// As [`attention`].
pub fn attention_reference(
    q: &Tensor,
    k: &Tensor,
    v: &Tensor,
    scale: f64,
    causal: bool,
) -> Result<Tensor> {
    let (b, h, t, d) = q.dims4()?;
    let (_, kvh, kv, _) = k.dims4()?;
    if kvh == 0 || h % kvh != 0 || (causal && t > kv) {
        candle_core::bail!("attention_reference: q {:?}, k {:?}", q.dims(), k.dims());
    }
    let rep = h / kvh;
    let q = q.reshape((b, kvh, rep * t, d))?;
    let scores = (q.matmul(&k.t()?)? * scale)?;
    let scores = if causal {
        let mask: Vec<f32> = (0..rep * t)
            .flat_map(|row| {
                let visible = kv - t + 1 + row % t;
                (0..kv).map(move |j| if j < visible { 0.0 } else { f32::NEG_INFINITY })
            })
            .collect();
        let mask = Tensor::from_vec(mask, (rep * t, kv), q.device())?;
        scores.broadcast_add(&mask)?
    } else {
        scores
    };
    let probs = candle_nn::ops::softmax(&scores, candle_core::D::Minus1)?;
    probs.matmul(&v.contiguous()?)?.reshape((b, h, t, d))
}

// ---------------------------------------------------------------------------------------------
// Activations

/// Inputs up to this many elements run on the calling thread; larger ones are split over the
/// rayon pool (the one candle's matmuls use).
const SMALL_ELEMENTWISE: usize = 1 << 15;

/// Elements per task of a parallel elementwise loop.
const ELEMENTWISE_CHUNK: usize = 1 << 14;

/// `f(i, out)` over `out` in chunks, in parallel when large: `i` is the chunk's first index.
fn for_chunks(out: &mut [f32], f: impl Fn(usize, &mut [f32]) + Sync) {
    use rayon::prelude::*;
    if out.len() <= SMALL_ELEMENTWISE {
        f(0, out);
    } else {
        out.par_chunks_mut(ELEMENTWISE_CHUNK)
            .enumerate()
            .for_each(|(c, chunk)| f(c * ELEMENTWISE_CHUNK, chunk));
    }
}

/// [`for_chunks`] over two outputs of equal length at once, chunk by chunk.
fn for_chunk_pairs(a: &mut [f32], b: &mut [f32], f: impl Fn(usize, &mut [f32], &mut [f32]) + Sync) {
    use rayon::prelude::*;
    if a.len() <= SMALL_ELEMENTWISE {
        f(0, a, b);
    } else {
        a.par_chunks_mut(ELEMENTWISE_CHUNK)
            .zip(b.par_chunks_mut(ELEMENTWISE_CHUNK))
            .enumerate()
            .for_each(|(c, (ca, cb))| f(c * ELEMENTWISE_CHUNK, ca, cb));
    }
}

fn sigmoid(x: f32) -> f32 {
    1.0 / (1.0 + (-x).exp())
}

/// The standard normal distribution function, `P(Z <= x)`.
fn normal_cdf(x: f32) -> f32 {
    0.5 * (1.0 + candle_core::cpu::erf::erf_f32(x * std::f32::consts::FRAC_1_SQRT_2))
}

/// `act` at `x`.
pub(crate) fn activate(act: Activation, x: f32) -> f32 {
    match act {
        Activation::Silu => x * sigmoid(x),
        Activation::QuickGelu => x * sigmoid(1.702 * x),
        Activation::Gelu => x * normal_cdf(x),
    }
}

/// The derivative of `act` at `x`.
fn slope(act: Activation, x: f32) -> f32 {
    match act {
        Activation::Silu => {
            let s = sigmoid(x);
            s * (1.0 + x * (1.0 - s))
        }
        Activation::QuickGelu => {
            let s = sigmoid(1.702 * x);
            s * (1.0 + 1.702 * x * (1.0 - s))
        }
        Activation::Gelu => {
            let pdf = (-0.5 * x * x).exp()
                * (0.5 * std::f32::consts::FRAC_2_SQRT_PI * std::f32::consts::FRAC_1_SQRT_2);
            normal_cdf(x) + x * pdf
        }
    }
}

/// `act(x)` elementwise as one op with a backward pass: one pass over `x` forward, one over
/// `x` and the gradient backward (candle's `silu`, `gelu_erf` and the sigmoid built from plain
/// ops make several of each).
///
/// ```
/// use candle_core::{Device, Tensor};
/// use llarva_model::Activation;
/// let x = Tensor::new(&[-1f32, 0.0, 2.0], &Device::Cpu)?;
/// let fused = llarva_model::fused::activation(&x, Activation::Silu)?.to_vec1::<f32>()?;
/// let plain = x.silu()?.to_vec1::<f32>()?;
/// assert!(fused.iter().zip(&plain).all(|(a, b)| (a - b).abs() < 1e-6));
/// # Ok::<(), candle_core::Error>(())
/// ```
///
/// # Errors
/// When the input is not f32.
pub fn activation(x: &Tensor, act: Activation) -> Result<Tensor> {
    x.contiguous()?.apply_op1(ActivationOp { act })
}

#[derive(Debug, Clone, Copy)]
struct ActivationOp {
    act: Activation,
}

impl CustomOp1 for ActivationOp {
    fn name(&self) -> &'static str {
        "fused-activation"
    }

    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> Result<(CpuStorage, Shape)> {
        let x = f32_slice(storage, layout, self.name())?;
        let mut y = vec![0f32; x.len()];
        for_chunks(&mut y, |at, ys| {
            for (y, &x) in ys.iter_mut().zip(&x[at..]) {
                *y = activate(self.act, x);
            }
        });
        Ok((CpuStorage::F32(y), layout.shape().clone()))
    }

    fn bwd(&self, x: &Tensor, _res: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        Ok(Some(x.apply_op2_no_bwd(
            &grad.contiguous()?,
            &ActivationBackward { act: self.act },
        )?))
    }
}

/// `(x, dy)` to `dx`.
#[derive(Debug, Clone, Copy)]
struct ActivationBackward {
    act: Activation,
}

impl CustomOp2 for ActivationBackward {
    fn name(&self) -> &'static str {
        "fused-activation-backward"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let x = f32_slice(s1, l1, self.name())?;
        let dy = f32_slice(s2, l2, self.name())?;
        if dy.len() != x.len() {
            candle_core::bail!("{}: gradient of {} for {}", self.name(), dy.len(), x.len());
        }
        let mut dx = vec![0f32; x.len()];
        for_chunks(&mut dx, |at, out| {
            for ((d, &x), &g) in out.iter_mut().zip(&x[at..]).zip(&dy[at..]) {
                *d = g * slope(self.act, x);
            }
        });
        Ok((CpuStorage::F32(dx), l1.shape().clone()))
    }
}

/// Llama's gated MLP activation, `silu(gate) * up`, as one op with a backward pass for both
/// inputs (three plain ops forward, about a dozen backward).
///
/// ```
/// use candle_core::{Device, Tensor};
/// let gate = Tensor::new(&[[-1f32, 0.5, 2.0]], &Device::Cpu)?;
/// let up = Tensor::new(&[[3f32, -2.0, 0.25]], &Device::Cpu)?;
/// let fused = llarva_model::fused::swiglu(&gate, &up)?.to_vec2::<f32>()?;
/// let plain = (gate.silu()? * &up)?.to_vec2::<f32>()?;
/// assert!(fused[0].iter().zip(&plain[0]).all(|(a, b)| (a - b).abs() < 1e-6));
/// # Ok::<(), candle_core::Error>(())
/// ```
///
/// # Errors
/// When the inputs are not f32 or their shapes differ.
pub fn swiglu(gate: &Tensor, up: &Tensor) -> Result<Tensor> {
    if gate.dims() != up.dims() {
        candle_core::bail!(
            "swiglu: gate {:?} and up {:?} differ",
            gate.dims(),
            up.dims()
        );
    }
    gate.contiguous()?.apply_op2(&up.contiguous()?, SwigluOp)
}

#[derive(Debug, Clone, Copy)]
struct SwigluOp;

impl CustomOp2 for SwigluOp {
    fn name(&self) -> &'static str {
        "fused-swiglu"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let g = f32_slice(s1, l1, self.name())?;
        let u = f32_slice(s2, l2, self.name())?;
        let mut y = vec![0f32; g.len()];
        for_chunks(&mut y, |at, ys| {
            for ((y, &g), &u) in ys.iter_mut().zip(&g[at..]).zip(&u[at..]) {
                *y = g * sigmoid(g) * u;
            }
        });
        Ok((CpuStorage::F32(y), l1.shape().clone()))
    }

    fn bwd(
        &self,
        gate: &Tensor,
        up: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let n = gate.elem_count();
        let packed = gate.apply_op3_no_bwd(up, &grad.contiguous()?, &SwigluBackward)?;
        let dgate = packed.narrow(0, 0, n)?.reshape(gate.shape())?;
        let dup = packed.narrow(0, n, n)?.reshape(up.shape())?;
        Ok((Some(dgate), Some(dup)))
    }
}

/// `(gate, up, dy)` to `[dgate, dup]` (both flattened) in one buffer.
#[derive(Debug, Clone, Copy)]
struct SwigluBackward;

impl CustomOp3 for SwigluBackward {
    fn name(&self) -> &'static str {
        "fused-swiglu-backward"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let g = f32_slice(s1, l1, self.name())?;
        let u = f32_slice(s2, l2, self.name())?;
        let dy = f32_slice(s3, l3, self.name())?;
        let n = g.len();
        if u.len() != n || dy.len() != n {
            candle_core::bail!(
                "{}: inputs of {n}, {} and {}",
                self.name(),
                u.len(),
                dy.len()
            );
        }
        let mut out = vec![0f32; 2 * n];
        let (dg, du) = out.split_at_mut(n);
        // One sigmoid per element for both gradients.
        for_chunk_pairs(dg, du, |at, dgs, dus| {
            for ((dg, du), ((&g, &u), &dy)) in dgs
                .iter_mut()
                .zip(dus.iter_mut())
                .zip(g[at..].iter().zip(&u[at..]).zip(&dy[at..]))
            {
                let s = sigmoid(g);
                *dg = dy * u * s * (1.0 + g * (1.0 - s));
                *du = dy * g * s;
            }
        });
        Ok((CpuStorage::F32(out), Shape::from(2 * n)))
    }
}

// ---------------------------------------------------------------------------------------------
// AdamW

/// One AdamW step (Loshchilov & Hutter, 2019) in place over the raw buffers of `param`, its
/// first and second moments `m` and `v` (same shape, updated too) and its gradient `grad`
/// (multiplied by `grad_scale` first, for clipping). `t` is the step, 1-based, for the bias
/// corrections. Three passes over the buffers, no allocation.
///
/// ```
/// use candle_core::{Device, Tensor};
/// let dev = Device::Cpu;
/// let p = Tensor::new(&[1f32, -1.0], &dev)?;
/// let (m, v) = (p.zeros_like()?, p.zeros_like()?);
/// let g = Tensor::new(&[0.5f32, -2.0], &dev)?;
/// let hyper = llarva_model::fused::AdamWStep { lr: 0.1, beta1: 0.9, beta2: 0.999, eps: 1e-8,
///     weight_decay: 0.0, t: 1, grad_scale: 1.0 };
/// llarva_model::fused::adamw_step(&p, &m, &v, &g, &hyper)?;
/// // The first step moves each weight by lr against its gradient's sign.
/// let p = p.to_vec1::<f32>()?;
/// assert!((p[0] - 0.9).abs() < 1e-6 && (p[1] + 0.9).abs() < 1e-6);
/// # Ok::<(), candle_core::Error>(())
/// ```
///
/// # Errors
/// When the tensors are not contiguous f32 of one shape.
pub fn adamw_step(
    param: &Tensor,
    m: &Tensor,
    v: &Tensor,
    grad: &Tensor,
    hyper: &AdamWStep,
) -> Result<()> {
    if m.shape() != param.shape() || v.shape() != param.shape() || grad.shape() != param.shape() {
        candle_core::bail!("adamw_step: shapes differ");
    }
    let grad = grad.contiguous()?;
    m.inplace_op2(
        &grad,
        &Moment {
            hyper: *hyper,
            second: false,
        },
    )?;
    v.inplace_op2(
        &grad,
        &Moment {
            hyper: *hyper,
            second: true,
        },
    )?;
    param.inplace_op3(m, v, &ParamUpdate { hyper: *hyper })
}

/// The hyper-parameters of one [`adamw_step`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AdamWStep {
    /// Learning rate.
    pub lr: f64,
    /// First-moment decay.
    pub beta1: f64,
    /// Second-moment decay.
    pub beta2: f64,
    /// Added to the root of the second moment.
    pub eps: f64,
    /// Decoupled weight decay.
    pub weight_decay: f64,
    /// The step, 1-based.
    pub t: usize,
    /// Multiplies the gradient first (clipping).
    pub grad_scale: f64,
}

fn f32_slice_mut<'a>(
    storage: &'a mut CpuStorage,
    layout: &Layout,
    op: &str,
) -> Result<&'a mut [f32]> {
    let CpuStorage::F32(data) = storage else {
        candle_core::bail!("{op} supports f32 only");
    };
    match layout.contiguous_offsets() {
        Some((start, end)) => Ok(&mut data[start..end]),
        None => candle_core::bail!("{op} needs a contiguous input"),
    }
}

struct Moment {
    hyper: AdamWStep,
    second: bool,
}

impl candle_core::InplaceOp2 for Moment {
    fn name(&self) -> &'static str {
        "adamw-moment"
    }

    fn cpu_fwd(
        &self,
        s1: &mut CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<()> {
        let m = f32_slice_mut(s1, l1, self.name())?;
        let g = f32_slice(s2, l2, self.name())?;
        let scale = self.hyper.grad_scale as f32;
        if self.second {
            let b = self.hyper.beta2 as f32;
            for (m, &g) in m.iter_mut().zip(g) {
                let g = g * scale;
                *m = b * *m + (1.0 - b) * g * g;
            }
        } else {
            let b = self.hyper.beta1 as f32;
            for (m, &g) in m.iter_mut().zip(g) {
                *m = b * *m + (1.0 - b) * g * scale;
            }
        }
        Ok(())
    }
}

struct ParamUpdate {
    hyper: AdamWStep,
}

impl candle_core::InplaceOp3 for ParamUpdate {
    fn name(&self) -> &'static str {
        "adamw-update"
    }

    fn cpu_fwd(
        &self,
        s1: &mut CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<()> {
        let p = f32_slice_mut(s1, l1, self.name())?;
        let m = f32_slice(s2, l2, self.name())?;
        let v = f32_slice(s3, l3, self.name())?;
        let h = &self.hyper;
        let t = h.t.max(1) as i32;
        let bias1 = (1.0 - h.beta1.powi(t)) as f32;
        let bias2 = (1.0 - h.beta2.powi(t)) as f32;
        let (lr, eps) = (h.lr as f32, h.eps as f32);
        let decay = (1.0 - h.lr * h.weight_decay) as f32;
        for ((p, &m), &v) in p.iter_mut().zip(m).zip(v) {
            let update = (m / bias1) / ((v / bias2).sqrt() + eps);
            *p = *p * decay - lr * update;
        }
        Ok(())
    }
}
