//! The keyframe U-Net's trunk as one op: the patch embedding, six convolution blocks with
//! their BatchNorms, ReLUs, FiLMs and skip sums, and the 1 x 1 head, forward and backward in
//! plain loops around `gemm`.
//!
//! With one op per layer, candle's autograd still gives every layer's input a fresh zeroed
//! gradient tensor and adds the op's gradient into it (`GradStore::or_insert` and `add`): a
//! dozen passes over million-value tensors a step, each a fork and join of candle's spinning
//! thread pool. As one op, the trunk's only gradients that reach the autograd are the packed
//! weights' and the FiLM input's, and none is computed for the input image.
use std::sync::Arc;

use candle_core::{CpuStorage, CustomOp3, Layout, Result, Shape, Tensor};

use super::conv3x3::{column_sums, conv_backward, conv_forward, Geom};
use super::norm::{BatchStatistics, BnOp};
use super::upsample::{pool2, upsample_add};
use super::with_values;
use crate::fused::Kept;
use crate::layer::gemm::{matmul, threads, Mat};
use crate::layer::scratch::{give, take};
use crate::softmax::f32_slice;

/// The sizes of the keyframe U-Net.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct UnetDims {
    /// Cells per side of the input grid (a multiple of 4: two stride-2 blocks).
    pub grid: usize,
    /// Values per input cell (the patch embedding's inputs).
    pub inputs: usize,
    /// Channels of every block.
    pub width: usize,
    /// Values per output cell (the head's outputs).
    pub outputs: usize,
}

/// The convolution blocks in the order they run: their stride and which FiLM (if any)
/// follows them (FiLM 0 follows the embedding's BatchNorm). e2, d2, d3, d4, u16, u32.
const BLOCKS: [(usize, Option<usize>); 6] = [
    (1, Some(1)),
    (2, Some(2)),
    (2, None),
    (1, Some(3)),
    (1, None),
    (1, Some(4)),
];

/// FiLMed BatchNorms: the FiLM input holds `2 * width` values per image for each.
pub const UNET_FILMS: usize = 5;
/// BatchNorms: the embedding's, then one per block (the order of the running statistics).
pub const UNET_NORMS: usize = 7;

impl UnetDims {
    /// The sizes of the packed parameters, in order: the embedding's weight
    /// (`width x inputs`) and bias, its BatchNorm's weight and bias; for each block of e2,
    /// d2, d3, d4, u16, u32 the convolution's weight (`width x 9 width`, ordered (dy, dx,
    /// channel)) and bias and its BatchNorm's weight and bias; the head's weight
    /// (`outputs x width`) and bias.
    pub fn sizes(&self) -> Vec<usize> {
        let (i, w, o) = (self.inputs, self.width, self.outputs);
        let mut s = vec![w * i, w, w, w];
        for _ in BLOCKS {
            s.extend([9 * w * w, w, w, w]);
        }
        s.extend([o * w, o]);
        s
    }

    /// Where each of [`UnetDims::sizes`] starts, and the total at the end.
    fn offsets(&self) -> Vec<usize> {
        let mut o = vec![0];
        for s in self.sizes() {
            o.push(o[o.len() - 1] + s);
        }
        o
    }

    /// The side of block `k`'s input grid.
    fn side_in(&self, k: usize) -> usize {
        let g = self.grid;
        [g, g, g / 2, g / 4, g / 2, g][k]
    }
}

/// What the forward pass keeps for the backward pass (back to the spare pool when dropped).
struct Saved {
    /// The embedding's output (its BatchNorm's input).
    e: Vec<f32>,
    /// Each block's convolution output (its BatchNorm's input) and patch matrix.
    ys: Vec<Vec<f32>>,
    cols: Vec<Vec<f32>>,
    /// The last block's output (the head's input).
    u: Vec<f32>,
}

impl Drop for Saved {
    fn drop(&mut self) {
        give(std::mem::take(&mut self.e));
        give(std::mem::take(&mut self.u));
        for v in self.ys.drain(..).chain(self.cols.drain(..)) {
            give(v);
        }
    }
}

