//! Distances between a predicted and a ground-truth trace, all in pixels.
//!
//! Every metric takes the prediction first and the ground truth second, fails with
//! [`TraceError::EmptyTrace`] when either trace is empty, and never returns NaN (traces hold
//! finite coordinates only). Points are compared by position; frame indices are ignored.
//!
//! ```
//! use llarva_trace::{metrics, IntPixel, Trace};
//!
//! let gt = Trace::from_int_pixels(&[IntPixel::new(10, 100), IntPixel::new(50, 60), IntPixel::new(90, 20)]);
//! let pred = Trace::from_int_pixels(&[IntPixel::new(10, 103), IntPixel::new(50, 63), IntPixel::new(90, 23)]);
//! assert_eq!(metrics::ade(&pred, &gt)?, 3.0);
//! assert_eq!(metrics::fde(&pred, &gt)?, 3.0);
//! assert_eq!(metrics::frechet(&pred, &gt)?, 3.0);
//! assert_eq!(metrics::dtw(&pred, &gt)?, 9.0);
//! # Ok::<(), llarva_trace::TraceError>(())
//! ```

use serde::{Deserialize, Serialize};

use crate::trace::resample;
use crate::{Pixel, Trace, TraceError};

fn check_non_empty(prediction: &Trace, ground_truth: &Trace) -> Result<(), TraceError> {
    if prediction.is_empty() {
        return Err(TraceError::EmptyTrace("predicted"));
    }
    if ground_truth.is_empty() {
        return Err(TraceError::EmptyTrace("ground-truth"));
    }
    Ok(())
}

fn squared_distance(a: Pixel, b: Pixel) -> f64 {
    let (dx, dy) = (a.x - b.x, a.y - b.y);
    dx * dx + dy * dy
}

/// Average displacement error, pixels: `ADE = (1/M) Σ_i ‖p_i − g_i‖` over the `M` points of the
/// ground truth.
///
/// Pairing: when the traces have the same length, point `i` pairs with point `i`, and ADE is
/// symmetric. Otherwise the prediction is first resampled by arc length to the ground truth's
/// `M` points (both endpoints kept, see [`Trace::resample_arc_length`]), so a prediction that
/// follows the right path at a different density scores well; when `M = 1` the prediction's first
/// point stands for it.
///
/// ```
/// use llarva_trace::{metrics, Pixel, Trace};
///
/// let gt = Trace::from_pixels([Pixel::new(0.0, 0.0), Pixel::new(10.0, 0.0)])?;
/// let pred = Trace::from_pixels([Pixel::new(0.0, 3.0), Pixel::new(10.0, 1.0)])?;
/// assert_eq!(metrics::ade(&pred, &gt)?, 2.0);
/// // Three points on the same segment resample onto the ground truth's two.
/// let dense = Trace::from_pixels([Pixel::new(0.0, 0.0), Pixel::new(4.0, 0.0), Pixel::new(10.0, 0.0)])?;
/// assert_eq!(metrics::ade(&dense, &gt)?, 0.0);
/// assert!(metrics::ade(&Trace::default(), &gt).is_err());
/// # Ok::<(), llarva_trace::TraceError>(())
/// ```
pub fn ade(prediction: &Trace, ground_truth: &Trace) -> Result<f64, TraceError> {
    check_non_empty(prediction, ground_truth)?;
    let gt = ground_truth.points();
    let sum: f64 = if prediction.len() == gt.len() {
        prediction
            .points()
            .iter()
            .zip(gt)
            .map(|(p, g)| p.pixel.distance(g.pixel))
            .sum()
    } else {
        resample(prediction.points(), gt.len())
            .iter()
            .zip(gt)
            .map(|(p, g)| p.pixel.distance(g.pixel))
            .sum()
    };
    Ok(sum / gt.len() as f64)
}

