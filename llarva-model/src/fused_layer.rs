//! A whole Llama decoder layer as one candle op with a hand-written backward pass.
//!
//! The per-op fused kernels of [`crate::fused`] removed the passes of a softmax built from
//! separate ops, but a training step still spent about half its time outside the matmuls:
//! candle's autograd gives every node a fresh gradient tensor and adds into it, every
//! elementwise op and every transposed copy allocates, and each of them is a pass over memory.
//! This op computes the layer (RMSNorm, the q/k/v projections, rotary embeddings, causal
//! grouped-query attention, the output projection and residual, RMSNorm, the SwiGLU MLP and
//! residual) in plain loops around `gemm` calls that read strided operands in place, keeps
//! the activations its backward pass needs, and computes the gradients of the input and of
//! every weight in one pass, accumulating straight into their buffers.
//!
//! The weights enter as one packed vector (`Tensor::cat` of the flattened weights: candle's
//! autograd splits the packed gradient back onto each weight), so the op is an ordinary
//! two-input custom op and every gradient reaches `backward()` as with any other op.
//! [`crate::Kernels::Layer`] selects it; layers with LoRA adapters or biases use the per-op
//! kernels. The tests compare values and gradients with the plain-op reference.
//!
//! Two things keep the loops between the products cheap. They are compiled once per
//! instruction set and picked at run time (`pulp`), since a default build targets baseline
//! x86-64 and its SSE2 loops are a quarter as wide as AVX-512's. And the large buffers of a
//! pass are reused from one pass to the next on a thread, unzeroed ([`take`], [`give`]): a
//! training step's buffers recur with the same sizes, and zeroing fresh ones cost a tenth of
//! the step. In unoptimised builds a reused buffer is filled with NaN, so that the tests
//! catch a value read before it was written.
use candle_core::{CpuStorage, CustomOp2, Layout, Result, Shape, Tensor};
use gemm::Parallelism;
use rayon::prelude::*;

use crate::fused::Kept;
use crate::softmax::f32_slice;

/// The dimensions of one decoder layer.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct LayerDims {
    /// Model width.
    pub d: usize,
    /// Query heads.
    pub heads: usize,
    /// Key/value heads (a divisor of `heads`).
    pub kv_heads: usize,
    /// Width of one head.
    pub head_dim: usize,
    /// MLP width.
    pub ffn: usize,
    /// RMSNorm epsilon.
    pub eps: f32,
}

impl LayerDims {
    fn qw(&self) -> usize {
        self.heads * self.head_dim
    }

    fn kvw(&self) -> usize {
        self.kv_heads * self.head_dim
    }

    /// Sizes of the packed weights, in order: input norm, q, k, v, o, post-attention norm,
    /// gate, up, down (each Linear `out x in`, row-major).
    pub fn sizes(&self) -> [usize; 9] {
        let (d, qw, kvw, f) = (self.d, self.qw(), self.kvw(), self.ffn);
        [d, qw * d, kvw * d, kvw * d, d * qw, d, f * d, f * d, d * f]
    }

    fn packed_len(&self) -> usize {
        self.sizes().iter().sum()
    }

    /// Where `q` (then `k`, `v`) and where `gate` (then `up`) start in the packed weights.
    fn offsets(&self) -> (usize, usize) {
        let s = self.sizes();
        (s[0], s[..6].iter().sum())
    }
}

/// The layer's weights as nine slices (input norm, q, k, v, o, post-attention norm, gate, up,
/// down; each Linear `out x in`, row-major): parts of the packed vector, or the weight
/// tensors' own storage.
struct Weights<'a> {
    ln1: &'a [f32],
    wq: &'a [f32],
    wk: &'a [f32],
    wv: &'a [f32],
    wo: &'a [f32],
    ln2: &'a [f32],
    wg: &'a [f32],
    wu: &'a [f32],
    wd: &'a [f32],
    /// q, k and v side by side (`(qw + 2 kvw) x d`), and gate and up (`2 ffn x d`), when they
    /// lie so in memory (the packed vector): one product each instead of three and two.
    wqkv: Option<&'a [f32]>,
    wgu: Option<&'a [f32]>,
}