struct UnetOp {
    dims: UnetDims,
    b: usize,
    /// The embedding's BatchNorm, then each block's.
    bns: Vec<BnOp>,
    saved: Kept<Saved>,
}

/// `rows x cols` of `bias` per row plus `a bᵀ` (a pointwise linear layer).
fn linear(a: &[f32], rows: usize, k: usize, wt: &[f32], bias: &[f32]) -> Vec<f32> {
    let cols = bias.len();
    let mut y = take(rows * cols);
    y.chunks_exact_mut(cols)
        .for_each(|r| r.copy_from_slice(bias));
    matmul(
        &mut y,
        cols,
        Mat::rows(a, rows, k),
        Mat::rows(wt, cols, k).t(),
        true,
        threads(),
    );
    y
}

fn add_into(a: &mut [f32], b: &[f32]) {
    a.iter_mut().zip(b).for_each(|(a, b)| *a += b);
}

impl UnetOp {
    fn geom(&self, k: usize) -> Geom {
        let side = self.dims.side_in(k);
        Geom {
            b: self.b,
            h: side,
            w: side,
            c: self.dims.width,
            cout: self.dims.width,
            stride: BLOCKS[k].0,
        }
    }

    fn forward(&self, x: &[f32], p: &[f32], film: &[f32]) -> Result<(Vec<f32>, Saved)> {
        let UnetDims {
            grid,
            inputs,
            width: w,
            ..
        } = self.dims;
        let o = self.dims.offsets();
        let n = self.b * grid * grid;
        let e = linear(x, n, inputs, &p[o[0]..o[1]], &p[o[1]..o[2]]);
        let h0 = self.bns[0].forward(&e, &p[o[2]..o[4]], Some(film))?;
        let (mut ys, mut cols, mut outs) = (Vec::new(), Vec::new(), Vec::<Vec<f32>>::new());
        for (k, &(_, filmed)) in BLOCKS.iter().enumerate() {
            let g = self.geom(k);
            // u16 reads upsample(d4) + d2's output, u32 upsample(u16) + e2's.
            let summed = match k {
                4 => Some(upsample_add(
                    &outs[3],
                    &outs[1],
                    self.b,
                    g.h / 2,
                    g.w / 2,
                    w,
                )),
                5 => Some(upsample_add(
                    &outs[4],
                    &outs[0],
                    self.b,
                    g.h / 2,
                    g.w / 2,
                    w,
                )),
                _ => None,
            };
            let input: &[f32] = match (&summed, k) {
                (Some(s), _) => s,
                (None, 0) => &h0,
                (None, _) => &outs[k - 1],
            };
            let at = 4 + 4 * k;
            let (y, c) = conv_forward(input, &p[o[at]..o[at + 1]], &p[o[at + 1]..o[at + 2]], g);
            let out =
                self.bns[k + 1].forward(&y, &p[o[at + 2]..o[at + 4]], filmed.map(|_| film))?;
            if let Some(s) = summed {
                give(s);
            }
            ys.push(y);
            cols.push(c);
            outs.push(out);
        }
        give(h0);
        let u = outs.pop().unwrap_or_default();
        for v in outs {
            give(v);
        }
        let head = linear(&u, n, w, &p[o[28]..o[29]], &p[o[29]..o[30]]);
        Ok((head, Saved { e, ys, cols, u }))
    }

    /// Scatters one BatchNorm's FiLM gradient (`b x 2w`) into the FiLM input's (`b x 10w`).
    fn scatter_film(&self, i: usize, df: &[f32], dfilm: &mut [f32]) {
        let w2 = 2 * self.dims.width;
        for (img, d) in df.chunks_exact(w2).enumerate() {
            let at = img * UNET_FILMS * w2 + i * w2;
            dfilm[at..at + w2].copy_from_slice(d);
        }
    }

