//! BatchNorm over the channels of a channels-last tensor, ReLU, and optionally FiLM's
//! per-image scale and shift, as one op each way.
use std::sync::Arc;

use candle_core::{CpuStorage, CustomOp2, CustomOp3, Layout, Result, Shape, Tensor};
use rayon::prelude::*;

use super::with_values;
use crate::fused::Kept;
use crate::layer::kernels::simd;
use crate::layer::scratch::take;
use crate::softmax::f32_slice;

/// BatchNorm's epsilon (PyTorch's default, as the reference layer).
pub const BN_EPS: f32 = 1e-5;

/// A batch's per-channel mean and biased variance, as [`batch_norm_relu`] returns them.
pub type BatchStatistics = (Vec<f32>, Vec<f32>);

/// Which statistics [`batch_norm_relu`] normalises by.
#[derive(Debug, Clone, Copy)]
pub enum BnStatistics<'a> {
    /// The batch's own mean and biased variance (training mode).
    Batch,
    /// Given running statistics, one per channel (evaluation mode).
    Running {
        /// The running mean.
        mean: &'a [f32],
        /// The running (biased) variance.
        var: &'a [f32],
    },
}

/// The per-channel mean and 1 / std of a forward pass, and the batch's variance.
pub(super) struct Norm {
    pub(super) mean: Vec<f32>,
    rstd: Vec<f32>,
    /// Kept for the caller's running statistics.
    pub(super) var: Vec<f32>,
}

/// One BatchNorm (+ ReLU + FiLM) over `b` images of `pixels` pixels of `c` channels.
pub(super) struct BnOp {
    pub(super) b: usize,
    pub(super) pixels: usize,
    pub(super) c: usize,
    /// Running statistics (evaluation mode), or `None` for the batch's.
    pub(super) running: Option<(Vec<f32>, Vec<f32>)>,
    /// Image `i`'s FiLM (scale - 1, shift) starts at `i * film_stride + film_at` of the FiLM
    /// input (the whole U-Net's op reads every block's from one tensor).
    pub(super) film_stride: usize,
    pub(super) film_at: usize,
    pub(super) norm: Arc<Kept<Norm>>,
}

/// Per-channel sums over rows of `c` values, per image in parallel and combined in f64:
/// `f(value, channel)` summed.
fn channel_sums(
    x: &[f32],
    per_image: usize,
    c: usize,
    f: impl Fn(f32, usize) -> f32 + Sync,
) -> Vec<f64> {
    let partial: Vec<Vec<f32>> = x
        .par_chunks(per_image)
        .map(|img| {
            let mut s = vec![0f32; c];
            for px in img.chunks_exact(c) {
                for (ch, (s, &v)) in s.iter_mut().zip(px).enumerate() {
                    *s += f(v, ch);
                }
            }
            s
        })
        .collect();
    let mut total = vec![0f64; c];
    for p in partial {
        total
            .iter_mut()
            .zip(p)
            .for_each(|(t, v)| *t += f64::from(v));
    }
    total
}

/// One image's forward loop: `o = relu((x - mean) scale + bias) g1 + shift`, with `ch` the
/// per-channel mean, scale, bias, 1 + FiLM scale and FiLM shift. As the layer's kernels, a
/// `pulp::WithSimd` so that the loop is compiled for the machine's widest vectors.
struct ForwardImage<'a> {
    o: &'a mut [f32],
    x: &'a [f32],
    ch: [&'a [f32]; 5],
}

impl pulp::WithSimd for ForwardImage<'_> {
    type Output = ();

    #[inline(always)]
    fn with_simd<S: pulp::Simd>(self, _: S) {
        let [m, sc, bi, g1, sh] = self.ch;
        let c = m.len();
        let (sc, bi, g1, sh) = (&sc[..c], &bi[..c], &g1[..c], &sh[..c]);
        for (op, xp) in self.o.chunks_exact_mut(c).zip(self.x.chunks_exact(c)) {
            let (op, xp) = (&mut op[..c], &xp[..c]);
            for k in 0..c {
                let r = ((xp[k] - m[k]) * sc[k] + bi[k]).max(0.0);
                op[k] = r * g1[k] + sh[k];
            }
        }
    }
}