impl<'a> Weights<'a> {
    /// The nine slices of `parts`, checked against the layer's sizes.
    fn new(parts: &[&'a [f32]], dims: &LayerDims) -> Result<Weights<'a>> {
        let sizes = dims.sizes();
        if parts.len() != 9 || parts.iter().zip(sizes).any(|(p, n)| p.len() != n) {
            candle_core::bail!(
                "decoder layer: weights of {:?} for a layer of {sizes:?}",
                parts.iter().map(|p| p.len()).collect::<Vec<_>>()
            );
        }
        Ok(Weights {
            ln1: parts[0],
            wq: parts[1],
            wk: parts[2],
            wv: parts[3],
            wo: parts[4],
            ln2: parts[5],
            wg: parts[6],
            wu: parts[7],
            wd: parts[8],
            wqkv: None,
            wgu: None,
        })
    }

    /// The slices of the packed vector.
    fn split(packed: &'a [f32], dims: &LayerDims) -> Result<Weights<'a>> {
        if packed.len() != dims.packed_len() {
            candle_core::bail!(
                "decoder layer: {} packed weights for a layer of {}",
                packed.len(),
                dims.packed_len()
            );
        }
        let mut parts = Vec::with_capacity(9);
        let mut rest = packed;
        for n in dims.sizes() {
            let (head, tail) = rest.split_at(n);
            parts.push(head);
            rest = tail;
        }
        let (s_q, s_gu) = dims.offsets();
        let (w3, f) = (dims.qw() + 2 * dims.kvw(), dims.ffn);
        Ok(Weights {
            wqkv: Some(&packed[s_q..s_q + w3 * dims.d]),
            wgu: Some(&packed[s_gu..s_gu + 2 * f * dims.d]),
            ..Weights::new(&parts, dims)?
        })
    }
}

// ---------------------------------------------------------------------------------------------
// Strided matrix products on `gemm`

/// A strided view of a matrix: element `(i, j)` is `data[i * rs + j * cs]`.
#[derive(Clone, Copy)]
struct Mat<'a> {
    data: &'a [f32],
    rows: usize,
    cols: usize,
    rs: usize,
    cs: usize,
}

impl<'a> Mat<'a> {
    /// A row-major `rows x cols` matrix.
    fn rows(data: &'a [f32], rows: usize, cols: usize) -> Mat<'a> {
        Mat {
            data,
            rows,
            cols,
            rs: cols,
            cs: 1,
        }
    }

    /// A `rows x cols` block of a row-major matrix of row stride `rs`, from `data`'s start.
    fn block(data: &'a [f32], rows: usize, cols: usize, rs: usize) -> Mat<'a> {
        Mat {
            data,
            rows,
            cols,
            rs,
            cs: 1,
        }
    }

    /// The transpose (no copy).
    fn t(self) -> Mat<'a> {
        Mat {
            rows: self.cols,
            cols: self.rows,
            rs: self.cs,
            cs: self.rs,
            ..self
        }
    }

    fn fits(&self) -> bool {
        self.rows == 0
            || self.cols == 0
            || (self.rows - 1) * self.rs + (self.cols - 1) * self.cs < self.data.len()
    }
}

/// `dst = a b` (or `dst += a b` with `accumulate`), `dst` row-major with row stride `dst_rs`.
///
/// The crate's only `unsafe`: `gemm` takes raw pointers and strides, which lets every product
/// read transposed and strided operands in place; the shapes are checked against the slices
/// first, and a mismatch panics (a bug of this module, never of the input).
#[allow(unsafe_code)]
fn matmul(
    dst: &mut [f32],
    dst_rs: usize,
    a: Mat,
    b: Mat,
    accumulate: bool,
    parallelism: Parallelism,
) {
    let (m, k, n) = (a.rows, a.cols, b.cols);
    assert!(
        b.rows == k
            && a.fits()
            && b.fits()
            && (m == 0 || n == 0 || (m - 1) * dst_rs + n <= dst.len()),
        "decoder layer: matmul of {}x{} by {}x{} does not fit",
        a.rows,
        a.cols,
        b.rows,
        b.cols
    );
    if m == 0 || n == 0 {
        return;
    }
    if k == 0 {
        if !accumulate {
            for row in dst.chunks_mut(dst_rs).take(m) {
                row[..n].iter_mut().for_each(|v| *v = 0.0);
            }
        }
        return;
    }
    // SAFETY: the assertion above keeps every element gemm reads (`a`, `b`) or writes (`dst`:
    // `m` rows of `n` at stride `dst_rs`) inside its slice; `dst` is borrowed mutably, so it
    // aliases neither operand.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            dst.as_mut_ptr(),
            1,
            dst_rs as isize,
            accumulate,
            a.data.as_ptr(),
            a.cs as isize,
            a.rs as isize,
            b.data.as_ptr(),
            b.cs as isize,
            b.rs as isize,
            1.0,
            1.0,
            false,
            false,
            false,
            parallelism,
        );
    }
}

fn threads() -> Parallelism {
    match candle_core::utils::get_num_threads() {
        0 | 1 => Parallelism::None,
        n => Parallelism::Rayon(n),
    }
}

/// Rows per task of the row-parallel loops.
const ROW_CHUNK: usize = 64;

// ---------------------------------------------------------------------------------------------
// Spare buffers

thread_local! {
    /// Buffers of the layer's passes that have served and wait to serve again on this thread.
    static SPARE: std::cell::RefCell<Vec<Vec<f32>>> = const { std::cell::RefCell::new(Vec::new()) };
}

/// Buffers smaller than this many values are allocated afresh: zeroing them costs little.
const SPARE_MIN: usize = 1 << 12;

/// The most values the spare buffers of one thread hold (256 MiB, more than a training step
/// of llarva-tiny at 256 positions and batch 8 leaves); beyond it the smallest go.
const SPARE_MAX: usize = 1 << 26;

/// A buffer of `n` values whose contents are unspecified: a spare buffer's old values (or
/// zeros), so the caller writes every value before it reads any. A training step's large
/// buffers recur with the same sizes at every step; reusing them saves zeroing fresh memory
/// (calloc's memset, or the kernel's page faults), about a tenth of a step.
fn take(n: usize) -> Vec<f32> {
    if n < SPARE_MIN {
        return vec![0f32; n];
    }
    let spare = SPARE
        .try_with(|spare| {
            let mut spare = spare.borrow_mut();
            // The smallest that holds `n`, if it is no more than twice as large.
            let best = spare
                .iter()
                .enumerate()
                .filter(|(_, v)| v.capacity() >= n && v.capacity() <= 2 * n)
                .min_by_key(|(_, v)| v.capacity())
                .map(|(i, _)| i);
            best.map(|i| spare.swap_remove(i))
        })
        .ok()
        .flatten();
    match spare {
        Some(mut v) => {
            v.truncate(n);
            v.resize(n, 0.0);
            // Tests run unoptimised: there a reused buffer holds NaN, so that a value read
            // before it was written shows in the results.
            if cfg!(debug_assertions) {
                v.fill(f32::NAN);
            }
            v
        }
        None => vec![0f32; n],
    }
}

/// Hands `v` back for a later [`take`] on this thread.
fn give(v: Vec<f32>) {
    if v.capacity() < SPARE_MIN {
        return;
    }
    // At a thread's exit the pool may be gone already: then `v` is simply freed.
    let _ = SPARE.try_with(|spare| {
        let mut spare = spare.borrow_mut();
        spare.push(v);
        let mut total: usize = spare.iter().map(Vec::capacity).sum();
        while total > SPARE_MAX {
            let Some((i, _)) = spare.iter().enumerate().min_by_key(|(_, v)| v.capacity()) else {
                break;
            };
            total -= spare.swap_remove(i).capacity();
        }
    });
}

// ---------------------------------------------------------------------------------------------
// Pieces

/// RMSNorm of each row of `x` (width `d`): returns `x * s * w` and `s = 1 / rms`.
fn rms_forward(x: &[f32], w: &[f32], d: usize, eps: f32) -> (Vec<f32>, Vec<f32>) {
    let rows = x.len() / d;
    let mut y = take(x.len());
    let mut s = take(rows);
    let body = |((y, s), x): ((&mut [f32], &mut [f32]), &[f32])| {
        simd(RmsRows { y, s, x, w, eps });
    };
    if rows <= ROW_CHUNK {
        // A few rows (a decoding step): handing them to the pool costs more than they do.
        body(((&mut y, &mut s), x));
    } else {
        y.par_chunks_mut(d * ROW_CHUNK)
            .zip(s.par_chunks_mut(ROW_CHUNK))
            .zip(x.par_chunks(d * ROW_CHUNK))
            .for_each(body);
    }
    (y, s)
}

/// The backward pass of [`rms_forward`]: adds the input gradient to `dx` and returns the
/// weight's gradient.
fn rms_backward(x: &[f32], s: &[f32], w: &[f32], dy: &[f32], dx: &mut [f32], d: usize) -> Vec<f32> {
    let partial: Vec<Vec<f32>> = dx
        .par_chunks_mut(d * ROW_CHUNK)
        .zip(x.par_chunks(d * ROW_CHUNK))
        .zip(dy.par_chunks(d * ROW_CHUNK))
        .zip(s.par_chunks(ROW_CHUNK))
        .map(|(((dx, x), dy), s)| simd(RmsBackRows { dx, x, dy, s, w }))
        .collect();
    let mut dw = vec![0f32; d];
    for p in partial {
        dw.iter_mut().zip(p).for_each(|(a, b)| *a += b);
    }
    dw
}

/// Rotates the first `heads` heads (width `hd`) of every row (stride `stride`) in place, row
/// `n` at position `n % t` of the tables (`t x hd / 2`); `inverse` rotates by minus the angle.
#[allow(clippy::too_many_arguments)]
fn rope_in_place(
    x: &mut [f32],
    stride: usize,
    heads: usize,
    hd: usize,
    t: usize,
    cos: &[f32],
    sin: &[f32],
    inverse: bool,
) {
    let half = hd / 2;
    let sign = if inverse { -1f32 } else { 1.0 };
    let body = |(chunk, rows): (usize, &mut [f32])| {
        simd(RopeRows {
            rows,
            stride,
            width: heads * hd,
            half,
            first: chunk * ROW_CHUNK,
            t,
            cos,
            sin,
            sign,
        });
    };
    if x.len() <= stride * ROW_CHUNK {
        body((0, x));
    } else {
        x.par_chunks_mut(stride * ROW_CHUNK)
            .enumerate()
            .for_each(body);
    }
}

/// `e^x` to about 2e-7 relative for `x` in `[-87, 88]` (clamped outside), in branch-free
/// arithmetic the compiler vectorises: `2^(x log2 e)` split into an integer power (the
/// exponent bits) and a polynomial of the fraction.
#[inline(always)]
fn fast_exp(x: f32) -> f32 {
    let y = x.clamp(-87.0, 88.0) * std::f32::consts::LOG2_E;
    // Round to nearest through the float format's 23 fraction bits: the low bits of `m` then
    // hold `n + 2^22`, which gives the exponent bits without a float-to-int conversion (whose
    // saturating semantics keep the loop from vectorising).
    let m = y + 12_582_912.0;
    let n = m - 12_582_912.0;
    let f = y - n;
    // 2^f on [-0.5, 0.5]: the Taylor series of e^(f ln 2) to degree 6.
    let p = 1.0
        + f * (std::f32::consts::LN_2
            + f * (0.240_226_5
                + f * (0.055_504_11
                    + f * (0.009_618_129 + f * (0.001_333_355 + f * 0.000_154_035)))));
    p * f32::from_bits(m.to_bits().wrapping_sub(0x4B40_0000 - 127) << 23)
}

#[inline(always)]
fn sigmoid(x: f32) -> f32 {
    1.0 / (1.0 + fast_exp(-x))
}

/// Lanes of the reductions below: independent partial results, so that they vectorise.
const LANES: usize = 16;

#[inline(always)]
fn max_of(xs: &[f32]) -> f32 {
    let mut acc = [f32::NEG_INFINITY; LANES];
    let chunks = xs.chunks_exact(LANES);
    let tail = chunks.remainder();
    for c in chunks {
        for (a, &v) in acc.iter_mut().zip(c) {
            *a = a.max(v);
        }
    }
    tail.iter()
        .chain(&acc)
        .fold(f32::NEG_INFINITY, |m, &v| m.max(v))
}

#[inline(always)]
fn dot(a: &[f32], b: &[f32]) -> f32 {
    let mut acc = [0f32; LANES];
    let (ca, cb) = (a.chunks_exact(LANES), b.chunks_exact(LANES));
    let tail: f32 = ca
        .remainder()
        .iter()
        .zip(cb.remainder())
        .map(|(x, y)| x * y)
        .sum();
    for (x, y) in ca.zip(cb) {
        for i in 0..LANES {
            acc[i] += x[i] * y[i];
        }
    }
    tail + acc.iter().sum::<f32>()
}

/// `softmax(scale * row)` over the first `visible` values of `row` in place.
#[inline(always)]
fn softmax_prefix(row: &mut [f32], visible: usize, scale: f32) {
    let ys = &mut row[..visible];
    let max = max_of(ys);
    let mut acc = [0f32; LANES];
    let mut chunks = ys.chunks_exact_mut(LANES);
    for c in &mut chunks {
        for (a, y) in acc.iter_mut().zip(c.iter_mut()) {
            *y = fast_exp((*y - max) * scale);
            *a += *y;
        }
    }
    let mut sum: f32 = acc.iter().sum();
    for y in chunks.into_remainder() {
        *y = fast_exp((*y - max) * scale);
        sum += *y;
    }
    let inv = if sum > 0.0 { 1.0 / sum } else { 0.0 };
    ys.iter_mut().for_each(|y| *y *= inv);
}

// ---------------------------------------------------------------------------------------------
// Loops compiled for this CPU

/// Runs `op` compiled for the best instruction set of this CPU (AVX-512, AVX2, or the build's
/// baseline), picked at run time: a default build targets baseline x86-64, whose SSE2 loops are
/// a quarter as wide as AVX-512's. Each kernel below is a `pulp::WithSimd` whose `with_simd`,
/// and every helper it calls, is `#[inline(always)]`, so that the whole loop is compiled into
/// each copy (a closure would not be: it stays a function of its own, compiled for the
/// baseline). None of them uses fused multiply-adds, so every copy computes the same values.
#[inline(always)]
fn simd<Op: pulp::WithSimd>(op: Op) -> Op::Output {
    pulp::Arch::new().dispatch(op)
}

/// [`simd`] with vectors of at most 256 bits (AVX2), for the decoding step's kernels: their
/// dot products over a few hundred values are bound by latency and memory, and measured
/// faster with AVX2 than with AVX-512.
#[inline(always)]
fn simd256<Op: pulp::WithSimd>(op: Op) -> Op::Output {
    #[cfg(target_arch = "x86_64")]
    if let Some(v3) = pulp::x86::V3::try_new() {
        return pulp::Simd::vectorize(v3, op);
    }
    simd(op)
}

/// RMSNorm of rows: `y = x * s * w` with `s = 1 / rms(x)`, rows of `w.len()`.
struct RmsRows<'a> {
    y: &'a mut [f32],
    s: &'a mut [f32],
    x: &'a [f32],
    w: &'a [f32],
    eps: f32,
}

