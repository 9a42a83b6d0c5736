//! RMSNorm as one op with its backward pass ([`rms_norm`]).
use candle_core::{CpuStorage, CustomOp2, CustomOp3, Layout, Result, Shape, Tensor};

use crate::softmax::f32_slice;

/// RMSNorm over the last dimension, `x / sqrt(mean(x^2) + eps) * weight`, as one op with a
/// backward pass for `x` and `weight`.
///
/// ```
/// use candle_core::{Device, Tensor};
/// let x = Tensor::new(&[[3f32, 4.0]], &Device::Cpu)?;
/// let w = Tensor::new(&[1f32, 2.0], &Device::Cpu)?;
/// let y = llarva_kernels::fused::rms_norm(&x, &w, 0.0)?.to_vec2::<f32>()?;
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