/// One image's first backward loop: per channel Σ dp, Σ dp xhat, Σ dout r and Σ dout into
/// `sums`, with `ch` the mean, 1 / std, weight, bias and 1 + FiLM scale.
struct BackSums<'a> {
    sums: [&'a mut [f32]; 4],
    x: &'a [f32],
    g: &'a [f32],
    ch: [&'a [f32]; 5],
}

impl pulp::WithSimd for BackSums<'_> {
    type Output = ();

    #[inline(always)]
    fn with_simd<S: pulp::Simd>(self, _: S) {
        let [m, rs, wc, bc, g1] = self.ch;
        let c = m.len();
        let (rs, wc, bc, g1) = (&rs[..c], &wc[..c], &bc[..c], &g1[..c]);
        let [sp, spx, dg, ds] = self.sums;
        let (sp, spx, dg, ds) = (&mut sp[..c], &mut spx[..c], &mut dg[..c], &mut ds[..c]);
        for (xp, gp) in self.x.chunks_exact(c).zip(self.g.chunks_exact(c)) {
            let (xp, gp) = (&xp[..c], &gp[..c]);
            for k in 0..c {
                let xhat = (xp[k] - m[k]) * rs[k];
                let pre = xhat * wc[k] + bc[k];
                let dp = if pre > 0.0 { gp[k] * g1[k] } else { 0.0 };
                sp[k] += dp;
                spx[k] += dp * xhat;
                dg[k] += gp[k] * pre.max(0.0);
                ds[k] += gp[k];
            }
        }
    }
}

/// One image's input gradient: `dx = coef (dp - mean dp - xhat mean(dp xhat))`, with `ch` the
/// mean, 1 / std, weight, bias, 1 + FiLM scale, coef, mean dp and mean dp xhat.
struct BackDx<'a> {
    dx: &'a mut [f32],
    x: &'a [f32],
    g: &'a [f32],
    ch: [&'a [f32]; 8],
}

impl pulp::WithSimd for BackDx<'_> {
    type Output = ();

    #[inline(always)]
    fn with_simd<S: pulp::Simd>(self, _: S) {
        let [m, rs, wc, bc, g1, co, mdp, mdpx] = self.ch;
        let c = m.len();
        let (rs, wc, bc, g1) = (&rs[..c], &wc[..c], &bc[..c], &g1[..c]);
        let (co, mdp, mdpx) = (&co[..c], &mdp[..c], &mdpx[..c]);
        for (dp_, (xp, gp)) in self
            .dx
            .chunks_exact_mut(c)
            .zip(self.x.chunks_exact(c).zip(self.g.chunks_exact(c)))
        {
            let (dp_, xp, gp) = (&mut dp_[..c], &xp[..c], &gp[..c]);
            for k in 0..c {
                let xhat = (xp[k] - m[k]) * rs[k];
                let pre = xhat * wc[k] + bc[k];
                let dp = if pre > 0.0 { gp[k] * g1[k] } else { 0.0 };
                dp_[k] = co[k] * (dp - mdp[k] - xhat * mdpx[k]);
            }
        }
    }
}

impl BnOp {
    /// Image `img`'s FiLM as `1 + scale` and `shift` per channel (ones and zeros without).
    fn film_of(&self, film: Option<&[f32]>, img: usize) -> (Vec<f32>, Vec<f32>) {
        let c = self.c;
        match film {
            Some(f) => {
                let at = img * self.film_stride + self.film_at;
                let g1 = f[at..at + c].iter().map(|g| g + 1.0).collect();
                (g1, f[at + c..at + 2 * c].to_vec())
            }
            None => (vec![1.0; c], vec![0.0; c]),
        }
    }

    pub(super) fn forward(&self, x: &[f32], wb: &[f32], film: Option<&[f32]>) -> Result<Vec<f32>> {
        let (c, per_image) = (self.c, self.pixels * self.c);
        let n = (self.b * self.pixels) as f64;
        let (mean, var) = match &self.running {
            Some((m, v)) => (m.clone(), v.clone()),
            None => {
                let mean: Vec<f32> = channel_sums(x, per_image, c, |v, _| v)
                    .into_iter()
                    .map(|s| (s / n) as f32)
                    .collect();
                let var = channel_sums(x, per_image, c, |v, ch| (v - mean[ch]).powi(2))
                    .into_iter()
                    .map(|s| (s / n) as f32)
                    .collect();
                (mean, var)
            }
        };
        let rstd: Vec<f32> = var.iter().map(|v| 1.0 / (v + BN_EPS).sqrt()).collect();
        let (w, bias) = wb.split_at(c);
        let scale: Vec<f32> = rstd.iter().zip(w).map(|(r, w)| r * w).collect();
        let mut out = take(x.len());
        out.par_chunks_mut(per_image)
            .zip(x.par_chunks(per_image))
            .enumerate()
            .for_each(|(img, (o, xi))| {
                // Slices of exactly `c` let the channel loops vectorise.
                let (m, sc, bi) = (&mean[..c], &scale[..c], &bias[..c]);
                let (g1, sh) = self.film_of(film, img);
                simd(ForwardImage {
                    o,
                    x: xi,
                    ch: [m, sc, bi, &g1[..c], &sh[..c]],
                });
            });
        self.norm.keep(Norm { mean, rstd, var });
        Ok(out)
    }