/// Final displacement error, pixels: `FDE = ‖p_last − g_last‖`, the distance between the two
/// traces' last points. Needs no pairing and is symmetric.
///
/// ```
/// use llarva_trace::{metrics, Pixel, Trace};
///
/// let gt = Trace::from_pixels([Pixel::new(0.0, 0.0), Pixel::new(10.0, 0.0)])?;
/// let pred = Trace::from_pixels([Pixel::new(9.0, 9.0), Pixel::new(13.0, 4.0)])?;
/// assert_eq!(metrics::fde(&pred, &gt)?, 5.0);
/// # Ok::<(), llarva_trace::TraceError>(())
/// ```
pub fn fde(prediction: &Trace, ground_truth: &Trace) -> Result<f64, TraceError> {
    match (prediction.last(), ground_truth.last()) {
        (Some(p), Some(g)) => Ok(p.pixel.distance(g.pixel)),
        _ => check_non_empty(prediction, ground_truth).map(|()| 0.0),
    }
}

/// Discrete Fréchet distance, pixels (Eiter and Mannila, 1994): the smallest, over all monotone
/// couplings of the two point sequences that start together and end together, of the largest
/// distance between coupled points. With `d(i, j) = ‖p_i − g_j‖`,
/// `F(i, j) = max(d(i, j), min(F(i−1, j), F(i−1, j−1), F(i, j−1)))` and the result is
/// `F(n−1, m−1)`. Works on traces of any lengths, is symmetric, and is at least the distance
/// between the two first points and between the two last points. `O(n m)` time, `O(m)` memory.
///
/// ```
/// use llarva_trace::{metrics, Pixel, Trace};
///
/// let a = Trace::from_pixels([Pixel::new(0.0, 0.0), Pixel::new(5.0, 0.0), Pixel::new(10.0, 0.0)])?;
/// let b = Trace::from_pixels([Pixel::new(0.0, 1.0), Pixel::new(10.0, 1.0)])?;
/// // a's middle point must couple with one of b's ends, sqrt(5² + 1²) away.
/// assert_eq!(metrics::frechet(&a, &b)?, 26f64.sqrt());
/// assert_eq!(metrics::frechet(&a, &b)?, metrics::frechet(&b, &a)?);
/// # Ok::<(), llarva_trace::TraceError>(())
/// ```
pub fn frechet(prediction: &Trace, ground_truth: &Trace) -> Result<f64, TraceError> {
    check_non_empty(prediction, ground_truth)?;
    // Squared distances keep the same order, so the square root is taken once at the end.
    let squared = alignment_cost(prediction, ground_truth, squared_distance, f64::max);
    Ok(squared.sqrt())
}

/// Dynamic time warping distance, pixels: the smallest sum of point distances along a monotone
/// alignment that starts together and ends together. With `d(i, j) = ‖p_i − g_j‖`,
/// `D(i, j) = d(i, j) + min(D(i−1, j), D(i−1, j−1), D(i, j−1))` and the result is `D(n−1, m−1)`.
/// A sum, not an average: it grows with the traces' lengths. Works on traces of any lengths and
/// is symmetric. `O(n m)` time, `O(m)` memory.
///
/// ```
/// use llarva_trace::{metrics, Pixel, Trace};
///
/// let a = Trace::from_pixels([Pixel::new(0.0, 0.0), Pixel::new(10.0, 0.0)])?;
/// let b = Trace::from_pixels([Pixel::new(0.0, 1.0), Pixel::new(0.0, 1.0), Pixel::new(10.0, 1.0)])?;
/// assert_eq!(metrics::dtw(&a, &b)?, 3.0);
/// assert_eq!(metrics::dtw(&a, &a)?, 0.0);
/// # Ok::<(), llarva_trace::TraceError>(())
/// ```
pub fn dtw(prediction: &Trace, ground_truth: &Trace) -> Result<f64, TraceError> {
    check_non_empty(prediction, ground_truth)?;
    Ok(alignment_cost(
        prediction,
        ground_truth,
        Pixel::distance,
        |d, best| d + best,
    ))
}

