//! Pixels and traces: the end-effector's path in the image.

use serde::{Deserialize, Serialize};

use crate::{Camera, TraceError};

/// A sub-pixel image point in pixels: `x` to the right, `y` down, from the image's top-left
/// corner. Integer pixel `(i, j)` covers `[i, i+1) x [j, j+1)`, so its centre is
/// `(i + 0.5, j + 0.5)`.
///
/// ```
/// use llarva_trace::{IntPixel, Pixel};
///
/// let p = Pixel::new(12.7, 3.2);
/// assert_eq!(p.to_int(), IntPixel::new(12, 3));
/// ```
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct Pixel {
    /// Horizontal coordinate, pixels.
    pub x: f64,
    /// Vertical coordinate, pixels (down).
    pub y: f64,
}

impl Pixel {
    /// A pixel point from coordinates in pixels.
    ///
    /// ```
    /// let p = llarva_trace::Pixel::new(1.5, 2.0);
    /// assert_eq!((p.x, p.y), (1.5, 2.0));
    /// ```
    pub const fn new(x: f64, y: f64) -> Self {
        Self { x, y }
    }

    /// The integer pixel containing this point: `(floor(x), floor(y))`.
    ///
    /// Floor rather than round-to-nearest because pixel `i` covers `[i, i+1)`: every point
    /// [`Camera::in_frame`] accepts then lands on a pixel inside the image (`127.7` gives
    /// `127`, not `128`, on a 128-pixel image). Coordinates beyond the `i32` range saturate.
    ///
    /// ```
    /// use llarva_trace::{IntPixel, Pixel};
    ///
    /// assert_eq!(Pixel::new(127.7, 0.2).to_int(), IntPixel::new(127, 0));
    /// assert_eq!(Pixel::new(-0.5, 3.0).to_int(), IntPixel::new(-1, 3));
    /// ```
    pub fn to_int(self) -> IntPixel {
        // `as` saturates (and maps NaN to 0), which is what we want for far-off points.
        IntPixel::new(self.x.floor() as i32, self.y.floor() as i32)
    }

    /// Euclidean distance to another point, pixels.
    ///
    /// ```
    /// use llarva_trace::Pixel;
    ///
    /// assert_eq!(Pixel::new(0.0, 0.0).distance(Pixel::new(3.0, 4.0)), 5.0);
    /// ```
    pub fn distance(self, other: Pixel) -> f64 {
        let (dx, dy) = (self.x - other.x, self.y - other.y);
        let d = (dx * dx + dy * dy).sqrt();
        // `hypot` is several times slower and only matters when the squares overflow, so it is
        // kept for that case (far-off points, beyond 1e154 pixels).
        if d.is_finite() {
            d
        } else {
            dx.hypot(dy)
        }
    }
}

/// An integer pixel, as trace points are written in the model's text: column `x`, row `y`.
///
/// ```
/// use llarva_trace::IntPixel;
///
/// let p = IntPixel::new(64, 10);
/// assert_eq!((p.x, p.y), (64, 10));
/// ```
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default, Serialize, Deserialize)]
pub struct IntPixel {
    /// Column, pixels from the left.
    pub x: i32,
    /// Row, pixels from the top.
    pub y: i32,
}

impl IntPixel {
    /// An integer pixel from its column and row.
    ///
    /// ```
    /// assert_eq!(llarva_trace::IntPixel::new(3, 4).y, 4);
    /// ```
    pub const fn new(x: i32, y: i32) -> Self {
        Self { x, y }
    }

    /// The pixel's centre, `(x + 0.5, y + 0.5)`: the best sub-pixel guess for a point that was
    /// floored to this pixel.
    ///
    /// ```
    /// use llarva_trace::{IntPixel, Pixel};
    ///
    /// assert_eq!(IntPixel::new(3, 4).center(), Pixel::new(3.5, 4.5));
    /// assert_eq!(IntPixel::new(3, 4).center().to_int(), IntPixel::new(3, 4));
    /// ```
    pub fn center(self) -> Pixel {
        Pixel::new(f64::from(self.x) + 0.5, f64::from(self.y) + 0.5)
    }
}