impl pulp::WithSimd for RmsRows<'_> {
    type Output = ();

    #[inline(always)]
    fn with_simd<S: pulp::Simd>(self, _: S) {
        let RmsRows { y, s, x, w, eps } = self;
        let d = w.len();
        for ((yr, sr), xr) in y.chunks_exact_mut(d).zip(s).zip(x.chunks_exact(d)) {
            *sr = 1.0 / (dot(xr, xr) / d as f32 + eps).sqrt();
            for ((y, &x), &w) in yr.iter_mut().zip(xr).zip(w) {
                *y = x * *sr * w;
            }
        }
    }
}

/// The backward pass of [`RmsRows`]: adds the input gradient to `dx` and returns these rows'
/// share of the weight's gradient.
struct RmsBackRows<'a> {
    dx: &'a mut [f32],
    x: &'a [f32],
    dy: &'a [f32],
    s: &'a [f32],
    w: &'a [f32],
}

impl pulp::WithSimd for RmsBackRows<'_> {
    type Output = Vec<f32>;

    #[inline(always)]
    fn with_simd<S: pulp::Simd>(self, _: S) -> Vec<f32> {
        let RmsBackRows { dx, x, dy, s, w } = self;
        let d = w.len();
        let mut dw = vec![0f32; d];
        let mut wdy = vec![0f32; d];
        for (((dxr, xr), dyr), &sr) in dx
            .chunks_exact_mut(d)
            .zip(x.chunks_exact(d))
            .zip(dy.chunks_exact(d))
            .zip(s)
        {
            for i in 0..d {
                dw[i] += dyr[i] * xr[i] * sr;
                wdy[i] = dyr[i] * w[i];
            }
            let k = sr * sr * sr * dot(&wdy, xr) / d as f32;
            for i in 0..d {
                dxr[i] += sr * wdy[i] - k * xr[i];
            }
        }
        dw
    }
}

/// Rotary embedding of rows (stride `stride`) in place: the first `width` values of each, in
/// heads of `2 half`; row `r` at position `(first + r) % t` of the tables (`t x half`), the
/// angle multiplied by `sign`.
struct RopeRows<'a> {
    rows: &'a mut [f32],
    stride: usize,
    width: usize,
    half: usize,
    first: usize,
    t: usize,
    cos: &'a [f32],
    sin: &'a [f32],
    sign: f32,
}

impl pulp::WithSimd for RopeRows<'_> {
    type Output = ();

    #[inline(always)]
    fn with_simd<S: pulp::Simd>(self, _: S) {
        let RopeRows {
            rows,
            stride,
            width,
            half,
            first,
            t,
            cos,
            sin,
            sign,
        } = self;
        for (r, row) in rows.chunks_exact_mut(stride).enumerate() {
            let pos = (first + r) % t;
            let c = &cos[pos * half..(pos + 1) * half];
            let s = &sin[pos * half..(pos + 1) * half];
            for head in row[..width].chunks_exact_mut(2 * half) {
                let (x1, x2) = head.split_at_mut(half);
                for i in 0..half {
                    let (a, b, si) = (x1[i], x2[i], sign * s[i]);
                    x1[i] = a * c[i] - b * si;
                    x2[i] = b * c[i] + a * si;
                }
            }
        }
    }
}

/// Softmax of score rows (stride `stride`) in place, scaled by `scale`: row `i` over its first
/// `visible + i` values (`causal`) or `visible`, the rest of the row zeroed.
struct SoftmaxRows<'a> {
    rows: &'a mut [f32],
    stride: usize,
    visible: usize,
    causal: bool,
    scale: f32,
}

impl pulp::WithSimd for SoftmaxRows<'_> {
    type Output = ();

    #[inline(always)]
    fn with_simd<S: pulp::Simd>(self, _: S) {
        let SoftmaxRows {
            rows,
            stride,
            visible,
            causal,
            scale,
        } = self;
        for (i, row) in rows.chunks_exact_mut(stride).enumerate() {
            let visible = if causal { visible + i } else { visible };
            softmax_prefix(row, visible, scale);
            row[visible..].iter_mut().for_each(|v| *v = 0.0);
        }
    }
}

/// The backward pass of a softmax: each row of `ds` (`keys` wide) holds the probabilities'
/// gradient and becomes the scores' gradient, `scale * p * (ds - ds . p)`, with the
/// probabilities `p` in rows of stride `stride`.
struct SoftmaxBackRows<'a> {
    ds: &'a mut [f32],
    p: &'a [f32],
    keys: usize,
    stride: usize,
    scale: f32,
}

impl pulp::WithSimd for SoftmaxBackRows<'_> {
    type Output = ();

    #[inline(always)]
    fn with_simd<S: pulp::Simd>(self, _: S) {
        let SoftmaxBackRows {
            ds,
            p,
            keys,
            stride,
            scale,
        } = self;
        for (drow, prow) in ds.chunks_exact_mut(keys).zip(p.chunks(stride)) {
            let prow = &prow[..keys];
            let dp = dot(drow, prow);
            for (d, &pv) in drow.iter_mut().zip(prow) {
                *d = scale * pv * (*d - dp);
            }
        }
    }
}

/// SwiGLU of rows: `m = silu(g) * u` for rows of `gu` holding `g` then `u` (`f` each).
struct SwigluRows<'a> {
    m: &'a mut [f32],
    gu: &'a [f32],
    f: usize,
}

impl pulp::WithSimd for SwigluRows<'_> {
    type Output = ();

    #[inline(always)]
    fn with_simd<S: pulp::Simd>(self, _: S) {
        let SwigluRows { m, gu, f } = self;
        for (mr, gur) in m.chunks_exact_mut(f).zip(gu.chunks_exact(2 * f)) {
            let (g, u) = gur.split_at(f);
            for ((m, &g), &u) in mr.iter_mut().zip(g).zip(u) {
                *m = g * sigmoid(g) * u;
            }
        }
    }
}

/// The backward pass of [`SwigluRows`]: the gradients of `g` and `u` (rows of `dgu`) from the
/// output's gradient `dm`.
struct SwigluBackRows<'a> {
    dgu: &'a mut [f32],
    dm: &'a [f32],
    gu: &'a [f32],
    f: usize,
}

impl pulp::WithSimd for SwigluBackRows<'_> {
    type Output = ();

    #[inline(always)]
    fn with_simd<S: pulp::Simd>(self, _: S) {
        let SwigluBackRows { dgu, dm, gu, f } = self;
        for ((dgur, dmr), gur) in dgu
            .chunks_exact_mut(2 * f)
            .zip(dm.chunks_exact(f))
            .zip(gu.chunks_exact(2 * f))
        {
            let (dg, du) = dgur.split_at_mut(f);
            let (g, u) = gur.split_at(f);
            for i in 0..f {
                let sg = sigmoid(g[i]);
                du[i] = dmr[i] * g[i] * sg;
                dg[i] = dmr[i] * u[i] * sg * (1.0 + g[i] * (1.0 - sg));
            }
        }
    }
}

/// Copies per-head blocks (`batch x heads x t x hd`) into columns `col..col + heads * hd` of
/// rows of stride `stride` (`batch * t` rows).
fn heads_to_rows(
    blocks: &[f32],
    out: &mut [f32],
    stride: usize,
    col: usize,
    heads: usize,
    t: usize,
    hd: usize,
) {
    out.par_chunks_mut(stride * t)
        .zip(blocks.par_chunks(heads * t * hd))
        .for_each(|(rows, bl)| {
            for h in 0..heads {
                for i in 0..t {
                    let src = &bl[(h * t + i) * hd..(h * t + i + 1) * hd];
                    let at = i * stride + col + h * hd;
                    rows[at..at + hd].copy_from_slice(src);
                }
            }
        });
}

