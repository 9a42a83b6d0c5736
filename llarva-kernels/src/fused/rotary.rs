//! Rotary position embeddings in Llama's half-split layout as one op ([`rope`]); its backward
//! pass is the rotation by minus the angle. The tables themselves are `llarva_model::layers::Rotary`'s.
use candle_core::{CpuStorage, CustomOp3, Layout, Result, Shape, Tensor};

use crate::softmax::f32_slice;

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