/// One trace point: where the end-effector appears in the image at episode frame `frame`.
///
/// ```
/// use llarva_trace::{Pixel, TracePoint};
///
/// let p = TracePoint { frame: 7, pixel: Pixel::new(40.0, 52.5) };
/// assert_eq!(p.frame, 7);
/// ```
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct TracePoint {
    /// Episode frame (time step) index.
    pub frame: usize,
    /// Image position, pixels.
    pub pixel: Pixel,
}

/// A 2-D visual trace: image points in time order, each tagged with its episode frame.
///
/// Invariants, checked on construction and deserialization: every coordinate is finite and the
/// frames never decrease. Frames may repeat after [`Trace::resample_arc_length`], which tags an
/// interpolated point with the frame it was interpolated from. A trace serializes as a plain list
/// of points.
///
/// ```
/// use llarva_trace::{Camera, Trace};
///
/// let cam = Camera::look_at([1.3, 0.0, 1.6], [0.3, 0.0, 0.8], [0.0, 0.0, 1.0], 45.0, 128, 128)?;
/// let positions: Vec<[f64; 3]> =
///     (0..150).map(|i| [0.3, -0.2 + 0.4 * i as f64 / 149.0, 0.9]).collect();
/// let trace = Trace::from_positions(&cam, &positions)?;
/// assert_eq!(trace.len(), 150);
/// // What the release writes for frame 60: every stride-th point from 60 on.
/// let text = trace.from(60).subsample_release(30)?.to_int();
/// assert_eq!(text.len(), 30);
/// # Ok::<(), llarva_trace::TraceError>(())
/// ```
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(try_from = "Vec<TracePoint>", into = "Vec<TracePoint>")]
pub struct Trace {
    points: Vec<TracePoint>,
}

impl TryFrom<Vec<TracePoint>> for Trace {
    type Error = TraceError;

    fn try_from(points: Vec<TracePoint>) -> Result<Self, TraceError> {
        Trace::new(points)
    }
}

impl From<Trace> for Vec<TracePoint> {
    fn from(trace: Trace) -> Self {
        trace.points
    }
}

impl Trace {
    /// A trace from points, checking that coordinates are finite and frames never decrease.
    ///
    /// ```
    /// use llarva_trace::{Pixel, Trace, TracePoint};
    ///
    /// let p = |frame, x| TracePoint { frame, pixel: Pixel::new(x, 10.0) };
    /// assert_eq!(Trace::new(vec![p(0, 1.0), p(3, 2.0)])?.len(), 2);
    /// assert!(Trace::new(vec![p(3, 1.0), p(0, 2.0)]).is_err());
    /// # Ok::<(), llarva_trace::TraceError>(())
    /// ```
    pub fn new(points: Vec<TracePoint>) -> Result<Self, TraceError> {
        for (index, point) in points.iter().enumerate() {
            let Pixel { x, y } = point.pixel;
            if !(x.is_finite() && y.is_finite()) {
                return Err(TraceError::NonFinitePixel { x, y });
            }
            if index > 0 && point.frame < points[index - 1].frame {
                return Err(TraceError::FramesDecrease {
                    index,
                    previous: points[index - 1].frame,
                    frame: point.frame,
                });
            }
        }
        Ok(Self { points })
    }

    /// A trace from pixel points with no frame information (a prediction parsed from text, say);
    /// they get frames `0, 1, 2, ...`.
    ///
    /// ```
    /// use llarva_trace::{Pixel, Trace};
    ///
    /// let t = Trace::from_pixels([Pixel::new(1.0, 2.0), Pixel::new(3.0, 4.0)])?;
    /// assert_eq!(t.points()[1].frame, 1);
    /// # Ok::<(), llarva_trace::TraceError>(())
    /// ```
    pub fn from_pixels(pixels: impl IntoIterator<Item = Pixel>) -> Result<Self, TraceError> {
        Self::new(
            pixels
                .into_iter()
                .enumerate()
                .map(|(frame, pixel)| TracePoint { frame, pixel })
                .collect(),
        )
    }

