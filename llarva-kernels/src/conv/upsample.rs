//! Nearest-neighbour upsampling by 2 with the U-Net's skip sum, one pass each way.
use candle_core::{CpuStorage, CustomOp2, Layout, Result, Shape, Tensor};
use rayon::prelude::*;

use super::with_values;
use crate::layer::scratch::take;
use crate::softmax::f32_slice;

/// `upsample2(a) + skip` for `a` `(b, h, w, c)`, as a new buffer from the spare pool.
pub(super) fn upsample_add(
    a: &[f32],
    skip: &[f32],
    b: usize,
    h: usize,
    w: usize,
    c: usize,
) -> Vec<f32> {
    let mut out = take(b * 4 * h * w * c);
    // Output row 2i + r, column 2j + s is input (i, j) plus the skip's.
    out.par_chunks_mut(2 * w * c)
        .zip(skip.par_chunks(2 * w * c))
        .enumerate()
        .for_each(|(row, (o, sk))| {
            let (img, i) = (row / (2 * h), row % (2 * h) / 2);
            let src = &a[(img * h + i) * w * c..(img * h + i + 1) * w * c];
            for (jj, (px, sp)) in o.chunks_exact_mut(c).zip(sk.chunks_exact(c)).enumerate() {
                let s = &src[jj / 2 * c..(jj / 2 + 1) * c];
                for ((o, v), k) in px.iter_mut().zip(s).zip(sp) {
                    *o = v + k;
                }
            }
        });
    out
}

/// The gradient of [`upsample_add`]'s `a`: each input pixel sums its 2 x 2 block of `g`.
pub(super) fn pool2(g: &[f32], b: usize, h: usize, w: usize, c: usize) -> Vec<f32> {
    let mut da = take(b * h * w * c);
    da.par_chunks_mut(w * c).enumerate().for_each(|(row, d)| {
        let (img, i) = (row / h, row % h);
        d.fill(0.0);
        for r in 0..2 {
            let o = (img * 2 * h + 2 * i + r) * 2 * w * c;
            for (jj, px) in g[o..o + 2 * w * c].chunks_exact(c).enumerate() {
                let dst = &mut d[jj / 2 * c..(jj / 2 + 1) * c];
                dst.iter_mut().zip(px).for_each(|(d, v)| *d += v);
            }
        }
    });
    da
}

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
        let out = upsample_add(a, skip, self.b, h, w, c);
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
        let da = with_values(grad, self.name(), |g| Ok(pool2(g, self.b, h, w, c)))?;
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
