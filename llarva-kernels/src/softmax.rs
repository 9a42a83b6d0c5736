//! A scaled, optionally causal softmax over the last dimension as one candle `CustomOp` with
//! its own backward pass.
//!
//! Built from separate ops (scale, add mask, max, subtract, exp, sum, divide) the softmax makes
//! some 20 passes over each attention score tensor in the forward and backward passes, which
//! dominates a training step of a small model (65-70% of a step of a 3.2M-parameter decoder at
//! 256 positions, measured on 2 cores, where the matmuls took a fifth). This op makes one pass forward
//! and one backward: `dx = scale * y * (dy - sum(dy * y))`. Masked positions have `y = 0`, so
//! their gradient is zero.
use candle_core::{CpuStorage, CustomOp1, CustomOp2, Layout, Result, Shape, Tensor};

/// `softmax(scale * x)` over the last dimension of `x` (`... x t x kv`); with `causal`, query
/// row `i` of `t` (the last `t` of `kv` positions) sees keys `j <= kv - t + i` only.
///
/// ```
/// use candle_core::{Device, Tensor};
/// let x = Tensor::new(&[[1f32, 2.0], [3.0, 4.0]], &Device::Cpu)?;
/// let y = llarva_kernels::scaled_softmax(&x, 1.0, true)?;
/// assert_eq!(y.to_vec2::<f32>()?[0], vec![1.0, 0.0]); // row 0 sees key 0 only
/// # Ok::<(), candle_core::Error>(())
/// ```
///
/// # Errors
/// When `x` is not f32 or has rank below 2.
pub fn scaled_softmax(x: &Tensor, scale: f64, causal: bool) -> Result<Tensor> {
    let dims = x.dims();
    if dims.len() < 2 {
        candle_core::bail!("scaled_softmax needs rank 2 or more, got {:?}", dims);
    }
    let queries = causal.then(|| dims[dims.len() - 2]);
    scaled_softmax_rows(x, scale, queries)
}

/// [`scaled_softmax`] where the rows of the second-to-last dimension cycle through `queries`
/// query positions (several query heads stacked against one key head); `None` is not causal.
pub fn scaled_softmax_rows(x: &Tensor, scale: f64, queries: Option<usize>) -> Result<Tensor> {
    if queries == Some(0) {
        candle_core::bail!("scaled_softmax needs at least one query");
    }
    x.contiguous()?.apply_op1(ScaledSoftmax {
        scale: scale as f32,
        queries,
    })
}

#[derive(Debug, Clone, Copy)]
struct ScaledSoftmax {
    scale: f32,
    /// Query positions per cycle of rows when causal.
    queries: Option<usize>,
}

pub fn f32_slice<'a>(storage: &'a CpuStorage, layout: &Layout, op: &str) -> Result<&'a [f32]> {
    let CpuStorage::F32(data) = storage else {
        candle_core::bail!("{op} supports f32 only");
    };
    match layout.contiguous_offsets() {
        Some((start, end)) => Ok(&data[start..end]),
        None => candle_core::bail!("{op} needs a contiguous input"),
    }
}

impl CustomOp1 for ScaledSoftmax {
    fn name(&self) -> &'static str {
        "scaled-softmax"
    }

    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> Result<(CpuStorage, Shape)> {
        let x = f32_slice(storage, layout, self.name())?;
        let dims = layout.shape().dims();
        let kv = dims.last().copied().unwrap_or(1).max(1);
        let mut y = vec![0f32; x.len()];
        for (row, (xs, ys)) in x.chunks_exact(kv).zip(y.chunks_exact_mut(kv)).enumerate() {
            // Query i of t (the last t of kv positions) sees keys 0..=kv - t + i.
            let visible = match self.queries {
                Some(t) => (kv + 1 + row % t).saturating_sub(t).min(kv),
                None => kv,
            };
            let (xs, ys) = (&xs[..visible], &mut ys[..visible]);
            let max = xs.iter().fold(f32::NEG_INFINITY, |m, &v| m.max(v));
            let mut sum = 0f32;
            for (y, &x) in ys.iter_mut().zip(xs) {
                *y = ((x - max) * self.scale).exp();
                sum += *y;
            }
            let inv = if sum > 0.0 { 1.0 / sum } else { 0.0 };
            ys.iter_mut().for_each(|y| *y *= inv);
        }
        Ok((CpuStorage::F32(y), layout.shape().clone()))
    }

    fn bwd(&self, _arg: &Tensor, res: &Tensor, grad_res: &Tensor) -> Result<Option<Tensor>> {
        let grad = res.contiguous()?.apply_op2_no_bwd(
            &grad_res.contiguous()?,
            &SoftmaxBackward { scale: self.scale },
        )?;
        Ok(Some(grad))
    }
}

/// `scale * y * (dy - sum(dy * y))` per row, for `(y, dy)`.
#[derive(Debug, Clone, Copy)]
pub struct SoftmaxBackward {
    pub(crate) scale: f32,
}

impl CustomOp2 for SoftmaxBackward {
    fn name(&self) -> &'static str {
        "scaled-softmax-backward"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let y = f32_slice(s1, l1, self.name())?;
        let dy = f32_slice(s2, l2, self.name())?;
        if l1.shape() != l2.shape() {
            candle_core::bail!("{}: shape mismatch", self.name());
        }
        let kv = l1.shape().dims().last().copied().unwrap_or(1).max(1);
        let mut dx = vec![0f32; y.len()];
        for ((ys, gs), out) in y
            .chunks_exact(kv)
            .zip(dy.chunks_exact(kv))
            .zip(dx.chunks_exact_mut(kv))
        {
            let dot: f32 = ys.iter().zip(gs).map(|(a, b)| a * b).sum();
            for ((o, &y), &g) in out.iter_mut().zip(ys).zip(gs) {
                *o = self.scale * y * (g - dot);
            }
        }
        Ok((CpuStorage::F32(dx), l1.shape().clone()))
    }
}