    /// A trace from integer pixels (as the model writes them), placed at pixel centres (see
    /// [`IntPixel::center`]) with frames `0, 1, 2, ...`. The inverse of [`Trace::to_int`].
    ///
    /// ```
    /// use llarva_trace::{IntPixel, Trace};
    ///
    /// let text = [IntPixel::new(64, 80), IntPixel::new(66, 77)];
    /// let t = Trace::from_int_pixels(&text);
    /// assert_eq!(t.points()[0].pixel.x, 64.5);
    /// assert_eq!(t.to_int(), text);
    /// ```
    pub fn from_int_pixels(pixels: &[IntPixel]) -> Self {
        Self {
            points: pixels
                .iter()
                .enumerate()
                .map(|(frame, p)| TracePoint {
                    frame,
                    pixel: p.center(),
                })
                .collect(),
        }
    }

    /// Projects an episode's end-effector positions (metres, world frame, one per frame) through
    /// `camera`. Point `i` gets frame `i`; frames whose point is behind the camera or outside the
    /// image are skipped, as the release skips frames where the gripper was not detected.
    ///
    /// ```
    /// use llarva_trace::{Camera, Trace};
    ///
    /// let cam = Camera::look_at([1.3, 0.0, 1.6], [0.3, 0.0, 0.8], [0.0, 0.0, 1.0], 45.0, 128, 128)?;
    /// // The middle point is behind the camera.
    /// let t = Trace::from_positions(&cam, &[[0.3, 0.0, 0.8], [3.0, 0.0, 2.0], [0.4, 0.1, 0.8]])?;
    /// let frames: Vec<usize> = t.points().iter().map(|p| p.frame).collect();
    /// assert_eq!(frames, [0, 2]);
    /// assert!(Trace::from_positions(&cam, &[[f64::NAN, 0.0, 0.0]]).is_err());
    /// # Ok::<(), llarva_trace::TraceError>(())
    /// ```
    pub fn from_positions(camera: &Camera, positions: &[[f64; 3]]) -> Result<Self, TraceError> {
        let mut points = Vec::with_capacity(positions.len());
        for (frame, &p) in positions.iter().enumerate() {
            if let Some(pixel) = project_position(camera, frame, p)? {
                points.push(TracePoint { frame, pixel });
            }
        }
        Ok(Self { points })
    }

    /// The points, in order.
    ///
    /// ```
    /// use llarva_trace::{IntPixel, Trace};
    ///
    /// let t = Trace::from_int_pixels(&[IntPixel::new(1, 2)]);
    /// assert_eq!(t.points()[0].frame, 0);
    /// ```
    pub fn points(&self) -> &[TracePoint] {
        &self.points
    }

