//! The row loops between the matrix products, each compiled once per instruction set and
//! picked at run time ([`simd`]): RMSNorm and its backward pass, rotary embeddings, softmax
//! rows and their backward pass, SwiGLU and its backward pass, dot products, the decoding
//! step's matrix-vector products and one query's attention over a cache. They take slices and
//! know nothing of tensors, layers or threads beyond rayon's row chunks.
use rayon::prelude::*;

use super::scratch::take;

/// Rows per task of the row-parallel loops.
pub(super) const ROW_CHUNK: usize = 64;

/// RMSNorm of each row of `x` (width `d`): returns `x * s * w` and `s = 1 / rms`.
pub(super) fn rms_forward(x: &[f32], w: &[f32], d: usize, eps: f32) -> (Vec<f32>, Vec<f32>) {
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
pub(super) fn rms_backward(
    x: &[f32],
    s: &[f32],
    w: &[f32],
    dy: &[f32],
    dx: &mut [f32],
    d: usize,
) -> Vec<f32> {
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
pub(super) fn rope_in_place(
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
pub(super) fn fast_exp(x: f32) -> f32 {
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
pub(super) fn sigmoid(x: f32) -> f32 {
    1.0 / (1.0 + fast_exp(-x))
}

/// Lanes of the reductions below: independent partial results, so that they vectorise.
pub(super) const LANES: usize = 16;

#[inline(always)]
pub(super) fn max_of(xs: &[f32]) -> f32 {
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
pub(super) fn dot(a: &[f32], b: &[f32]) -> f32 {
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
pub(super) fn softmax_prefix(row: &mut [f32], visible: usize, scale: f32) {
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

/// Runs `op` compiled for the best instruction set of this CPU (AVX-512, AVX2, or the build's
/// baseline), picked at run time: a default build targets baseline x86-64, whose SSE2 loops are
/// a quarter as wide as AVX-512's. Each kernel below is a `pulp::WithSimd` whose `with_simd`,
/// and every helper it calls, is `#[inline(always)]`, so that the whole loop is compiled into
/// each copy (a closure would not be: it stays a function of its own, compiled for the
/// baseline). None of them uses fused multiply-adds, so every copy computes the same values.
#[inline(always)]
pub(crate) fn simd<Op: pulp::WithSimd>(op: Op) -> Op::Output {
    pulp::Arch::new().dispatch(op)
}

/// [`simd`] with vectors of at most 256 bits (AVX2), for the decoding step's kernels: their
/// dot products over a few hundred values are bound by latency and memory, and measured
/// faster with AVX2 than with AVX-512.
#[inline(always)]
pub(super) fn simd256<Op: pulp::WithSimd>(op: Op) -> Op::Output {
    #[cfg(target_arch = "x86_64")]
    if let Some(v3) = pulp::x86::V3::try_new() {
        return pulp::Simd::vectorize(v3, op);
    }
    simd(op)
}

/// RMSNorm of rows: `y = x * s * w` with `s = 1 / rms(x)`, rows of `w.len()`.
pub(super) struct RmsRows<'a> {
    pub(super) y: &'a mut [f32],
    pub(super) s: &'a mut [f32],
    pub(super) x: &'a [f32],
    pub(super) w: &'a [f32],
    pub(super) eps: f32,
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
pub(super) struct RmsBackRows<'a> {
    pub(super) dx: &'a mut [f32],
    pub(super) x: &'a [f32],
    pub(super) dy: &'a [f32],
    pub(super) s: &'a [f32],
    pub(super) w: &'a [f32],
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
pub(super) struct RopeRows<'a> {
    pub(super) rows: &'a mut [f32],
    pub(super) stride: usize,
    pub(super) width: usize,
    pub(super) half: usize,
    pub(super) first: usize,
    pub(super) t: usize,
    pub(super) cos: &'a [f32],
    pub(super) sin: &'a [f32],
    pub(super) sign: f32,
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
pub(super) struct SoftmaxRows<'a> {
    pub(super) rows: &'a mut [f32],
    pub(super) stride: usize,
    pub(super) visible: usize,
    pub(super) causal: bool,
    pub(super) scale: f32,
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
pub(super) struct SoftmaxBackRows<'a> {
    pub(super) ds: &'a mut [f32],
    pub(super) p: &'a [f32],
    pub(super) keys: usize,
    pub(super) stride: usize,
    pub(super) scale: f32,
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
pub(super) struct SwigluRows<'a> {
    pub(super) m: &'a mut [f32],
    pub(super) gu: &'a [f32],
    pub(super) f: usize,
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
pub(super) struct SwigluBackRows<'a> {
    pub(super) dgu: &'a mut [f32],
    pub(super) dm: &'a [f32],
    pub(super) gu: &'a [f32],
    pub(super) f: usize,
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

/// `y = x Wᵀ` for the `t` rows of `x` (`t x n`) and a row-major `W` (`m x n`): returns the
/// `t x m` product. Each weight row is read once for all `t` rows.
pub(super) fn matvecs(w: &[f32], x: &[f32], t: usize) -> Vec<f32> {
    let n = x.len() / t.max(1);
    let m = w.len().checked_div(n).unwrap_or(0);
    let mut y = vec![0f32; t * m];
    // Serial: on two cores, handing rows to the pool costs more than the rows (measured).
    simd256(Matvecs { w, x, y: &mut y, n });
    y
}

/// `y = x Wᵀ` for rows of `n` ([`matvecs`]).
pub(super) struct Matvecs<'a> {
    pub(super) w: &'a [f32],
    pub(super) x: &'a [f32],
    pub(super) y: &'a mut [f32],
    pub(super) n: usize,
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
pub(super) struct Attend<'a> {
    pub(super) q: &'a [f32],
    pub(super) keys: &'a [f32],
    pub(super) values: &'a [f32],
    pub(super) p: &'a mut [f32],
    pub(super) y: &'a mut [f32],
    pub(super) scale: f32,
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
