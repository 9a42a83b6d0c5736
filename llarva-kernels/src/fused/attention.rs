//! Grouped-query attention, causal or full, as one op with its own backward pass
//! ([`attention`]), and the same maths from separate candle ops, its reference
//! ([`attention_reference`]). The projections around it are the layers' own.
use std::sync::Arc;

use candle_core::{CpuStorage, CustomOp3, Layout, Result, Shape, Tensor};

use super::{values, Kept};
use crate::softmax::{f32_slice, SoftmaxBackward};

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
/// let y = llarva_kernels::fused::attention(&q, &k, &v, 0.5, true)?;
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