    /// Block `k`'s backward pass from the gradient of its output: its parameters' gradients
    /// into `dp` and its FiLM's into `dfilm`; returns its input's.
    #[allow(clippy::too_many_arguments)]
    fn block_backward(
        &self,
        k: usize,
        p: &[f32],
        film: &[f32],
        sv: &Saved,
        dout: &[f32],
        dp: &mut [f32],
        dfilm: &mut [f32],
    ) -> Result<Vec<f32>> {
        let o = self.dims.offsets();
        let at = 4 + 4 * k;
        let filmed = BLOCKS[k].1;
        let (dy, dwb, df) = self.bns[k + 1].backward(
            &sv.ys[k],
            &p[o[at + 2]..o[at + 4]],
            filmed.map(|_| film),
            dout,
        )?;
        dp[o[at + 2]..o[at + 4]].copy_from_slice(&dwb);
        if let Some(i) = filmed {
            self.scatter_film(i, &df, dfilm);
        }
        let (dw, db) = dp[o[at]..o[at + 2]].split_at_mut(o[at + 1] - o[at]);
        let dx = conv_backward(&sv.cols[k], &p[o[at]..o[at + 1]], self.geom(k), &dy, dw, db);
        give(dy);
        Ok(dx)
    }

    fn backward(
        &self,
        x: &[f32],
        p: &[f32],
        film: &[f32],
        dout: &[f32],
    ) -> Result<(Vec<f32>, Vec<f32>)> {
        let sv = self.saved.get("fused-keyframe-unet")?;
        let UnetDims {
            grid,
            inputs,
            width: w,
            outputs,
        } = self.dims;
        let o = self.dims.offsets();
        let (n, b, par) = (self.b * grid * grid, self.b, threads());
        let mut dp = vec![0f32; o[30]];
        let mut dfilm = vec![0f32; b * UNET_FILMS * 2 * w];
        let dm = Mat::rows(dout, n, outputs);
        matmul(
            &mut dp[o[28]..],
            w,
            dm.t(),
            Mat::rows(&sv.u, n, w),
            false,
            par,
        );
        column_sums(dout, outputs, &mut dp[o[29]..o[30]]);
        let mut du = take(n * w);
        matmul(
            &mut du,
            w,
            dm,
            Mat::rows(&p[o[28]..o[29]], outputs, w),
            false,
            par,
        );
        let (g2, g4) = (grid / 2, grid / 4);
        // u32's input is upsample(u16) + e2's output, u16's upsample(d4) + d2's.
        let mut d_h32 = self.block_backward(5, p, film, &sv, &du, &mut dp, &mut dfilm)?;
        give(du);
        let d_u16 = pool2(&d_h32, b, g2, g2, w);
        let mut d_h16 = self.block_backward(4, p, film, &sv, &d_u16, &mut dp, &mut dfilm)?;
        give(d_u16);
        let d_h8 = pool2(&d_h16, b, g4, g4, w);
        let d_d3 = self.block_backward(3, p, film, &sv, &d_h8, &mut dp, &mut dfilm)?;
        give(d_h8);
        let dx = self.block_backward(2, p, film, &sv, &d_d3, &mut dp, &mut dfilm)?;
        give(d_d3);
        add_into(&mut d_h16, &dx);
        give(dx);
        let dx = self.block_backward(1, p, film, &sv, &d_h16, &mut dp, &mut dfilm)?;
        give(d_h16);
        add_into(&mut d_h32, &dx);
        give(dx);
        let d_h0 = self.block_backward(0, p, film, &sv, &d_h32, &mut dp, &mut dfilm)?;
        give(d_h32);
        let (de, dwb, df) = self.bns[0].backward(&sv.e, &p[o[2]..o[4]], Some(film), &d_h0)?;
        give(d_h0);
        dp[o[2]..o[4]].copy_from_slice(&dwb);
        self.scatter_film(0, &df, &mut dfilm);
        // The input image needs no gradient: only the embedding's weights get one.
        let dem = Mat::rows(&de, n, w);
        matmul(
            &mut dp[o[0]..],
            inputs,
            dem.t(),
            Mat::rows(x, n, inputs),
            false,
            par,
        );
        column_sums(&de, w, &mut dp[o[1]..o[2]]);
        give(de);
        Ok((dp, dfilm))
    }
}