/// Query rows per block of the causal attention: block `i` reads keys `0..(i + 1) * QB` only,
/// so the products skip most of the masked half.
const QB: usize = 64;

/// The query blocks of `t` positions: `(first row, rows, visible keys)`.
fn query_blocks(t: usize) -> impl Iterator<Item = (usize, usize, usize)> {
    (0..t.div_ceil(QB)).map(move |i| {
        let r0 = i * QB;
        let rows = QB.min(t - r0);
        (r0, rows, r0 + rows)
    })
}

/// One head's forward attention: `p` (`t x t`) gets the causal probabilities, `y` (`t x hd`)
/// the output.
fn head_forward(p: &mut [f32], y: &mut [f32], q: Mat, k: Mat, v: Mat, scale: f32) {
    let (t, hd) = (q.rows, q.cols);
    for (r0, rows, keys) in query_blocks(t) {
        let qb = Mat::block(&q.data[r0 * q.rs..], rows, hd, q.rs);
        let kb = Mat::block(k.data, keys, hd, k.rs);
        matmul(&mut p[r0 * t..], t, qb, kb.t(), false, Parallelism::None);
        simd(SoftmaxRows {
            rows: &mut p[r0 * t..(r0 + rows) * t],
            stride: t,
            visible: r0 + 1,
            causal: true,
            scale,
        });
        let pb = Mat::block(&p[r0 * t..], rows, keys, t);
        let vb = Mat::block(v.data, keys, hd, v.rs);
        matmul(&mut y[r0 * hd..], hd, pb, vb, false, Parallelism::None);
    }
}

/// One head's backward attention. `dy` is the output's gradient; `dq` (`t x hd`) is written,
/// `dk` and `dv` (`t x hd`) are accumulated into (`accumulate`) or written. `ds` is scratch of
/// `t x t`.
#[allow(clippy::too_many_arguments)]
fn head_backward(
    p: &[f32],
    dy: Mat,
    q: Mat,
    k: Mat,
    v: Mat,
    dq: &mut [f32],
    dk: &mut [f32],
    dv: &mut [f32],
    ds: &mut [f32],
    accumulate: bool,
    scale: f32,
) {
    let (t, hd) = (q.rows, q.cols);
    if !accumulate {
        dk.iter_mut().for_each(|x| *x = 0.0);
        dv.iter_mut().for_each(|x| *x = 0.0);
    }
    for (r0, rows, keys) in query_blocks(t) {
        let pb = Mat::block(&p[r0 * t..], rows, keys, t);
        let dyb = Mat::block(&dy.data[r0 * dy.rs..], rows, hd, dy.rs);
        let qb = Mat::block(&q.data[r0 * q.rs..], rows, hd, q.rs);
        let kb = Mat::block(k.data, keys, hd, k.rs);
        let vb = Mat::block(v.data, keys, hd, v.rs);
        // dv[..keys] += p_b^T dy_b; ds_b = p_b (dy_b v^T - rowsum(.. p_b)) scale.
        matmul(dv, hd, pb.t(), dyb, true, Parallelism::None);
        matmul(ds, keys, dyb, vb.t(), false, Parallelism::None);
        simd(SoftmaxBackRows {
            ds: &mut ds[..rows * keys],
            p: &p[r0 * t..],
            keys,
            stride: t,
            scale,
        });
        let dsb = Mat::rows(&ds[..rows * keys], rows, keys);
        matmul(&mut dq[r0 * hd..], hd, dsb, kb, false, Parallelism::None);
        matmul(dk, hd, dsb.t(), qb, true, Parallelism::None);
    }
}

// ---------------------------------------------------------------------------------------------
// The layer

/// What the forward pass keeps for the backward pass (its buffers go back to [`give`] when
/// dropped).
#[derive(Debug)]
struct Saved {
    /// Normed input, `n x d`.
    a: Vec<f32>,
    /// 1 / rms of the input rows.
    s1: Vec<f32>,
    /// Rotated queries, rotated keys and values side by side, `n x (qw + 2 kvw)`.
    qkv: Vec<f32>,
    /// Attention probabilities, `batch x heads x t x t`.
    p: Vec<f32>,
    /// Attention output before `o_proj`, `n x qw`.
    y: Vec<f32>,
    /// The residual stream after attention, `n x d`, its 1 / rms and its normed version.
    h: Vec<f32>,
    s2: Vec<f32>,
    c: Vec<f32>,
    /// Gate and up projections side by side, `n x 2 ffn`, and `silu(gate) * up`, `n x ffn`.
    gu: Vec<f32>,
    m: Vec<f32>,
}

impl Drop for Saved {
    fn drop(&mut self) {
        for v in [
            &mut self.a,
            &mut self.s1,
            &mut self.qkv,
            &mut self.p,
            &mut self.y,
            &mut self.h,
            &mut self.s2,
            &mut self.c,
            &mut self.gu,
            &mut self.m,
        ] {
            give(std::mem::take(v));
        }
    }
}

/// The layer's forward pass over `batch` sequences of `t` positions (`x`: `batch * t x d`).
fn forward(
    x: &[f32],
    w: &Weights,
    dims: &LayerDims,
    t: usize,
    cos: &[f32],
    sin: &[f32],
) -> Result<(Vec<f32>, Saved)> {
    let LayerDims {
        d,
        heads,
        kv_heads,
        head_dim: hd,
        ffn: f,
        eps,
    } = *dims;
    let (qw, kvw) = (dims.qw(), dims.kvw());
    let w3 = qw + 2 * kvw;
    let n = x.len() / d;
    if n % t != 0 || x.len() % d != 0 {
        candle_core::bail!(
            "decoder layer: {} values for rows of {d} in sequences of {t}",
            x.len()
        );
    }
    let batch = n / t;
    let rep = heads / kv_heads;
    let par = threads();
    let scale = 1.0 / (hd as f32).sqrt();

    let (a, s1) = rms_forward(x, w.ln1, d, eps);
    // q, k and v side by side in one buffer (rows of `w3`), gate and up likewise.
    let mut qkv = take(n * w3);
    let am = Mat::rows(&a, n, d);
    match w.wqkv {
        Some(wqkv) => matmul(&mut qkv, w3, am, Mat::rows(wqkv, w3, d).t(), false, par),
        None => {
            for (col, wm, rows) in [(0, w.wq, qw), (qw, w.wk, kvw), (qw + kvw, w.wv, kvw)] {
                let wm = Mat::rows(wm, rows, d).t();
                matmul(&mut qkv[col..], w3, am, wm, false, par);
            }
        }
    }
    rope_in_place(&mut qkv, w3, heads + kv_heads, hd, t, cos, sin, false);

    // One task per (sequence, query head).
    let mut p = take(batch * heads * t * t);
    let mut y_heads = take(batch * heads * t * hd);
    p.par_chunks_mut(t * t)
        .zip(y_heads.par_chunks_mut(t * hd))
        .enumerate()
        .for_each(|(task, (ps, ys))| {
            let (bi, h) = (task / heads, task % heads);
            let j = h / rep;
            let rows = &qkv[bi * t * w3..];
            let qb = Mat::block(&rows[h * hd..], t, hd, w3);
            let kb = Mat::block(&rows[qw + j * hd..], t, hd, w3);
            let vb = Mat::block(&rows[qw + kvw + j * hd..], t, hd, w3);
            head_forward(ps, ys, qb, kb, vb, scale);
        });
    let mut y = take(n * qw);
    heads_to_rows(&y_heads, &mut y, qw, 0, heads, t, hd);
    give(y_heads);

    let mut h = take(n * d);
    h.copy_from_slice(x);
    matmul(
        &mut h,
        d,
        Mat::rows(&y, n, qw),
        Mat::rows(w.wo, d, qw).t(),
        true,
        par,
    );
    let (c, s2) = rms_forward(&h, w.ln2, d, eps);
    let mut gu = take(n * 2 * f);
    let cm = Mat::rows(&c, n, d);
    match w.wgu {
        Some(wgu) => matmul(&mut gu, 2 * f, cm, Mat::rows(wgu, 2 * f, d).t(), false, par),
        None => {
            for (col, wm) in [(0, w.wg), (f, w.wu)] {
                let wm = Mat::rows(wm, f, d).t();
                matmul(&mut gu[col..], 2 * f, cm, wm, false, par);
            }
        }
    }
    let mut m = take(n * f);
    m.par_chunks_mut(f * ROW_CHUNK)
        .zip(gu.par_chunks(2 * f * ROW_CHUNK))
        .for_each(|(m, gu)| simd(SwigluRows { m, gu, f }));
    let mut out = h.clone();
    matmul(
        &mut out,
        d,
        Mat::rows(&m, n, f),
        Mat::rows(w.wd, d, f).t(),
        true,
        par,
    );
    let saved = Saved {
        a,
        s1,
        qkv,
        p,
        y,
        h,
        s2,
        c,
        gu,
        m,
    };
    Ok((out, saved))
}