    /// The image positions, in order, without frames.
    ///
    /// ```
    /// use llarva_trace::{IntPixel, Pixel, Trace};
    ///
    /// let t = Trace::from_int_pixels(&[IntPixel::new(1, 2)]);
    /// assert_eq!(t.pixels().collect::<Vec<_>>(), [Pixel::new(1.5, 2.5)]);
    /// ```
    pub fn pixels(&self) -> impl ExactSizeIterator<Item = Pixel> + '_ {
        self.points.iter().map(|p| p.pixel)
    }

    /// Number of points.
    ///
    /// ```
    /// assert_eq!(llarva_trace::Trace::default().len(), 0);
    /// ```
    pub fn len(&self) -> usize {
        self.points.len()
    }

    /// Whether the trace has no points.
    ///
    /// ```
    /// assert!(llarva_trace::Trace::default().is_empty());
    /// ```
    pub fn is_empty(&self) -> bool {
        self.points.is_empty()
    }

    /// The first point, if any.
    ///
    /// ```
    /// use llarva_trace::{IntPixel, Trace};
    ///
    /// let t = Trace::from_int_pixels(&[IntPixel::new(1, 2), IntPixel::new(5, 6)]);
    /// assert_eq!(t.first().unwrap().pixel.to_int(), IntPixel::new(1, 2));
    /// ```
    pub fn first(&self) -> Option<&TracePoint> {
        self.points.first()
    }

    /// The last point, if any.
    ///
    /// ```
    /// use llarva_trace::{IntPixel, Trace};
    ///
    /// let t = Trace::from_int_pixels(&[IntPixel::new(1, 2), IntPixel::new(5, 6)]);
    /// assert_eq!(t.last().unwrap().frame, 1);
    /// ```
    pub fn last(&self) -> Option<&TracePoint> {
        self.points.last()
    }

    /// The part of the trace from frame `t` to the end of the episode, `P_{t:N}`: the points whose
    /// frame is at least `t`. Empty when `t` is past the last frame.
    ///
    /// ```
    /// use llarva_trace::{Pixel, Trace};
    ///
    /// let t = Trace::from_pixels((0..10).map(|i| Pixel::new(i as f64, 0.0)))?;
    /// assert_eq!(t.from(4).first().unwrap().frame, 4);
    /// assert_eq!(t.from(4).len(), 6);
    /// assert!(t.from(10).is_empty());
    /// # Ok::<(), llarva_trace::TraceError>(())
    /// ```
    pub fn from(&self, t: usize) -> Trace {
        // Frames never decrease, so the suffix starts at the first frame >= t.
        let start = self.points.partition_point(|p| p.frame < t);
        Trace {
            points: self.points[start..].to_vec(),
        }
    }

    /// Subsamples the way the LLARVA release does: `stride = max(1, floor(len / k))`, then every
    /// stride-th point starting at the first. The first point is always kept; the last is kept
    /// only when the stride happens to land on it (as in the release). With `k = 30` a long
    /// trace gives 30 to 59 points; a trace shorter than `k` is returned whole.
    ///
    /// ```
    /// use llarva_trace::{Pixel, Trace};
    ///
    /// let t = Trace::from_pixels((0..100).map(|i| Pixel::new(i as f64, 0.0)))?;
    /// let s = t.subsample_release(30)?; // stride 3
    /// assert_eq!(s.len(), 34);
    /// assert_eq!(s.first().unwrap().frame, 0);
    /// assert_eq!(s.last().unwrap().frame, 99);
    /// assert_eq!(t.subsample_release(40)?.last().unwrap().frame, 98); // stride 2: 99 dropped
    /// assert!(t.subsample_release(0).is_err());
    /// # Ok::<(), llarva_trace::TraceError>(())
    /// ```
    pub fn subsample_release(&self, k: usize) -> Result<Trace, TraceError> {
        if k == 0 {
            return Err(TraceError::InvalidCount {
                what: "a release subsample",
                min: 1,
                count: k,
            });
        }
        let stride = (self.points.len() / k).max(1);
        Ok(Trace {
            points: self.points.iter().step_by(stride).copied().collect(),
        })
    }

    /// Resamples to exactly `k >= 2` points evenly spaced by arc length (pixels) along the
    /// polyline, keeping both endpoints. An interpolated point takes the frame of the original
    /// point that starts its segment; the last point keeps the last frame. A single-point (or
    /// zero-length) trace gives `k` copies of its position.
    ///
    /// ```
    /// use llarva_trace::{Pixel, Trace};
    ///
    /// let t = Trace::from_pixels([Pixel::new(0.0, 0.0), Pixel::new(10.0, 0.0), Pixel::new(10.0, 10.0)])?;
    /// let r = t.resample_arc_length(5)?;
    /// let xs: Vec<(f64, f64)> = r.pixels().map(|p| (p.x, p.y)).collect();
    /// assert_eq!(xs, [(0.0, 0.0), (5.0, 0.0), (10.0, 0.0), (10.0, 5.0), (10.0, 10.0)]);
    /// assert!(Trace::default().resample_arc_length(5).is_err());
    /// # Ok::<(), llarva_trace::TraceError>(())
    /// ```
    pub fn resample_arc_length(&self, k: usize) -> Result<Trace, TraceError> {
        if k < 2 {
            return Err(TraceError::InvalidCount {
                what: "a resampled trace",
                min: 2,
                count: k,
            });
        }
        if self.points.is_empty() {
            return Err(TraceError::EmptyTrace("resampled"));
        }
        Ok(Trace {
            points: resample(&self.points, k),
        })
    }

    /// Total length of the polyline, pixels.
    ///
    /// ```
    /// use llarva_trace::{Pixel, Trace};
    ///
    /// let t = Trace::from_pixels([Pixel::new(0.0, 0.0), Pixel::new(3.0, 4.0), Pixel::new(3.0, 0.0)])?;
    /// assert_eq!(t.arc_length(), 9.0);
    /// # Ok::<(), llarva_trace::TraceError>(())
    /// ```
    pub fn arc_length(&self) -> f64 {
        self.points
            .windows(2)
            .map(|w| w[0].pixel.distance(w[1].pixel))
            .sum()
    }

    /// The points as integer pixels (see [`Pixel::to_int`]), as they are written in text.
    ///
    /// ```
    /// use llarva_trace::{IntPixel, Pixel, Trace};
    ///
    /// let t = Trace::from_pixels([Pixel::new(12.9, 40.1), Pixel::new(13.2, 38.7)])?;
    /// assert_eq!(t.to_int(), [IntPixel::new(12, 40), IntPixel::new(13, 38)]);
    /// # Ok::<(), llarva_trace::TraceError>(())
    /// ```
    pub fn to_int(&self) -> Vec<IntPixel> {
        self.pixels().map(Pixel::to_int).collect()
    }
}