/// `min` for values that cannot be NaN (finite distances, or infinity): a plain comparison,
/// which compiles to one instruction where `f64::min` needs NaN handling. It sits on the
/// dynamic program's critical path.
fn min_no_nan(a: f64, b: f64) -> f64 {
    if a < b {
        a
    } else {
        b
    }
}

/// The dynamic program shared by Fréchet and DTW over non-empty traces:
/// `C(i, j) = combine(d(i, j), min(C(i−1, j), C(i−1, j−1), C(i, j−1)))`, one row at a time.
fn alignment_cost(
    a: &Trace,
    b: &Trace,
    d: impl Fn(Pixel, Pixel) -> f64,
    combine: impl Fn(f64, f64) -> f64,
) -> f64 {
    let b: Vec<Pixel> = b.pixels().collect();
    let mut a = a.pixels();
    let (Some(a0), Some(&b0)) = (a.next(), b.first()) else {
        return 0.0;
    };
    // First row: only moves along b.
    let mut row = Vec::with_capacity(b.len());
    let mut left = d(a0, b0);
    row.push(left);
    for &g in &b[1..] {
        left = combine(d(a0, g), left);
        row.push(left);
    }
    for p in a {
        let mut diagonal = row[0];
        left = combine(d(p, b0), row[0]);
        row[0] = left;
        for (cell, &g) in row[1..].iter_mut().zip(&b[1..]) {
            let up = *cell;
            // `min(up, diagonal)` is off the critical path; only `left` carries from the last cell.
            left = combine(d(p, g), min_no_nan(min_no_nan(up, diagonal), left));
            diagonal = up;
            *cell = left;
        }
    }
    left
}

/// All four metrics of one prediction against its ground truth, pixels.
///
/// ```
/// use llarva_trace::{metrics::TraceMetrics, Pixel, Trace};
///
/// let gt = Trace::from_pixels([Pixel::new(0.0, 0.0), Pixel::new(10.0, 0.0)])?;
/// let m = TraceMetrics::compute(&gt, &gt)?;
/// assert_eq!(m, TraceMetrics { ade_px: 0.0, fde_px: 0.0, frechet_px: 0.0, dtw_px: 0.0 });
/// # Ok::<(), llarva_trace::TraceError>(())
/// ```
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct TraceMetrics {
    /// [`ade`], pixels.
    pub ade_px: f64,
    /// [`fde`], pixels.
    pub fde_px: f64,
    /// [`frechet`], pixels.
    pub frechet_px: f64,
    /// [`dtw`], pixels (a sum over the alignment).
    pub dtw_px: f64,
}

impl TraceMetrics {
    /// Computes [`ade`], [`fde`], [`frechet`] and [`dtw`] of `prediction` against `ground_truth`.
    ///
    /// ```
    /// use llarva_trace::{metrics::TraceMetrics, Pixel, Trace};
    ///
    /// let gt = Trace::from_pixels([Pixel::new(0.0, 0.0), Pixel::new(10.0, 0.0)])?;
    /// let pred = Trace::from_pixels([Pixel::new(0.0, 2.0), Pixel::new(10.0, 2.0)])?;
    /// let m = TraceMetrics::compute(&pred, &gt)?;
    /// assert_eq!((m.ade_px, m.fde_px, m.frechet_px, m.dtw_px), (2.0, 2.0, 2.0, 4.0));
    /// # Ok::<(), llarva_trace::TraceError>(())
    /// ```
    pub fn compute(prediction: &Trace, ground_truth: &Trace) -> Result<Self, TraceError> {
        Ok(Self {
            ade_px: ade(prediction, ground_truth)?,
            fde_px: fde(prediction, ground_truth)?,
            frechet_px: frechet(prediction, ground_truth)?,
            dtw_px: dtw(prediction, ground_truth)?,
        })
    }
}