/// The backward pass: the input's gradient and the packed weights' gradient.
#[allow(clippy::too_many_arguments)]
fn backward(
    x: &[f32],
    packed: &[f32],
    dims: &LayerDims,
    t: usize,
    cos: &[f32],
    sin: &[f32],
    sv: &Saved,
    dout: &[f32],
) -> Result<(Vec<f32>, Vec<f32>)> {
    let w = Weights::split(packed, dims)?;
    let LayerDims {
        d,
        heads,
        kv_heads,
        head_dim: hd,
        ffn: f,
        ..
    } = *dims;
    let (qw, kvw) = (dims.qw(), dims.kvw());
    let w3 = qw + 2 * kvw;
    let n = x.len() / d;
    let batch = n / t;
    let rep = heads / kv_heads;
    let par = threads();
    let scale = 1.0 / (hd as f32).sqrt();
    let (s_q, s_gu) = dims.offsets();
    let wqkv = &packed[s_q..s_q + w3 * d];
    let wgu = &packed[s_gu..s_gu + 2 * f * d];
    let mut dpacked = vec![0f32; dims.packed_len()];
    let doutm = Mat::rows(dout, n, d);

    // MLP: out = h + down(silu(g) * u).
    let s_d = s_gu + 2 * f * d;
    matmul(
        &mut dpacked[s_d..],
        f,
        doutm.t(),
        Mat::rows(&sv.m, n, f),
        false,
        par,
    );
    let mut dm = take(n * f);
    matmul(&mut dm, f, doutm, Mat::rows(w.wd, d, f), false, par);
    let mut dgu = take(n * 2 * f);
    dgu.par_chunks_mut(2 * f * ROW_CHUNK)
        .zip(dm.par_chunks(f * ROW_CHUNK))
        .zip(sv.gu.par_chunks(2 * f * ROW_CHUNK))
        .for_each(|((dgu, dm), gu)| simd(SwigluBackRows { dgu, dm, gu, f }));
    give(dm);
    let dgum = Mat::rows(&dgu, n, 2 * f);
    matmul(
        &mut dpacked[s_gu..],
        d,
        dgum.t(),
        Mat::rows(&sv.c, n, d),
        false,
        par,
    );
    let mut dc = take(n * d);
    matmul(&mut dc, d, dgum, Mat::rows(wgu, 2 * f, d), false, par);
    give(dgu);
    let mut dh = dout.to_vec();
    let g2 = rms_backward(&sv.h, &sv.s2, w.ln2, &dc, &mut dh, d);
    give(dc);

    // Attention: h = x + o(attention(rope(q), rope(k), v)).
    let dhm = Mat::rows(&dh, n, d);
    let s_o = s_q + w3 * d;
    matmul(
        &mut dpacked[s_o..],
        qw,
        dhm.t(),
        Mat::rows(&sv.y, n, qw),
        false,
        par,
    );
    let mut dy = take(n * qw);
    matmul(&mut dy, qw, dhm, Mat::rows(w.wo, d, qw), false, par);
    // One task per (sequence, key head) and its `rep` query heads: dq blocks for those heads,
    // dk and dv blocks accumulated over them.
    let mut dq_heads = take(batch * heads * t * hd);
    let mut dk_heads = take(batch * kv_heads * t * hd);
    let mut dv_heads = take(batch * kv_heads * t * hd);
    dq_heads
        .par_chunks_mut(rep * t * hd)
        .zip(dk_heads.par_chunks_mut(t * hd))
        .zip(dv_heads.par_chunks_mut(t * hd))
        .enumerate()
        .for_each(|(task, ((dqs, dks), dvs))| {
            let (bi, j) = (task / kv_heads, task % kv_heads);
            let rows = &sv.qkv[bi * t * w3..];
            let kb = Mat::block(&rows[qw + j * hd..], t, hd, w3);
            let vb = Mat::block(&rows[qw + kvw + j * hd..], t, hd, w3);
            let mut ds = vec![0f32; QB.min(t) * t];
            for r in 0..rep {
                let h = j * rep + r;
                let ps = &sv.p[(bi * heads + h) * t * t..(bi * heads + h + 1) * t * t];
                let dyb = Mat::block(&dy[bi * t * qw + h * hd..], t, hd, qw);
                let qb = Mat::block(&rows[h * hd..], t, hd, w3);
                head_backward(
                    ps,
                    dyb,
                    qb,
                    kb,
                    vb,
                    &mut dqs[r * t * hd..(r + 1) * t * hd],
                    dks,
                    dvs,
                    &mut ds,
                    r > 0,
                    scale,
                );
            }
        });
    give(dy);
    let mut dqkv = take(n * w3);
    heads_to_rows(&dq_heads, &mut dqkv, w3, 0, heads, t, hd);
    heads_to_rows(&dk_heads, &mut dqkv, w3, qw, kv_heads, t, hd);
    heads_to_rows(&dv_heads, &mut dqkv, w3, qw + kvw, kv_heads, t, hd);
    give(dq_heads);
    give(dk_heads);
    give(dv_heads);
    rope_in_place(&mut dqkv, w3, heads + kv_heads, hd, t, cos, sin, true);
    let dqkvm = Mat::rows(&dqkv, n, w3);
    matmul(
        &mut dpacked[s_q..],
        d,
        dqkvm.t(),
        Mat::rows(&sv.a, n, d),
        false,
        par,
    );
    let mut da = take(n * d);
    matmul(&mut da, d, dqkvm, Mat::rows(wqkv, w3, d), false, par);
    give(dqkv);
    let mut dx = dh;
    let g1 = rms_backward(x, &sv.s1, w.ln1, &da, &mut dx, d);
    give(da);
    dpacked[..d].copy_from_slice(&g1);
    dpacked[s_gu - d..s_gu].copy_from_slice(&g2);
    Ok((dx, dpacked))
}

/// One decoder layer over `x` (`batch x t x d`, positions `0..t`) with its weights packed in
/// the order of [`LayerDims::sizes`]; `cos` and `sin` are the rotary tables of those positions
/// (`t x head_dim / 2`). Differentiable in `x` and in `packed`.
pub(crate) fn decoder_layer(
    x: &Tensor,
    packed: &Tensor,
    dims: LayerDims,
    cos: &Tensor,
    sin: &Tensor,
) -> Result<Tensor> {
    let (_, t, d) = x.dims3()?;
    check(&dims, t, d, cos, sin)?;
    let op = LayerOp {
        dims,
        t,
        cos: cos.flatten_all()?.to_vec1()?,
        sin: sin.flatten_all()?.to_vec1()?,
        saved: Kept::new(),
    };
    x.contiguous()?.apply_op2(&packed.contiguous()?, op)
}

/// [`decoder_layer`] without a backward pass, for a prompt's first pass through a KV cache,
/// its weights read in place: the output and the layer's rotated keys and values (`batch x
/// kv_heads x t x head_dim` each).
pub(crate) fn prefill(
    x: &Tensor,
    weights: &LayerTensors,
    dims: LayerDims,
    cos: &Tensor,
    sin: &Tensor,
) -> Result<(Tensor, Tensor, Tensor)> {
    let (b, t, d) = x.dims3()?;
    check(&dims, t, d, cos, sin)?;
    let xs = tensor_values(x)?;
    let cos = cos.flatten_all()?.to_vec1::<f32>()?;
    let sin = sin.flatten_all()?.to_vec1::<f32>()?;
    let (out, saved) = with_slices(weights, |parts| {
        forward(&xs, &Weights::new(parts, &dims)?, &dims, t, &cos, &sin)
    })?;
    let (qw, kvw) = (dims.qw(), dims.kvw());
    let (k, v) = heads_first(&saved.qkv, qw + 2 * kvw, qw, &dims, b, t, x.device())?;
    Ok((Tensor::from_vec(out, x.shape(), x.device())?, k, v))
}

/// The keys and values of `batch * t` rows (stride `stride`; keys from column `col`, values
/// right after them) as the cache's `batch x kv_heads x t x head_dim` tensors.
fn heads_first(
    rows: &[f32],
    stride: usize,
    col: usize,
    dims: &LayerDims,
    batch: usize,
    t: usize,
    device: &candle_core::Device,
) -> Result<(Tensor, Tensor)> {
    let (kvw, kvh, hd) = (dims.kvw(), dims.kv_heads, dims.head_dim);
    let mut k = vec![0f32; batch * kvw * t];
    let mut v = vec![0f32; batch * kvw * t];
    for (row, src) in rows.chunks_exact(stride).enumerate() {
        let (bi, pos) = (row / t, row % t);
        for j in 0..kvh {
            let at = ((bi * kvh + j) * t + pos) * hd;
            let (ks, vs) = (col + j * hd, col + kvw + j * hd);
            k[at..at + hd].copy_from_slice(&src[ks..ks + hd]);
            v[at..at + hd].copy_from_slice(&src[vs..vs + hd]);
        }
    }
    let shape = (batch, kvh, t, hd);
    Ok((
        Tensor::from_vec(k, shape, device)?,
        Tensor::from_vec(v, shape, device)?,
    ))
}