/// Projects one position, failing on non-finite input and giving `None` for a point the camera
/// does not see.
pub(crate) fn project_position(
    camera: &Camera,
    frame: usize,
    p: [f64; 3],
) -> Result<Option<Pixel>, TraceError> {
    if !p.iter().all(|c| c.is_finite()) {
        return Err(TraceError::NonFinite {
            what: format!("end-effector position at frame {frame}"),
            value: p.to_vec(),
        });
    }
    Ok(camera.project(p).filter(|&px| camera.in_frame(px)))
}

/// Arc-length resampling to `k >= 1` points; `points` must not be empty. With `k = 1` only the
/// first point is kept.
pub(crate) fn resample(points: &[TracePoint], k: usize) -> Vec<TracePoint> {
    let (Some(&first), Some(&last)) = (points.first(), points.last()) else {
        return Vec::new();
    };
    if k == 1 {
        return vec![first];
    }
    let total: f64 = points
        .windows(2)
        .map(|w| w[0].pixel.distance(w[1].pixel))
        .sum();
    let mut out = Vec::with_capacity(k);
    out.push(first);
    if total > 0.0 {
        let mut seg = 0;
        // Arc length at the start of segment `seg`.
        let mut seg_start = 0.0;
        for j in 1..k - 1 {
            let s = total * j as f64 / (k - 1) as f64;
            let mut seg_len = points[seg].pixel.distance(points[seg + 1].pixel);
            while seg_start + seg_len <= s && seg + 2 < points.len() {
                seg_start += seg_len;
                seg += 1;
                seg_len = points[seg].pixel.distance(points[seg + 1].pixel);
            }
            let a = points[seg].pixel;
            let b = points[seg + 1].pixel;
            let f = if seg_len > 0.0 {
                ((s - seg_start) / seg_len).clamp(0.0, 1.0)
            } else {
                0.0
            };
            out.push(TracePoint {
                frame: points[seg].frame,
                pixel: Pixel::new(a.x + f * (b.x - a.x), a.y + f * (b.y - a.y)),
            });
        }
    } else {
        // No length to spread over: every point sits at the start.
        out.extend(std::iter::repeat_n(first, k - 2));
    }
    out.push(last);
    out
}
