//! The 3 x 3 convolution (padding 1, stride 1 or 2) as im2col and one matrix product.
use candle_core::{CpuStorage, CustomOp3, Layout, Result, Shape, Tensor};
use rayon::prelude::*;

use super::with_values;
use crate::fused::Kept;
use crate::layer::gemm::{matmul, threads, Mat};
use crate::layer::kernels::simd;
use crate::layer::scratch::{give, take};
use crate::softmax::f32_slice;

/// The sizes of one convolution.
#[derive(Debug, Clone, Copy)]
pub(super) struct Geom {
    pub(super) b: usize,
    pub(super) h: usize,
    pub(super) w: usize,
    pub(super) c: usize,
    pub(super) cout: usize,
    pub(super) stride: usize,
}

impl Geom {
    pub(super) fn oh(&self) -> usize {
        self.h / self.stride
    }
    pub(super) fn ow(&self) -> usize {
        self.w / self.stride
    }
    /// Output pixels of the batch: the rows of the matrix product.
    pub(super) fn rows(&self) -> usize {
        self.b * self.oh() * self.ow()
    }
    /// Inputs of one output pixel: the product's inner size, ordered (dy, dx, channel).
    pub(super) fn k(&self) -> usize {
        9 * self.c
    }
    /// The input pixel that tap `d` (0..3) of output `o` reads along an axis of `n`, if inside.
    #[inline(always)]
    fn tap(&self, o: usize, d: usize, n: usize) -> Option<usize> {
        (o * self.stride + d).checked_sub(1).filter(|&i| i < n)
    }
}

/// Writes the `rows x 9c` patch matrix of `x` (zeros where a tap falls in the padding).
fn im2col(x: &[f32], g: Geom, cols: &mut [f32]) {
    let (k, c, ow) = (g.k(), g.c, g.ow());
    cols.par_chunks_mut(g.oh() * ow * k)
        .zip(x.par_chunks(g.h * g.w * c))
        .for_each(|(cb, xb)| {
            for (p, row) in cb.chunks_exact_mut(k).enumerate() {
                let (i, j) = (p / ow, p % ow);
                for dy in 0..3 {
                    let y = g.tap(i, dy, g.h);
                    for dx in 0..3 {
                        let dst = &mut row[(dy * 3 + dx) * c..(dy * 3 + dx + 1) * c];
                        match (y, g.tap(j, dx, g.w)) {
                            (Some(y), Some(xx)) => {
                                dst.copy_from_slice(&xb[(y * g.w + xx) * c..(y * g.w + xx + 1) * c])
                            }
                            _ => dst.fill(0.0),
                        }
                    }
                }
            }
        });
}

/// Adds each row of the patch-matrix gradient back onto the input pixels it was read from.
fn col2im(dcols: &[f32], g: Geom, dx: &mut [f32]) {
    let (k, c, ow) = (g.k(), g.c, g.ow());
    dx.par_chunks_mut(g.h * g.w * c)
        .zip(dcols.par_chunks(g.oh() * ow * k))
        .for_each(|(xb, cb)| simd(ColToIm { xb, cb, g }));
}

/// One image of [`col2im`], a `pulp::WithSimd` so that its additions use the machine's
/// widest vectors.
struct ColToIm<'a> {
    xb: &'a mut [f32],
    cb: &'a [f32],
    g: Geom,
}

impl pulp::WithSimd for ColToIm<'_> {
    type Output = ();

    #[inline(always)]
    fn with_simd<S: pulp::Simd>(self, _: S) {
        let ColToIm { xb, cb, g } = self;
        let (k, c, ow) = (g.k(), g.c, g.ow());
        xb.fill(0.0);
        for (p, row) in cb.chunks_exact(k).enumerate() {
            let (i, j) = (p / ow, p % ow);
            for dy in 0..3 {
                let Some(y) = g.tap(i, dy, g.h) else { continue };
                for dx in 0..3 {
                    let Some(xx) = g.tap(j, dx, g.w) else {
                        continue;
                    };
                    let src = &row[(dy * 3 + dx) * c..(dy * 3 + dx + 1) * c];
                    let dst = &mut xb[(y * g.w + xx) * c..(y * g.w + xx + 1) * c];
                    dst.iter_mut().zip(src).for_each(|(d, s)| *d += s);
                }
            }
        }
    }
}

/// The convolution's forward pass: the output (`rows x cout`, from the spare pool) and the
/// patch matrix, which the weights' gradient reads.
pub(super) fn conv_forward(x: &[f32], wt: &[f32], bias: &[f32], g: Geom) -> (Vec<f32>, Vec<f32>) {
    let (n, k) = (g.rows(), g.k());
    let mut cols = take(n * k);
    im2col(x, g, &mut cols);
    // The bias first, then the product added onto it.
    let mut y = take(n * g.cout);
    y.chunks_exact_mut(g.cout)
        .for_each(|row| row.copy_from_slice(bias));
    matmul(
        &mut y,
        g.cout,
        Mat::rows(&cols, n, k),
        Mat::rows(wt, g.cout, k).t(),
        true,
        threads(),
    );
    (y, cols)
}