/// The first half of [`prefill`] for a model's last layer, when only the last position's
/// output is wanted (a prompt before its first generated token): every position's rotated
/// keys and values (`1 x kv_heads x t x head_dim` each) for the cache, and the last
/// position's rotated query (`heads x head_dim` values) for [`decode_rest`]. Nothing else of
/// the other positions is used after the last layer, and that layer is a quarter of a
/// 4-layer model's prefill.
pub(crate) fn prefill_keys(
    x: &Tensor,
    weights: &LayerTensors,
    dims: LayerDims,
    cos: &Tensor,
    sin: &Tensor,
) -> Result<(Vec<f32>, Tensor, Tensor)> {
    let (b, t, d) = x.dims3()?;
    check(&dims, t, d, cos, sin)?;
    if b != 1 || t == 0 {
        candle_core::bail!("prefill of the last layer: {b} sequences of {t}, not one");
    }
    let xs = tensor_values(x)?;
    let cos = cos.flatten_all()?.to_vec1::<f32>()?;
    let sin = sin.flatten_all()?.to_vec1::<f32>()?;
    let (qw, kvw, hd, kvh) = (dims.qw(), dims.kvw(), dims.head_dim, dims.kv_heads);
    let half = hd / 2;
    let (q, kv) = with_slices(weights, |w| {
        let (a, s) = rms_forward(&xs, w[0], d, dims.eps);
        give(s);
        // Keys then values in each row, rotated keys.
        let mut kv = take(t * 2 * kvw);
        let am = Mat::rows(&a, t, d);
        for (col, wm) in [(0, w[2]), (kvw, w[3])] {
            let wm = Mat::rows(wm, kvw, d).t();
            matmul(&mut kv[col..], 2 * kvw, am, wm, false, threads());
        }
        rope_in_place(&mut kv, 2 * kvw, kvh, hd, t, &cos, &sin, false);
        let mut q = shared_matvecs(weights[1], w[1], &a[(t - 1) * d..], 1);
        let at = (t - 1) * half;
        rope_in_place(&mut q, qw, dims.heads, hd, 1, &cos[at..], &sin[at..], false);
        give(a);
        Ok((q, kv))
    })?;
    let (k, v) = heads_first(&kv, 2 * kvw, 0, &dims, 1, t, x.device())?;
    give(kv);
    Ok((q, k, v))
}

fn check(dims: &LayerDims, t: usize, d: usize, cos: &Tensor, sin: &Tensor) -> Result<()> {
    if d != dims.d
        || dims.kv_heads == 0
        || dims.heads % dims.kv_heads != 0
        || dims.head_dim % 2 != 0
    {
        candle_core::bail!("decoder layer: {dims:?} for rows of {d}");
    }
    let half = dims.head_dim / 2;
    if cos.dims2()? != (t, half) || sin.dims2()? != (t, half) {
        candle_core::bail!(
            "decoder layer: rotary tables {:?} for {t} positions",
            cos.dims()
        );
    }
    Ok(())
}

// ---------------------------------------------------------------------------------------------
// One decoding step

/// A decoder layer's weights, read in place during a decoding step (input norm, q, k, v, o,
/// post-attention norm, gate, up, down).
pub(crate) type LayerTensors<'a> = [&'a Tensor; 9];

/// The slices of `tensors` (each contiguous f32 on the CPU) while their read guards live.
fn with_slices<R>(tensors: &[&Tensor], f: impl FnOnce(&[&[f32]]) -> Result<R>) -> Result<R> {
    let guards: Vec<_> = tensors.iter().map(|t| t.storage_and_layout()).collect();
    let mut slices = Vec::with_capacity(guards.len());
    for (guard, layout) in &guards {
        match &**guard {
            candle_core::Storage::Cpu(storage) => {
                slices.push(f32_slice(storage, layout, "decode")?)
            }
            _ => candle_core::bail!("the decoding step runs on the CPU only"),
        }
    }
    f(&slices)
}

/// `y = x Wᵀ` for the `t` rows of `x` (`t x n`) and a row-major `W` (`m x n`): returns the
/// `t x m` product. Each weight row is read once for all `t` rows.
fn matvecs(w: &[f32], x: &[f32], t: usize) -> Vec<f32> {
    let n = x.len() / t.max(1);
    let m = w.len().checked_div(n).unwrap_or(0);
    let mut y = vec![0f32; t * m];
    // Serial: on two cores, handing rows to the pool costs more than the rows (measured).
    simd256(Matvecs { w, x, y: &mut y, n });
    y
}

/// `x Wᵀ` for the rows of `x` (`t x in`) and a weight tensor `W` (`out x in`) read in place:
/// the `t x out` product, by [`matvecs`] (a decoding step's language-model head: `gemm` would
/// pack the whole weight for one row).
pub(crate) fn linear_rows_in_place(weight: &Tensor, x: &[f32], t: usize) -> Result<Vec<f32>> {
    let (_, n) = weight.dims2()?;
    if t == 0 || x.len() != t * n {
        candle_core::bail!(
            "decoding step: {} values in {t} rows for a weight of {:?}",
            x.len(),
            weight.dims()
        );
    }
    with_slices(&[weight], |w| Ok(shared_matvecs(weight, w[0], x, t)))
}

// ---------------------------------------------------------------------------------------------
// A second core for the decoding step

/// [`matvecs`] with the weight's rows split between this thread and a helper thread, when
/// the machine has a second core for it: `weight` is the tensor whose values `w` are (the
/// helper reads it itself). A decoding step is bound by how fast one core reads the weights
/// (about 13 MB a token for llarva-tiny); two cores read faster. The thread pool's hand-off
/// costs more than a product of a few hundred rows takes, so the helper spins for the next
/// product instead of sleeping, for a while ([`HELPER_SPIN`]) after its last one. When the
/// helper has not started on its rows by the time this thread has done its own (it is
/// asleep, or the machine is busy and it is not running), this thread takes them back.
fn shared_matvecs(weight: &Tensor, w: &[f32], x: &[f32], t: usize) -> Vec<f32> {
    split_matvecs(weight, w, x, t, true)
}

/// [`shared_matvecs`]; without `take_back` the caller waits for the helper to do its rows
/// (the tests, so that they check those rows).
fn split_matvecs(weight: &Tensor, w: &[f32], x: &[f32], t: usize, take_back: bool) -> Vec<f32> {
    let n = x.len() / t.max(1);
    let m = w.len() / n.max(1);
    let Some(helper) = Helper::get().filter(|_| m >= 2 * HELPER_MIN_ROWS) else {
        return matvecs(w, x, t);
    };
    // One caller at a time; the others compute alone.
    let Ok(_turn) = helper.turn.try_lock() else {
        return matvecs(w, x, t);
    };
    let split = m / 2;
    helper.post(Job {
        weight: weight.clone(),
        rows: split..m,
        x: x.to_vec(),
        t,
    });
    let own = matvecs(&w[..split * n], x, t);
    // Taken back, or the helper could not read the weight: its rows are computed here.
    let theirs = helper
        .finish(take_back)
        .unwrap_or_else(|| matvecs(&w[split * n..], x, t));
    let (k, mut y) = (m - split, vec![0f32; t * m]);
    for (i, row) in y.chunks_exact_mut(m).enumerate() {
        row[..split].copy_from_slice(&own[i * split..(i + 1) * split]);
        row[split..].copy_from_slice(&theirs[i * k..(i + 1) * k]);
    }
    y
}

/// Products of fewer rows than twice this are not split.
const HELPER_MIN_ROWS: usize = 64;

/// How long the helper spins for the next product before it sleeps. On this project's 2-core
/// machine the bench's actions-first predict call measured 33-38 ms (p50) with 2 ms, 38-39
/// with 0.5 ms and 33-36 with 10 ms, against 45-51 without the helper: a sleeping core wakes
/// slowly there.
const HELPER_SPIN: std::time::Duration = std::time::Duration::from_millis(2);

/// Rows `rows` of `x Wᵀ` for the helper.
struct Job {
    weight: Tensor,
    rows: std::ops::Range<usize>,
    x: Vec<f32>,
    t: usize,
}

/// The helper thread's mailbox.
struct Helper {
    /// Held by the caller whose product the helper shares.
    turn: std::sync::Mutex<()>,
    job: std::sync::Mutex<Option<Job>>,
    /// The last job's rows (`None` when the helper could not read the weight).
    result: std::sync::Mutex<Option<Vec<f32>>>,
    posted: std::sync::atomic::AtomicBool,
    finished: std::sync::atomic::AtomicBool,
    sleeping: std::sync::atomic::AtomicBool,
    thread: std::sync::OnceLock<std::thread::Thread>,
}

