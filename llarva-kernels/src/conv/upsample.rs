//! Nearest-neighbour upsampling by 2 with the U-Net's skip sum, one pass each way.
use candle_core::{CpuStorage, CustomOp2, Layout, Result, Shape, Tensor};
use rayon::prelude::*;

use super::with_values;
use crate::softmax::f32_slice;

struct UpsampleAdd {
    b: usize,
    h: usize,
    w: usize,
    c: usize,
}

impl CustomOp2 for UpsampleAdd {
    fn name(&self) -> &'static str {
        "fused-upsample2-add"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let (h, w, c) = (self.h, self.w, self.c);
        let a = f32_slice(s1, l1, self.name())?;
        let skip = f32_slice(s2, l2, self.name())?;
        let mut out = skip.to_vec();
        // Output row 2i + r, column 2j + s reads input (i, j).
        out.par_chunks_mut(2 * w * c)
            .enumerate()
            .for_each(|(row, o)| {
                let (img, i) = (row / (2 * h), row % (2 * h) / 2);
                let src = &a[(img * h + i) * w * c..(img * h + i + 1) * w * c];
                for (jj, px) in o.chunks_exact_mut(c).enumerate() {
                    let s = &src[jj / 2 * c..(jj / 2 + 1) * c];
                    px.iter_mut().zip(s).for_each(|(o, v)| *o += v);
                }
            });
        Ok((CpuStorage::F32(out), Shape::from((self.b, 2 * h, 2 * w, c))))
    }

    fn bwd(
        &self,
        a: &Tensor,
        _skip: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let (h, w, c) = (self.h, self.w, self.c);
        let da = with_values(grad, self.name(), |g| {
            let mut da = vec![0f32; self.b * h * w * c];
            // Each input row sums its 2 x 2 blocks of output rows 2i and 2i + 1.
            da.par_chunks_mut(w * c).enumerate().for_each(|(row, d)| {
                let (img, i) = (row / h, row % h);
                for r in 0..2 {
                    let o = (img * 2 * h + 2 * i + r) * 2 * w * c;
                    for (jj, px) in g[o..o + 2 * w * c].chunks_exact(c).enumerate() {
                        let dst = &mut d[jj / 2 * c..(jj / 2 + 1) * c];
                        dst.iter_mut().zip(px).for_each(|(d, v)| *d += v);
                    }
                }
            });
            Ok(da)
        })?;
        Ok((
            Some(Tensor::from_vec(da, a.shape(), a.device())?),
            Some(grad.clone()),
        ))
    }
}

/// `upsample2(a) + skip`: `a` `(b, h, w, c)` repeated over 2 x 2 blocks, plus `skip`
/// `(b, 2h, 2w, c)`. Differentiable in both.
///
/// # Errors
/// Shapes that do not fit, a tensor that is not f32 on the CPU.
pub fn upsample2_add(a: &Tensor, skip: &Tensor) -> Result<Tensor> {
    let (b, h, w, c) = a.dims4()?;
    if skip.dims() != [b, 2 * h, 2 * w, c] {
        candle_core::bail!(
            "upsample2_add: skip {:?} is not twice {:?}",
            skip.dims(),
            a.dims()
        );
    }
    a.contiguous()?
        .apply_op2(&skip.contiguous()?, UpsampleAdd { b, h, w, c })
}