/// Column sums of a row-major matrix of `cols` columns (a bias's gradient).
pub(super) fn column_sums(m: &[f32], cols: usize, out: &mut [f32]) {
    out.fill(0.0);
    for row in m.chunks_exact(cols) {
        out.iter_mut().zip(row).for_each(|(d, v)| *d += v);
    }
}

/// The convolution's backward pass: writes the weights' gradient into `dw` (`cout x 9c`) and
/// the bias's into `db`, and returns the input's (from the spare pool).
pub(super) fn conv_backward(
    cols: &[f32],
    wt: &[f32],
    g: Geom,
    dy: &[f32],
    dw: &mut [f32],
    db: &mut [f32],
) -> Vec<f32> {
    let (n, k, cout) = (g.rows(), g.k(), g.cout);
    let par = threads();
    column_sums(dy, cout, db);
    let dym = Mat::rows(dy, n, cout);
    matmul(dw, k, dym.t(), Mat::rows(cols, n, k), false, par);
    let mut dcols = take(n * k);
    matmul(&mut dcols, k, dym, Mat::rows(wt, cout, k), false, par);
    let mut dx = take(g.b * g.h * g.w * g.c);
    col2im(&dcols, g, &mut dx);
    give(dcols);
    dx
}

/// The patch matrix of a forward pass, kept for the weights' gradient (back to the spare
/// pool when the graph is dropped).
struct Cols(Vec<f32>);

impl Drop for Cols {
    fn drop(&mut self) {
        give(std::mem::take(&mut self.0));
    }
}

struct Conv3x3Op {
    g: Geom,
    cols: Kept<Cols>,
}

impl CustomOp3 for Conv3x3Op {
    fn name(&self) -> &'static str {
        "fused-conv3x3"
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
        let g = self.g;
        let x = f32_slice(s1, l1, self.name())?;
        let wt = f32_slice(s2, l2, self.name())?;
        let bias = f32_slice(s3, l3, self.name())?;
        let (y, cols) = conv_forward(x, wt, bias, g);
        self.cols.keep(Cols(cols));
        Ok((
            CpuStorage::F32(y),
            Shape::from((g.b, g.oh(), g.ow(), g.cout)),
        ))
    }

    fn bwd(
        &self,
        x: &Tensor,
        weight: &Tensor,
        bias: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let g = self.g;
        let cols = self.cols.get(self.name())?;
        let (k, cout) = (g.k(), g.cout);
        let (dx, dw, db) = with_values(grad, self.name(), |dy| {
            with_values(weight, self.name(), |wt| {
                let mut db = vec![0f32; cout];
                let mut dw = vec![0f32; cout * k];
                let dx = conv_backward(&cols.0, wt, g, dy, &mut dw, &mut db);
                Ok((dx, dw, db))
            })
        })?;
        Ok((
            Some(Tensor::from_vec(dx, x.shape(), x.device())?),
            Some(Tensor::from_vec(dw, weight.shape(), weight.device())?),
            Some(Tensor::from_vec(db, bias.shape(), bias.device())?),
        ))
    }
}

/// A 3 x 3 convolution with padding 1 and stride 1 or 2: `x` `(b, h, w, cin)` (even `h` and
/// `w` for stride 2), `weight` `(cout, 9 cin)` ordered (dy, dx, channel) as the rows of a
/// Linear over the nine taps, `bias` `(cout)`; the result is `(b, h / stride, w / stride,
/// cout)`. Differentiable in all three.
///
/// # Errors
/// Shapes that do not fit together, a stride other than 1 or 2, a tensor that is not f32 on
/// the CPU.
pub fn conv3x3(x: &Tensor, weight: &Tensor, bias: &Tensor, stride: usize) -> Result<Tensor> {
    let (b, h, w, c) = x.dims4()?;
    let (cout, k) = weight.dims2()?;
    if k != 9 * c || bias.dims() != [cout] {
        candle_core::bail!(
            "conv3x3: weight {:?} and bias {:?} do not fit {c} input channels",
            weight.dims(),
            bias.dims()
        );
    }
    if !(stride == 1 || stride == 2 && h.is_multiple_of(2) && w.is_multiple_of(2)) {
        candle_core::bail!("conv3x3: stride {stride} over {h} x {w}");
    }
    let op = Conv3x3Op {
        g: Geom {
            b,
            h,
            w,
            c,
            cout,
            stride,
        },
        cols: Kept::new(),
    };
    x.contiguous()?
        .apply_op3(&weight.contiguous()?, &bias.contiguous()?, op)
}