impl Helper {
    /// The helper, started at the first call; none on a machine of one core or with one
    /// matmul thread asked for (`RAYON_NUM_THREADS=1`).
    fn get() -> Option<&'static Helper> {
        static HELPER: std::sync::OnceLock<Option<&'static Helper>> = std::sync::OnceLock::new();
        *HELPER.get_or_init(|| {
            let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
            if cores < 2 || candle_core::utils::get_num_threads() < 2 {
                return None;
            }
            let helper: &'static Helper = Box::leak(Box::new(Helper {
                turn: std::sync::Mutex::new(()),
                job: std::sync::Mutex::new(None),
                result: std::sync::Mutex::new(None),
                posted: std::sync::atomic::AtomicBool::new(false),
                finished: std::sync::atomic::AtomicBool::new(false),
                sleeping: std::sync::atomic::AtomicBool::new(false),
                thread: std::sync::OnceLock::new(),
            }));
            let handle = std::thread::Builder::new()
                .name("llarva-decode-helper".into())
                .spawn(move || helper.run())
                .ok()?;
            let _ = helper.thread.set(handle.thread().clone());
            Some(helper)
        })
    }

    fn post(&self, job: Job) {
        use std::sync::atomic::Ordering::SeqCst;
        *self.job.lock().unwrap_or_else(|e| e.into_inner()) = Some(job);
        self.posted.store(true, SeqCst);
        if self.sleeping.load(SeqCst) {
            if let Some(thread) = self.thread.get() {
                thread.unpark();
            }
        }
    }

    /// The posted job's rows from the helper, or `None` when the job was still waiting and
    /// `take_back` is set (the caller then computes those rows) or the helper could not read
    /// the weight.
    fn finish(&self, take_back: bool) -> Option<Vec<f32>> {
        use std::sync::atomic::Ordering::SeqCst;
        if take_back
            && self
                .job
                .lock()
                .unwrap_or_else(|e| e.into_inner())
                .take()
                .is_some()
        {
            return None;
        }
        // The helper has the job: spin a little, then let other threads run.
        let mut spins = 0u32;
        while !self.finished.load(SeqCst) {
            if spins < 1 << 14 {
                spins += 1;
                std::hint::spin_loop();
            } else {
                std::thread::yield_now();
            }
        }
        self.finished.store(false, SeqCst);
        self.result.lock().unwrap_or_else(|e| e.into_inner()).take()
    }

    fn run(&self) {
        use std::sync::atomic::Ordering::SeqCst;
        loop {
            let mut idle = std::time::Instant::now();
            let mut spins = 0u32;
            while !self.posted.load(SeqCst) {
                std::hint::spin_loop();
                spins = spins.wrapping_add(1);
                if spins % 64 == 0 && idle.elapsed() > HELPER_SPIN {
                    self.sleeping.store(true, SeqCst);
                    if !self.posted.load(SeqCst) {
                        std::thread::park();
                    }
                    self.sleeping.store(false, SeqCst);
                    idle = std::time::Instant::now();
                }
            }
            self.posted.store(false, SeqCst);
            // None when the caller took the job back.
            let Some(job) = self.job.lock().unwrap_or_else(|e| e.into_inner()).take() else {
                continue;
            };
            let rows = {
                let n = job.x.len() / job.t.max(1);
                with_slices(&[&job.weight], |w| {
                    let part = w[0]
                        .get(job.rows.start * n..job.rows.end * n)
                        .ok_or_else(|| {
                            candle_core::Error::Msg("helper: rows out of range".into())
                        })?;
                    Ok(matvecs(part, &job.x, job.t))
                })
                .ok()
            };
            *self.result.lock().unwrap_or_else(|e| e.into_inner()) = rows;
            self.finished.store(true, SeqCst);
        }
    }
}

/// `y = x Wᵀ` for rows of `n` ([`matvecs`]).
struct Matvecs<'a> {
    w: &'a [f32],
    x: &'a [f32],
    y: &'a mut [f32],
    n: usize,
}

impl pulp::WithSimd for Matvecs<'_> {
    type Output = ();

    #[inline(always)]
    fn with_simd<S: pulp::Simd>(self, _: S) {
        let Matvecs { w, x, y, n } = self;
        let m = w.len() / n.max(1);
        for (row, wr) in w.chunks_exact(n.max(1)).enumerate() {
            for (i, xr) in x.chunks_exact(n.max(1)).enumerate() {
                y[i * m + row] = dot(wr, xr);
            }
        }
    }
}

/// One query's attention over `visible` cached keys and values (rows of `q.len()`): `y`
/// gets the weighted sum of the values, `p` is scratch of `visible`.
struct Attend<'a> {
    q: &'a [f32],
    keys: &'a [f32],
    values: &'a [f32],
    p: &'a mut [f32],
    y: &'a mut [f32],
    scale: f32,
}

impl pulp::WithSimd for Attend<'_> {
    type Output = ();

    #[inline(always)]
    fn with_simd<S: pulp::Simd>(self, _: S) {
        let Attend {
            q,
            keys,
            values,
            p,
            y,
            scale,
        } = self;
        let hd = q.len();
        p.iter_mut()
            .zip(keys.chunks_exact(hd))
            .for_each(|(s, kr)| *s = dot(q, kr));
        softmax_prefix(p, p.len(), scale);
        for (&pj, vr) in p.iter().zip(values.chunks_exact(hd)) {
            y.iter_mut().zip(vr).for_each(|(a, b)| *a += pj * b);
        }
    }
}

/// The most new tokens a decoding step takes ([`decode_qkv`], [`decode_rest`]); longer
/// chunks are products that `gemm` does better.
pub(crate) const DECODE_MAX_TOKENS: usize = 8;

/// The first half of a layer's decoding step for `t` new tokens `x` (`t x d` values) at
/// positions `offset..offset + t`, whose rotary tables (`t x head_dim / 2`) are `cos` and
/// `sin`: the rotated queries (`t x heads x head_dim`), and the rotated keys and values
/// (`t x kv_heads x head_dim` each) to append to the cache.
pub(crate) fn decode_qkv(
    x: &[f32],
    t: usize,
    weights: &LayerTensors,
    dims: &LayerDims,
    cos: &[f32],
    sin: &[f32],
) -> Result<(Vec<f32>, Vec<f32>, Vec<f32>)> {
    let (qw, kvw, hd) = (dims.qw(), dims.kvw(), dims.head_dim);
    if t == 0 || x.len() != t * dims.d || cos.len() != t * hd / 2 || sin.len() != cos.len() {
        candle_core::bail!(
            "decoding step: {} values and tables of {} for {t} tokens of {dims:?}",
            x.len(),
            cos.len()
        );
    }
    with_slices(&weights[..4], |w| {
        let (a, _) = rms_forward(x, w[0], dims.d, dims.eps);
        let mut q = shared_matvecs(weights[1], w[1], &a, t);
        let mut k = shared_matvecs(weights[2], w[2], &a, t);
        let v = shared_matvecs(weights[3], w[3], &a, t);
        rope_in_place(&mut q, qw, dims.heads, hd, t, cos, sin, false);
        rope_in_place(&mut k, kvw, dims.kv_heads, hd, t, cos, sin, false);
        Ok((q, k, v))
    })
}

/// The second half of a layer's decoding step: attention of the `t` new tokens' queries `q`
/// over the cached keys and values (`1 x kv_heads x len x head_dim` views whose last `t`
/// positions are the new tokens'; each token sees the cache and the new tokens up to itself),
/// then the output projection, the MLP and both residuals. Returns the layer's output
/// (`t x d` values).
pub(crate) fn decode_rest(
    x: &[f32],
    q: &[f32],
    weights: &LayerTensors,
    dims: &LayerDims,
    keys: &Tensor,
    values: &Tensor,
) -> Result<Vec<f32>> {
    let (d, hd) = (dims.d, dims.head_dim);
    let (qw, rep) = (dims.qw(), dims.heads / dims.kv_heads);
    let t = x.len() / d;
    let (_, kvh, len, _) = keys.dims4()?;
    let (ks, kl) = keys.storage_and_layout();
    let (vs, vl) = values.storage_and_layout();
    let (
        candle_core::Storage::Cpu(candle_core::CpuStorage::F32(kd)),
        candle_core::Storage::Cpu(candle_core::CpuStorage::F32(vd)),
    ) = (&*ks, &*vs)
    else {
        candle_core::bail!("the decoding step reads an f32 CPU cache only");
    };
    let (kst, vst) = (kl.stride(), vl.stride());
    if kvh != dims.kv_heads
        || kst[3] != 1
        || vst[3] != 1
        || kst[2] != hd
        || vst[2] != hd
        || t == 0
        || x.len() != t * d
        || q.len() != t * qw
        || len < t
    {
        candle_core::bail!(
            "decoding step: a cache of {:?} for {t} tokens of {dims:?}",
            keys.dims()
        );
    }
    let scale = 1.0 / (hd as f32).sqrt();
    let mut y = vec![0f32; t * qw];
    let mut p = vec![0f32; len];
    for (i, (yi, qi)) in y.chunks_exact_mut(qw).zip(q.chunks_exact(qw)).enumerate() {
        let visible = len - t + i + 1;
        for (h, yh) in yi.chunks_exact_mut(hd).enumerate() {
            let j = h / rep;
            let k0 = kl.start_offset() + j * kst[1];
            let v0 = vl.start_offset() + j * vst[1];
            let (Some(kb), Some(vb)) =
                (kd.get(k0..k0 + visible * hd), vd.get(v0..v0 + visible * hd))
            else {
                candle_core::bail!("decoding step: cache out of bounds");
            };
            simd256(Attend {
                q: &qi[h * hd..(h + 1) * hd],
                keys: kb,
                values: vb,
                p: &mut p[..visible],
                y: yh,
                scale,
            });
        }
    }
    drop((ks, vs));
    with_slices(&weights[4..], |w| {
        let mut h = shared_matvecs(weights[4], w[0], &y, t);
        h.iter_mut().zip(x).for_each(|(h, x)| *h += x);
        let (c, _) = rms_forward(&h, w[1], d, dims.eps);
        let mut g = shared_matvecs(weights[6], w[2], &c, t);
        let u = shared_matvecs(weights[7], w[3], &c, t);
        g.iter_mut()
            .zip(&u)
            .for_each(|(g, u)| *g = *g * sigmoid(*g) * u);
        let mut out = shared_matvecs(weights[8], w[4], &g, t);
        out.iter_mut().zip(&h).for_each(|(o, h)| *o += h);
        Ok(out)
    })
}

