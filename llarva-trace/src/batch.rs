//! Whole-episode and whole-dataset operations on `ndarray` arrays.

use ndarray::{Array1, Array2, ArrayView1, ArrayView2};

use crate::trace::project_position;
use crate::{Camera, Pixel, Trace, TraceError, TracePoint};

fn check_columns(
    array: &ArrayView2<'_, f64>,
    columns: usize,
    expected: &'static str,
) -> Result<(), TraceError> {
    if array.ncols() == columns {
        Ok(())
    } else {
        Err(TraceError::Shape {
            expected,
            found: array.shape().to_vec(),
        })
    }
}

impl Camera {
    /// Projects an `N x 3` array of world points (metres) to an `N x 2` array of pixels
    /// `(u, v)`. Rows whose point [`Camera::project`] rejects (behind the camera, or not finite)
    /// are NaN, the usual missing-value marker in arrays; rows outside the image are kept.
    ///
    /// ```
    /// use llarva_trace::Camera;
    /// use ndarray::array;
    ///
    /// let cam = Camera::look_at([1.3, 0.0, 1.6], [0.3, 0.0, 0.8], [0.0, 0.0, 1.0], 45.0, 128, 128)?;
    /// let uv = cam.project_many(array![[0.3, 0.0, 0.8], [2.0, 0.0, 2.0]].view())?;
    /// assert_eq!(uv.shape(), [2, 2]);
    /// assert!((uv[[0, 0]] - 64.0).abs() < 1e-9);
    /// assert!(uv[[1, 0]].is_nan());
    /// assert!(cam.project_many(array![[1.0, 2.0]].view()).is_err());
    /// # Ok::<(), llarva_trace::TraceError>(())
    /// ```
    pub fn project_many(&self, points: ArrayView2<'_, f64>) -> Result<Array2<f64>, TraceError> {
        check_columns(&points, 3, "an N x 3 array of points")?;
        let mut out = Array2::from_elem((points.nrows(), 2), f64::NAN);
        for (row, mut uv) in points.rows().into_iter().zip(out.rows_mut()) {
            if let Some(p) = self.project([row[0], row[1], row[2]]) {
                uv[0] = p.x;
                uv[1] = p.y;
            }
        }
        Ok(out)
    }

    /// Whether each of an `N x 3` array of world points (metres) projects inside the image.
    ///
    /// ```
    /// use llarva_trace::Camera;
    /// use ndarray::array;
    ///
    /// let cam = Camera::look_at([1.3, 0.0, 1.6], [0.3, 0.0, 0.8], [0.0, 0.0, 1.0], 45.0, 128, 128)?;
    /// let seen = cam.in_frame_many(array![[0.3, 0.0, 0.8], [2.0, 0.0, 2.0], [0.3, 5.0, 0.8]].view())?;
    /// assert_eq!(seen.to_vec(), [true, false, false]);
    /// # Ok::<(), llarva_trace::TraceError>(())
    /// ```
    pub fn in_frame_many(&self, points: ArrayView2<'_, f64>) -> Result<Array1<bool>, TraceError> {
        check_columns(&points, 3, "an N x 3 array of points")?;
        Ok(points
            .rows()
            .into_iter()
            .map(|r| {
                self.project([r[0], r[1], r[2]])
                    .is_some_and(|p| self.in_frame(p))
            })
            .collect())
    }

    /// Unprojects an `N x 2` array of pixels with `N` depths along the optical axis (metres) to
    /// an `N x 3` array of world points (metres). Fails on the first bad depth or pixel.
    ///
    /// ```
    /// use llarva_trace::Camera;
    /// use ndarray::array;
    ///
    /// let cam = Camera::look_at([1.3, 0.0, 1.6], [0.3, 0.0, 0.8], [0.0, 0.0, 1.0], 45.0, 128, 128)?;
    /// let depth = (1.0f64 + 0.64).sqrt();
    /// let xyz = cam.unproject_many(array![[64.0, 64.0]].view(), array![depth].view())?;
    /// assert!((xyz[[0, 0]] - 0.3).abs() < 1e-12 && (xyz[[0, 2]] - 0.8).abs() < 1e-12);
    /// assert!(cam.unproject_many(array![[64.0, 64.0]].view(), array![1.0, 2.0].view()).is_err());
    /// # Ok::<(), llarva_trace::TraceError>(())
    /// ```
    pub fn unproject_many(
        &self,
        pixels: ArrayView2<'_, f64>,
        depths_m: ArrayView1<'_, f64>,
    ) -> Result<Array2<f64>, TraceError> {
        check_columns(&pixels, 2, "an N x 2 array of pixels")?;
        if pixels.nrows() != depths_m.len() {
            return Err(TraceError::LengthMismatch {
                pixels: pixels.nrows(),
                depths: depths_m.len(),
            });
        }
        let mut out = Array2::zeros((pixels.nrows(), 3));
        for ((uv, &depth), mut xyz) in pixels.rows().into_iter().zip(depths_m).zip(out.rows_mut()) {
            let p = self.unproject(Pixel::new(uv[0], uv[1]), depth)?;
            xyz[0] = p[0];
            xyz[1] = p[1];
            xyz[2] = p[2];
        }
        Ok(out)
    }
}