    /// The gradients of `x`, of the packed weight and bias, and of each image's FiLM (scale,
    /// shift) side by side, `b x 2c`.
    pub(super) fn backward(
        &self,
        x: &[f32],
        wb: &[f32],
        film: Option<&[f32]>,
        dout: &[f32],
    ) -> Result<(Vec<f32>, Vec<f32>, Vec<f32>)> {
        let norm = self.norm.get("fused-batch-norm-relu")?;
        let (c, per_image) = (self.c, self.pixels * self.c);
        let (w, bias) = wb.split_at(c);
        let (mean, rstd) = (&norm.mean, &norm.rstd);
        // Pass 1, per image: Σ dp and Σ dp xhat per channel (dp: the gradient at the
        // BatchNorm's output, zero where the ReLU was off), and FiLM's gradients (Σ dout r for
        // the scale, Σ dout for the shift), side by side in rows of 4c.
        let mut partial = vec![0f32; self.b * 4 * c];
        partial
            .par_chunks_mut(4 * c)
            .zip(x.par_chunks(per_image).zip(dout.par_chunks(per_image)))
            .enumerate()
            .for_each(|(img, (part, (xi, gi)))| {
                let (sp, rest) = part.split_at_mut(c);
                let (spx, rest) = rest.split_at_mut(c);
                let (dg, ds) = rest.split_at_mut(c);
                let (m, rs, wc, bc) = (&mean[..c], &rstd[..c], &w[..c], &bias[..c]);
                let (g1, _) = self.film_of(film, img);
                simd(BackSums {
                    sums: [sp, spx, dg, ds],
                    x: xi,
                    g: gi,
                    ch: [m, rs, wc, bc, &g1[..c]],
                });
            });
        let mut sums = vec![0f64; 2 * c];
        for part in partial.chunks_exact(4 * c) {
            sums.iter_mut()
                .zip(&part[..2 * c])
                .for_each(|(s, v)| *s += f64::from(*v));
        }
        let dfilm: Vec<f32> = if film.is_some() {
            partial
                .chunks_exact(4 * c)
                .flat_map(|part| part[2 * c..].iter().copied())
                .collect()
        } else {
            Vec::new()
        };
        let n = (self.b * self.pixels) as f64;
        // dw = Σ dp xhat, db = Σ dp; packed as the weights are.
        let mut dwb = vec![0f32; 2 * c];
        for ch in 0..c {
            dwb[ch] = sums[c + ch] as f32;
            dwb[c + ch] = sums[ch] as f32;
        }
        let mean_dp: Vec<f32> = (0..c).map(|ch| (sums[ch] / n) as f32).collect();
        let mean_dpx: Vec<f32> = (0..c).map(|ch| (sums[c + ch] / n) as f32).collect();
        let batch = self.running.is_none();
        // Pass 2: with batch statistics the mean and variance depend on every input, hence
        // the two mean terms.
        let coef: Vec<f32> = w.iter().zip(rstd.iter()).map(|(w, r)| w * r).collect();
        // With running statistics the normalisation is a fixed affine map: no mean terms.
        let (mean_dp, mean_dpx) = if batch {
            (mean_dp, mean_dpx)
        } else {
            (vec![0f32; c], vec![0f32; c])
        };
        let mut dx = take(x.len());
        dx.par_chunks_mut(per_image)
            .zip(x.par_chunks(per_image).zip(dout.par_chunks(per_image)))
            .enumerate()
            .for_each(|(img, (di, (xi, gi)))| {
                let (m, rs, wc, bc) = (&mean[..c], &rstd[..c], &w[..c], &bias[..c]);
                let (co, mdp, mdpx) = (&coef[..c], &mean_dp[..c], &mean_dpx[..c]);
                let (g1, _) = self.film_of(film, img);
                simd(BackDx {
                    dx: di,
                    x: xi,
                    g: gi,
                    ch: [m, rs, wc, bc, &g1[..c], co, mdp, mdpx],
                });
            });
        Ok((dx, dwb, dfilm))
    }
}

