//! One AdamW step in place over a parameter's raw buffers ([`adamw_step`]); the trainer owns the
//! moments and the schedule.
use candle_core::{CpuStorage, Layout, Result, Tensor};

use crate::softmax::f32_slice;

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
/// let hyper = llarva_kernels::fused::AdamWStep { lr: 0.1, beta1: 0.9, beta2: 0.999, eps: 1e-8,
///     weight_decay: 0.0, t: 1, grad_scale: 1.0 };
/// llarva_kernels::fused::adamw_step(&p, &m, &v, &g, &hyper)?;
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