impl Trace {
    /// [`Trace::from_positions`] for an `N x 3` array of end-effector positions (metres), one row
    /// per frame.
    ///
    /// ```
    /// use llarva_trace::{Camera, Trace};
    /// use ndarray::array;
    ///
    /// let cam = Camera::look_at([1.3, 0.0, 1.6], [0.3, 0.0, 0.8], [0.0, 0.0, 1.0], 45.0, 128, 128)?;
    /// let t = Trace::from_positions_array(&cam, array![[0.3, 0.0, 0.8], [0.3, 0.1, 0.8]].view())?;
    /// assert_eq!(t.len(), 2);
    /// # Ok::<(), llarva_trace::TraceError>(())
    /// ```
    pub fn from_positions_array(
        camera: &Camera,
        positions: ArrayView2<'_, f64>,
    ) -> Result<Trace, TraceError> {
        check_columns(&positions, 3, "an N x 3 array of positions")?;
        let mut points = Vec::with_capacity(positions.nrows());
        for (frame, row) in positions.rows().into_iter().enumerate() {
            if let Some(pixel) = project_position(camera, frame, [row[0], row[1], row[2]])? {
                points.push(TracePoint { frame, pixel });
            }
        }
        Trace::new(points)
    }

    /// The trace as an `N x 2` array of pixels `(x, y)`.
    ///
    /// ```
    /// use llarva_trace::{Pixel, Trace};
    ///
    /// let t = Trace::from_pixels([Pixel::new(1.0, 2.0), Pixel::new(3.0, 4.0)])?;
    /// assert_eq!(t.to_array(), ndarray::array![[1.0, 2.0], [3.0, 4.0]]);
    /// # Ok::<(), llarva_trace::TraceError>(())
    /// ```
    pub fn to_array(&self) -> Array2<f64> {
        let mut out = Array2::zeros((self.len(), 2));
        for (p, mut row) in self.pixels().zip(out.rows_mut()) {
            row[0] = p.x;
            row[1] = p.y;
        }
        out
    }
}

/// The release's text trace for every frame of an episode: entry `t` is
/// `P_{t:N}` subsampled with [`Trace::subsample_release`]`(k)`, from an `N x 3` array of
/// end-effector positions (metres). Frames the camera does not see are dropped before
/// subsampling, so the stride counts visible points.
///
/// ```
/// use llarva_trace::{episode_traces, Camera};
/// use ndarray::Array2;
///
/// let cam = Camera::look_at([1.3, 0.0, 1.6], [0.3, 0.0, 0.8], [0.0, 0.0, 1.0], 45.0, 128, 128)?;
/// let positions = Array2::from_shape_fn((150, 3), |(i, c)| [0.3, 0.002 * i as f64 - 0.15, 0.9][c]);
/// let traces = episode_traces(&cam, positions.view(), 30)?;
/// assert_eq!(traces.len(), 150);
/// assert_eq!(traces[0].len(), 30);
/// assert_eq!(traces[140].len(), 10); // fewer than 30 left: all of them
/// # Ok::<(), llarva_trace::TraceError>(())
/// ```
pub fn episode_traces(
    camera: &Camera,
    positions: ArrayView2<'_, f64>,
    k: usize,
) -> Result<Vec<Trace>, TraceError> {
    let full = Trace::from_positions_array(camera, positions)?;
    (0..positions.nrows())
        .map(|t| full.from(t).subsample_release(k))
        .collect()
}