fn grads(
    op: &BnOp,
    x: &Tensor,
    wb: &Tensor,
    film: Option<&Tensor>,
    grad: &Tensor,
) -> Result<(Tensor, Tensor, Option<Tensor>)> {
    let name = "fused-batch-norm-relu";
    let (dx, dwb, dfilm) = with_values(x, name, |xs| {
        with_values(wb, name, |wbs| {
            with_values(grad, name, |g| match film {
                Some(f) => with_values(f, name, |fs| op.backward(xs, wbs, Some(fs), g)),
                None => op.backward(xs, wbs, None, g),
            })
        })
    })?;
    let dfilm = match film {
        Some(f) => Some(Tensor::from_vec(dfilm, f.shape(), f.device())?),
        None => None,
    };
    Ok((
        Tensor::from_vec(dx, x.shape(), x.device())?,
        Tensor::from_vec(dwb, wb.shape(), wb.device())?,
        dfilm,
    ))
}

/// The op without FiLM.
struct Plain(BnOp);
/// The op with FiLM.
struct Filmed(BnOp);

impl CustomOp2 for Plain {
    fn name(&self) -> &'static str {
        "fused-batch-norm-relu"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let x = f32_slice(s1, l1, self.name())?;
        let wb = f32_slice(s2, l2, self.name())?;
        Ok((
            CpuStorage::F32(self.0.forward(x, wb, None)?),
            l1.shape().clone(),
        ))
    }

    fn bwd(
        &self,
        x: &Tensor,
        wb: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let (dx, dwb, _) = grads(&self.0, x, wb, None, grad)?;
        Ok((Some(dx), Some(dwb)))
    }
}

impl CustomOp3 for Filmed {
    fn name(&self) -> &'static str {
        "fused-batch-norm-relu-film"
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
        let wb = f32_slice(s2, l2, self.name())?;
        let film = f32_slice(s3, l3, self.name())?;
        Ok((
            CpuStorage::F32(self.0.forward(x, wb, Some(film))?),
            l1.shape().clone(),
        ))
    }

    fn bwd(
        &self,
        x: &Tensor,
        wb: &Tensor,
        film: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let (dx, dwb, dfilm) = grads(&self.0, x, wb, Some(film), grad)?;
        Ok((Some(dx), Some(dwb), dfilm))
    }
}

/// BatchNorm, ReLU and optionally FiLM over `x` `(b, h, w, c)`:
/// `relu((x - mean) / sqrt(var + eps) * weight + bias)`, then with `film` `(b, 2c)` (each
/// image's scale minus one, then its shift, as FiLM's MLP writes them) times `1 + scale` plus
/// `shift`. `weight_bias` is the BatchNorm's weight and bias side by side `(2c)`. With
/// [`BnStatistics::Batch`] it also returns the batch's mean and biased variance, for the
/// caller's running statistics. Differentiable in `x`, `weight_bias` and `film`.
///
/// # Errors
/// Shapes that do not fit, a tensor that is not f32 on the CPU.
pub fn batch_norm_relu(
    x: &Tensor,
    weight_bias: &Tensor,
    film: Option<&Tensor>,
    statistics: BnStatistics<'_>,
) -> Result<(Tensor, Option<BatchStatistics>)> {
    let (b, h, w, c) = x.dims4()?;
    if weight_bias.dims() != [2 * c] {
        candle_core::bail!(
            "batch_norm_relu: weight and bias {:?} do not fit {c} channels",
            weight_bias.dims()
        );
    }
    if let Some(f) = film {
        if f.dims() != [b, 2 * c] {
            candle_core::bail!(
                "batch_norm_relu: FiLM {:?} is not ({b}, {})",
                f.dims(),
                2 * c
            );
        }
    }
    let running = match statistics {
        BnStatistics::Batch => None,
        BnStatistics::Running { mean, var } => {
            if mean.len() != c || var.len() != c {
                candle_core::bail!("batch_norm_relu: running statistics are not {c} wide");
            }
            Some((mean.to_vec(), var.to_vec()))
        }
    };
    let batch = running.is_none();
    // The op moves into the graph; the caller reads the batch statistics through this handle.
    let norm = Arc::new(Kept::new());
    let op = BnOp {
        b,
        pixels: h * w,
        c,
        running,
        film_stride: 2 * c,
        film_at: 0,
        norm: norm.clone(),
    };
    let (x, wb) = (x.contiguous()?, weight_bias.contiguous()?);
    let y = match film {
        Some(f) => x.apply_op3(&wb, &f.contiguous()?, Filmed(op))?,
        None => x.apply_op2(&wb, Plain(op))?,
    };
    let stats = if batch {
        let kept = norm.get("fused-batch-norm-relu")?;
        Some((kept.mean.clone(), kept.var.clone()))
    } else {
        None
    };
    Ok((y, stats))
}