impl CustomOp3 for UnetOp {
    fn name(&self) -> &'static str {
        "fused-keyframe-unet"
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
        let p = f32_slice(s2, l2, self.name())?;
        let film = f32_slice(s3, l3, self.name())?;
        let (out, saved) = self.forward(x, p, film)?;
        self.saved.keep(saved);
        let g = self.dims.grid;
        Ok((
            CpuStorage::F32(out),
            Shape::from((self.b, g, g, self.dims.outputs)),
        ))
    }

    fn bwd(
        &self,
        x: &Tensor,
        packed: &Tensor,
        film: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let name = self.name();
        let (dp, dfilm) = with_values(x, name, |xs| {
            with_values(packed, name, |ps| {
                with_values(film, name, |fs| {
                    with_values(grad, name, |g| self.backward(xs, ps, fs, g))
                })
            })
        })?;
        Ok((
            None,
            Some(Tensor::from_vec(dp, packed.shape(), packed.device())?),
            Some(Tensor::from_vec(dfilm, film.shape(), film.device())?),
        ))
    }
}

/// The keyframe U-Net's trunk over `x` `(b, grid, grid, inputs)` with the parameters packed
/// as [`UnetDims::sizes`] says and `film` `(b, 5 * 2 * width)` (for each FiLMed BatchNorm in
/// order, each image's scale minus one and shift): `(b, grid, grid, outputs)`. The BatchNorms
/// use the batch's statistics and return them (in the order of [`UNET_NORMS`]: the
/// embedding's, then e2, d2, d3, d4, u16, u32), or with `running` those statistics.
/// Differentiable in `packed` and `film` (the input gets no gradient).
///
/// # Errors
/// Shapes that do not fit, a tensor that is not f32 on the CPU.
pub fn keyframe_unet(
    x: &Tensor,
    packed: &Tensor,
    film: &Tensor,
    dims: UnetDims,
    running: Option<&[BatchStatistics]>,
) -> Result<(Tensor, Option<Vec<BatchStatistics>>)> {
    let (b, h, w, inputs) = x.dims4()?;
    let width = dims.width;
    if h != dims.grid || w != dims.grid || inputs != dims.inputs || !dims.grid.is_multiple_of(4) {
        candle_core::bail!("keyframe_unet: input {:?} does not fit {dims:?}", x.dims());
    }
    let total: usize = dims.sizes().iter().sum();
    if packed.dims() != [total] || film.dims() != [b, UNET_FILMS * 2 * width] {
        candle_core::bail!(
            "keyframe_unet: packed {:?} (want {total}) or FiLM {:?} does not fit {dims:?}",
            packed.dims(),
            film.dims()
        );
    }
    if let Some(r) = running {
        if r.len() != UNET_NORMS || r.iter().any(|(m, v)| m.len() != width || v.len() != width) {
            candle_core::bail!("keyframe_unet: {UNET_NORMS} running statistics of {width}");
        }
    }
    let film_of = |k: usize| match k {
        0 => Some(0),
        k => BLOCKS[k - 1].1,
    };
    let mut norms = Vec::new();
    let bns: Vec<BnOp> = (0..UNET_NORMS)
        .map(|k| {
            let side = if k == 0 {
                dims.grid
            } else {
                dims.side_in(k - 1) / BLOCKS[k - 1].0
            };
            let norm = Arc::new(Kept::new());
            norms.push(norm.clone());
            BnOp {
                b,
                pixels: side * side,
                c: width,
                running: running.map(|r| r[k].clone()),
                film_stride: UNET_FILMS * 2 * width,
                film_at: film_of(k).unwrap_or(0) * 2 * width,
                norm,
            }
        })
        .collect();
    let op = UnetOp {
        dims,
        b,
        bns,
        saved: Kept::new(),
    };
    let y = x
        .contiguous()?
        .apply_op3(&packed.contiguous()?, &film.contiguous()?, op)?;
    if running.is_some() {
        return Ok((y, None));
    }
    let stats = norms
        .iter()
        .map(|n| {
            let n = n.get("fused-keyframe-unet")?;
            Ok((n.mean.clone(), n.var.clone()))
        })
        .collect::<Result<_>>()?;
    Ok((y, Some(stats)))
}