struct LayerOp {
    dims: LayerDims,
    t: usize,
    cos: Vec<f32>,
    sin: Vec<f32>,
    /// The activations of the forward pass.
    saved: Kept<Saved>,
}

fn tensor_values(t: &Tensor) -> Result<Vec<f32>> {
    t.detach().flatten_all()?.to_vec1::<f32>()
}

impl CustomOp2 for LayerOp {
    fn name(&self) -> &'static str {
        "fused-decoder-layer"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let x = f32_slice(s1, l1, self.name())?;
        let packed = f32_slice(s2, l2, self.name())?;
        let w = Weights::split(packed, &self.dims)?;
        let (out, saved) = forward(x, &w, &self.dims, self.t, &self.cos, &self.sin)?;
        self.saved.keep(saved);
        Ok((CpuStorage::F32(out), l1.shape().clone()))
    }

    fn bwd(
        &self,
        x: &Tensor,
        packed: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let saved = self.saved.get(self.name())?;
        let xs = tensor_values(x)?;
        let ps = tensor_values(packed)?;
        let dout = tensor_values(grad)?;
        let (dx, dpacked) = backward(
            &xs, &ps, &self.dims, self.t, &self.cos, &self.sin, &saved, &dout,
        )?;
        Ok((
            Some(Tensor::from_vec(dx, x.shape(), x.device())?),
            Some(Tensor::from_vec(dpacked, packed.shape(), packed.device())?),
        ))
    }
}

// ---------------------------------------------------------------------------------------------
// A vision encoder layer for inference

/// The sizes of a CLIP-style encoder layer ([`encoder_layer_inference`]).
#[derive(Debug, Clone, Copy)]
pub(crate) struct EncoderDims {
    /// Width.
    pub d: usize,
    /// Attention heads (`d / heads` wide).
    pub heads: usize,
    /// MLP width.
    pub ffn: usize,
    /// LayerNorm epsilon.
    pub eps: f32,
    /// The MLP's activation.
    pub act: crate::layers::Activation,
}

/// An encoder layer's weights, in this order: layer norm 1 weight and bias, q, k, v and out
/// projections (weight, bias each), layer norm 2 weight and bias, fc1 and fc2 (weight, bias).
pub(crate) type EncoderTensors<'a> = [&'a Tensor; 16];

/// LayerNorm of each row of `x` (width `d`) with weight `w` and bias `b`.
fn layer_norm(x: &[f32], w: &[f32], b: &[f32], d: usize, eps: f32) -> Vec<f32> {
    let mut y = vec![0f32; x.len()];
    for (yr, xr) in y.chunks_exact_mut(d).zip(x.chunks_exact(d)) {
        let mean = xr.iter().sum::<f32>() / d as f32;
        let var = xr.iter().map(|v| (v - mean) * (v - mean)).sum::<f32>() / d as f32;
        let inv = 1.0 / (var + eps).sqrt();
        for (((y, &x), &w), &b) in yr.iter_mut().zip(xr).zip(w).zip(b) {
            *y = (x - mean) * inv * w + b;
        }
    }
    y
}

/// `x Wᵀ + b` for the rows of `x` (`rows x w.len() / b.len()`), one serial `gemm` call (the
/// encoder's products of 65 rows gain nothing from the thread pool), optionally added to `out`.
fn linear_rows(out: &mut [f32], x: &[f32], w: &[f32], b: &[f32], accumulate: bool) {
    let (m, k) = (b.len(), w.len() / b.len().max(1));
    let rows = x.len() / k.max(1);
    if !accumulate {
        for row in out.chunks_exact_mut(m) {
            row.copy_from_slice(b);
        }
    } else {
        for row in out.chunks_exact_mut(m) {
            row.iter_mut().zip(b).for_each(|(o, b)| *o += b);
        }
    }
    matmul(
        out,
        m,
        Mat::rows(x, rows, k),
        Mat::rows(w, m, k).t(),
        true,
        Parallelism::None,
    );
}

/// A pre-norm encoder layer (`x + attn(ln1(x))`, then `x + mlp(ln2(x))`, full attention) over
/// `batch` sequences of `t` positions (`x`: `batch * t x d`), without a backward pass, its
/// weights read in place: the same values as the per-op forward of the vision encoder.
pub(crate) fn encoder_layer_inference(
    x: &[f32],
    t: usize,
    weights: &EncoderTensors,
    dims: &EncoderDims,
) -> Result<Vec<f32>> {
    let EncoderDims {
        d,
        heads,
        ffn,
        eps,
        act,
    } = *dims;
    if d == 0 || heads == 0 || d % heads != 0 || t == 0 || x.len() % (t * d) != 0 {
        candle_core::bail!(
            "encoder layer: {} values for {t} positions of {dims:?}",
            x.len()
        );
    }
    let sizes = [
        d,
        d,
        d * d,
        d,
        d * d,
        d,
        d * d,
        d,
        d * d,
        d,
        d,
        d,
        ffn * d,
        ffn,
        d * ffn,
        d,
    ];
    for (tensor, &size) in weights.iter().zip(&sizes) {
        if tensor.elem_count() != size {
            candle_core::bail!(
                "encoder layer: a weight of {:?} for {dims:?}",
                tensor.dims()
            );
        }
    }
    let (n, hd) = (x.len() / d, d / heads);
    let scale = 1.0 / (hd as f32).sqrt();
    with_slices(weights, |w| {
        let h = layer_norm(x, w[0], w[1], d, eps);
        let mut qkv = vec![0f32; 3 * n * d];
        for (i, chunk) in qkv.chunks_exact_mut(n * d).enumerate() {
            linear_rows(chunk, &h, w[2 + 2 * i], w[3 + 2 * i], false);
        }
        let (q, kv) = qkv.split_at(n * d);
        let (k, v) = kv.split_at(n * d);
        let mut y = vec![0f32; n * d];
        let mut p = vec![0f32; t * t];
        for s in 0..n / t {
            let rows = s * t * d;
            for head in 0..heads {
                let col = rows + head * hd;
                let qb = Mat::block(&q[col..], t, hd, d);
                let kb = Mat::block(&k[col..], t, hd, d);
                let vb = Mat::block(&v[col..], t, hd, d);
                matmul(&mut p, t, qb, kb.t(), false, Parallelism::None);
                simd(SoftmaxRows {
                    rows: &mut p,
                    stride: t,
                    visible: t,
                    causal: false,
                    scale,
                });
                matmul(
                    &mut y[col..],
                    d,
                    Mat::rows(&p, t, t),
                    vb,
                    false,
                    Parallelism::None,
                );
            }
        }
        let mut out = x.to_vec();
        linear_rows(&mut out, &y, w[8], w[9], true);
        let h = layer_norm(&out, w[10], w[11], d, eps);
        let mut f = vec![0f32; n * ffn];
        linear_rows(&mut f, &h, w[12], w[13], false);
        f.iter_mut()
            .for_each(|v| *v = crate::fused::activate(act, *v));
        linear_rows(&mut out, &f, w[14], w[15], true);
        Ok(out)
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The rows a helper thread computes are the rows the serial product computes, bit for bit,
    /// for one and several tokens, callers taking turns from several threads, the helper's rows
    /// waited for or taken back.
    #[test]
    fn shared_products_equal_serial_ones() {
        let (m, n) = (300, 40);
        let values: Vec<f32> = (0..m * n)
            .map(|i| ((i * 37) % 101) as f32 / 50.0 - 1.0)
            .collect();
        let weight = Tensor::from_vec(values.clone(), (m, n), &candle_core::Device::Cpu).unwrap();
        std::thread::scope(|scope| {
            for caller in 0..3 {
                let (weight, values) = (&weight, &values);
                scope.spawn(move || {
                    for t in [1, 3, 8] {
                        let x: Vec<f32> = (0..t * n)
                            .map(|i| ((i * 13 + caller) % 29) as f32 / 7.0 - 2.0)
                            .collect();
                        for i in 0..20 {
                            let shared = split_matvecs(weight, values, &x, t, i % 2 == 0);
                            assert_eq!(shared, matvecs(values, &x, t), "{t} tokens");
                        }
                    }
                });
            }
        });
    }
}
