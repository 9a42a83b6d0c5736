//! Pictures: traces drawn over RGB frames, strips of frames, PNG output.
//!
//! Drawing happens on an upscaled copy of the frame (nearest-neighbour, `scale` output pixels per
//! input pixel) so that a 128x128 simulator frame gives a legible figure. Trace coordinates stay
//! in input pixels; widths and lengths in [`OverlayStyle`] are in output pixels.
//!
//! ```
//! use image::{Rgb, RgbImage};
//! use llarva_trace::draw::{overlay, save_png, OverlayStyle};
//! use llarva_trace::{IntPixel, Trace};
//!
//! let frame = RgbImage::from_pixel(128, 128, Rgb([120, 100, 80]));
//! let predicted = Trace::from_int_pixels(&[IntPixel::new(30, 90), IntPixel::new(60, 70), IntPixel::new(95, 40)]);
//! let figure = overlay(&frame, None, Some(&predicted), &OverlayStyle::scaled(4))?; // 512x512
//! let dir = tempfile::tempdir().unwrap();
//! save_png(&figure, dir.path().join("prediction.png"))?;
//! # Ok::<(), llarva_trace::TraceError>(())
//! ```

use std::path::Path;

use image::{ImageFormat, Rgb, RgbImage};
use imageproc::drawing::{draw_filled_circle_mut, draw_filled_rect_mut};
use imageproc::rect::Rect;

use crate::{Trace, TraceError};

/// Largest output side this crate draws, pixels; larger requests are refused rather than
/// allocated.
///
/// ```
/// use image::RgbImage;
/// use llarva_trace::draw::{upscale, MAX_SIDE_PX};
///
/// assert!(upscale(&RgbImage::new(MAX_SIDE_PX / 4, 1), 4).is_ok());
/// assert!(upscale(&RgbImage::new(MAX_SIDE_PX / 4 + 1, 1), 4).is_err());
/// ```
pub const MAX_SIDE_PX: u32 = 16384;

/// Size of the prediction's markers relative to [`OverlayStyle::marker_radius_px`].
///
/// ```
/// use llarva_trace::draw::{OverlayStyle, PREDICTION_MARKER_RATIO};
///
/// let style = OverlayStyle::scaled(4);
/// // 3.6 output pixels against the ground truth's 6.
/// assert!((style.marker_radius_px * PREDICTION_MARKER_RATIO - 3.6).abs() < 1e-12);
/// ```
pub const PREDICTION_MARKER_RATIO: f64 = 0.6;

/// How a trace's line is drawn.
///
/// ```
/// use llarva_trace::draw::LineKind;
///
/// assert_ne!(LineKind::Solid, LineKind::Dashed);
/// ```
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LineKind {
    /// A continuous line (ground truth in the paper's figures).
    Solid,
    /// Dashes of [`OverlayStyle::dash_px`] separated by gaps of [`OverlayStyle::gap_px`]
    /// (predictions in the paper's figures).
    Dashed,
}

/// Colours and sizes for [`overlay`]. Lengths are in output pixels, after scaling.
///
/// ```
/// use llarva_trace::draw::OverlayStyle;
///
/// let style = OverlayStyle::scaled(4);
/// assert_eq!(style.scale, 4);
/// assert_eq!(style.line_width_px, 4.0);
/// assert_eq!(OverlayStyle::default(), OverlayStyle::scaled(1));
/// ```
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct OverlayStyle {
    /// Output pixels per input pixel, at least 1.
    pub scale: u32,
    /// Line width, output pixels.
    pub line_width_px: f64,
    /// Radius of the ground truth's start (disc) and end (square) markers, output pixels; the
    /// prediction's are [`PREDICTION_MARKER_RATIO`] of it, so that a prediction starting where
    /// the ground truth does leaves a yellow ring around its green dot.
    pub marker_radius_px: f64,
    /// Dash length of dashed lines, output pixels.
    pub dash_px: f64,
    /// Gap between dashes, output pixels.
    pub gap_px: f64,
    /// Ground-truth colour; yellow as in the paper's figures.
    pub ground_truth_color: Rgb<u8>,
    /// Prediction colour; green as in the paper's figures.
    pub prediction_color: Rgb<u8>,
    /// A 1-pixel halo under lines and markers so they read on light and dark backgrounds;
    /// `None` for none.
    pub outline_color: Option<Rgb<u8>>,
}

impl Default for OverlayStyle {
    fn default() -> Self {
        Self::scaled(1)
    }
}

impl OverlayStyle {
    /// The default style for a given scale: sizes grow with it, and the dark halo is on from
    /// scale 2 (at scale 1 it would hide too much of a small frame).
    ///
    /// ```
    /// use llarva_trace::draw::OverlayStyle;
    ///
    /// assert!(OverlayStyle::scaled(1).outline_color.is_none());
    /// assert!(OverlayStyle::scaled(4).outline_color.is_some());
    /// ```
    pub fn scaled(scale: u32) -> Self {
        let s = f64::from(scale.max(1));
        Self {
            scale,
            line_width_px: s,
            marker_radius_px: 1.25 * s + 1.0,
            dash_px: 2.5 * s + 1.0,
            gap_px: 1.5 * s + 1.0,
            ground_truth_color: Rgb([255, 220, 0]),
            prediction_color: Rgb([0, 230, 64]),
            outline_color: (scale >= 2).then_some(Rgb([20, 20, 20])),
        }
    }

    fn check(&self) -> Result<(), TraceError> {
        if self.scale == 0 {
            return Err(TraceError::InvalidScale(self.scale));
        }
        for (field, value) in [
            ("line_width_px", self.line_width_px),
            ("marker_radius_px", self.marker_radius_px),
            ("dash_px", self.dash_px),
            ("gap_px", self.gap_px),
        ] {
            if !(value.is_finite() && value >= 0.0 && value <= f64::from(MAX_SIDE_PX)) {
                return Err(TraceError::InvalidStyle { field, value });
            }
        }
        if self.dash_px == 0.0 {
            return Err(TraceError::InvalidStyle {
                field: "dash_px",
                value: self.dash_px,
            });
        }
        Ok(())
    }
}

fn check_size(width: u64, height: u64) -> Result<(u32, u32), TraceError> {
    let max = u64::from(MAX_SIDE_PX);
    if width == 0 || height == 0 || width > max || height > max {
        return Err(TraceError::ImageTooLarge { width, height });
    }
    // Both fit in u32: they are at most MAX_SIDE_PX.
    Ok((width as u32, height as u32))
}

/// A nearest-neighbour upscaled copy of `image`: each input pixel becomes a `scale` x `scale`
/// block.
///
/// ```
/// use image::{Rgb, RgbImage};
///
/// let img = RgbImage::from_pixel(2, 3, Rgb([9, 9, 9]));
/// let big = llarva_trace::draw::upscale(&img, 4)?;
/// assert_eq!(big.dimensions(), (8, 12));
/// assert!(llarva_trace::draw::upscale(&img, 0).is_err());
/// # Ok::<(), llarva_trace::TraceError>(())
/// ```
pub fn upscale(image: &RgbImage, scale: u32) -> Result<RgbImage, TraceError> {
    if scale == 0 {
        return Err(TraceError::InvalidScale(scale));
    }
    let (w, h) = check_size(
        u64::from(image.width()) * u64::from(scale),
        u64::from(image.height()) * u64::from(scale),
    )?;
    if scale == 1 {
        return Ok(image.clone());
    }
    Ok(RgbImage::from_fn(w, h, |x, y| {
        *image.get_pixel(x / scale, y / scale)
    }))
}

/// Draws one trace on a canvas that is already `style.scale` times the trace's image: the line,
/// then a disc on the first point and a square on the last, each over a halo when
/// `style.outline_color` is set. Parts outside the canvas are clipped.
///
/// ```
/// use image::{Rgb, RgbImage};
/// use llarva_trace::draw::{draw_trace_mut, LineKind, OverlayStyle};
/// use llarva_trace::{Pixel, Trace};
///
/// let mut canvas = RgbImage::new(64, 64);
/// let trace = Trace::from_pixels([Pixel::new(4.0, 4.0), Pixel::new(60.0, 60.0)])?;
/// let style = OverlayStyle::scaled(1);
/// draw_trace_mut(&mut canvas, &trace, style.ground_truth_color, LineKind::Solid, &style)?;
/// assert_eq!(*canvas.get_pixel(32, 32), style.ground_truth_color);
/// # Ok::<(), llarva_trace::TraceError>(())
/// ```
pub fn draw_trace_mut(
    canvas: &mut RgbImage,
    trace: &Trace,
    color: Rgb<u8>,
    kind: LineKind,
    style: &OverlayStyle,
) -> Result<(), TraceError> {
    style.check()?;
    draw_line(canvas, trace, color, kind, style);
    draw_markers(canvas, trace, color, style.marker_radius_px, style);
    Ok(())
}

fn scaled_points(trace: &Trace, scale: u32) -> Vec<(f64, f64)> {
    let s = f64::from(scale);
    trace.pixels().map(|p| (p.x * s, p.y * s)).collect()
}

fn draw_line(
    canvas: &mut RgbImage,
    trace: &Trace,
    color: Rgb<u8>,
    kind: LineKind,
    style: &OverlayStyle,
) {
    let points = scaled_points(trace, style.scale);
    let dash = match kind {
        LineKind::Solid => None,
        LineKind::Dashed => Some((style.dash_px, style.gap_px)),
    };
    let radius = ((style.line_width_px - 1.0) / 2.0).round().max(0.0) as i32;
    if let Some(halo) = style.outline_color {
        stamp_polyline(canvas, &points, radius + 1, halo, dash);
    }
    stamp_polyline(canvas, &points, radius, color, dash);
}

fn draw_markers(
    canvas: &mut RgbImage,
    trace: &Trace,
    color: Rgb<u8>,
    radius_px: f64,
    style: &OverlayStyle,
) {
    let points = scaled_points(trace, style.scale);
    let (Some(&start), Some(&end)) = (points.first(), points.last()) else {
        return;
    };
    let r = radius_px.round() as i32;
    let halo = style.outline_color;
    if let Some(c) = clip_center(canvas, start, r + 1) {
        if let Some(h) = halo {
            draw_filled_circle_mut(canvas, c, r + 1, h);
        }
        draw_filled_circle_mut(canvas, c, r, color);
    }
    // A square, not a second disc, so start and end differ in shape as well as position.
    if let Some(c) = clip_center(canvas, end, r + 1) {
        if let Some(h) = halo {
            draw_square(canvas, c, r + 1, h);
        }
        draw_square(canvas, c, r, color);
    }
}

fn draw_square(canvas: &mut RgbImage, (x, y): (i32, i32), half: i32, color: Rgb<u8>) {
    let side = (2 * half + 1).max(1) as u32;
    draw_filled_rect_mut(
        canvas,
        Rect::at(x - half, y - half).of_size(side, side),
        color,
    );
}

/// The integer pixel under `p`, or `None` when a mark of radius `r` there would not touch the
/// canvas (which also keeps far-off points from overflowing `i32`).
fn clip_center(canvas: &RgbImage, (x, y): (f64, f64), r: i32) -> Option<(i32, i32)> {
    let r = f64::from(r);
    let inside = x >= -r
        && y >= -r
        && x < f64::from(canvas.width()) + r
        && y < f64::from(canvas.height()) + r;
    inside.then(|| (x.floor() as i32, y.floor() as i32))
}

/// Draws a thick polyline by stamping discs every half pixel; imageproc has no thick lines, and
/// stamping also makes dashes continue across vertices and lets caps round themselves.
fn stamp_polyline(
    canvas: &mut RgbImage,
    points: &[(f64, f64)],
    radius: i32,
    color: Rgb<u8>,
    dash: Option<(f64, f64)>,
) {
    const STEP_PX: f64 = 0.5;
    let margin = f64::from(radius + 1);
    let bounds = (
        -margin,
        -margin,
        f64::from(canvas.width()) + margin,
        f64::from(canvas.height()) + margin,
    );
    let mut travelled = 0.0;
    let mut last_stamp = None;
    for w in points.windows(2) {
        let (a, b) = (w[0], w[1]);
        let len = (b.0 - a.0).hypot(b.1 - a.1);
        if !len.is_finite() {
            continue;
        }
        if let Some((t0, t1)) = clip_segment(a, b, bounds) {
            let steps = ((t1 - t0) * len / STEP_PX).ceil() as usize;
            for i in 0..=steps {
                let t = if steps == 0 {
                    t0
                } else {
                    t0 + (t1 - t0) * i as f64 / steps as f64
                };
                if let Some((on, off)) = dash {
                    if (travelled + t * len) % (on + off) >= on {
                        continue;
                    }
                }
                let c = (
                    (a.0 + t * (b.0 - a.0)).floor() as i32,
                    (a.1 + t * (b.1 - a.1)).floor() as i32,
                );
                if last_stamp != Some(c) {
                    draw_filled_circle_mut(canvas, c, radius, color);
                    last_stamp = Some(c);
                }
            }
        }
        travelled += len;
    }
}

/// Liang–Barsky: the parameter range `[t0, t1]` of segment `a`–`b` inside the box, if any.
fn clip_segment(
    a: (f64, f64),
    b: (f64, f64),
    (xmin, ymin, xmax, ymax): (f64, f64, f64, f64),
) -> Option<(f64, f64)> {
    let (dx, dy) = (b.0 - a.0, b.1 - a.1);
    let mut t0: f64 = 0.0;
    let mut t1: f64 = 1.0;
    for (p, q) in [
        (-dx, a.0 - xmin),
        (dx, xmax - a.0),
        (-dy, a.1 - ymin),
        (dy, ymax - a.1),
    ] {
        if p == 0.0 {
            if q < 0.0 {
                return None;
            }
        } else {
            let r = q / p;
            if p < 0.0 {
                t0 = t0.max(r);
            } else {
                t1 = t1.min(r);
            }
        }
    }
    (t0 <= t1).then_some((t0, t1))
}

/// The paper's figure: an upscaled copy of `image` with the ground truth drawn solid (yellow by
/// default) and the prediction dashed (green by default) on top, each with a disc at its start
/// and a square at its end (the prediction's smaller, see [`PREDICTION_MARKER_RATIO`]). Traces are in `image`'s pixels; either may be `None`.
///
/// ```
/// use image::{Rgb, RgbImage};
/// use llarva_trace::draw::{overlay, OverlayStyle};
/// use llarva_trace::{Pixel, Trace};
///
/// let frame = RgbImage::from_pixel(128, 128, Rgb([90, 90, 110]));
/// let gt = Trace::from_pixels((0..30).map(|i| Pixel::new(20.0 + 3.0 * i as f64, 100.0 - 2.0 * i as f64)))?;
/// let pred = Trace::from_pixels((0..30).map(|i| Pixel::new(22.0 + 3.0 * i as f64, 96.0 - 2.0 * i as f64)))?;
/// let style = OverlayStyle::scaled(4);
/// let out = overlay(&frame, Some(&gt), Some(&pred), &style)?;
/// assert_eq!(out.dimensions(), (512, 512));
/// assert!(out.pixels().any(|p| *p == style.ground_truth_color));
/// assert!(out.pixels().any(|p| *p == style.prediction_color));
/// # Ok::<(), llarva_trace::TraceError>(())
/// ```
pub fn overlay(
    image: &RgbImage,
    ground_truth: Option<&Trace>,
    prediction: Option<&Trace>,
    style: &OverlayStyle,
) -> Result<RgbImage, TraceError> {
    style.check()?;
    let mut canvas = upscale(image, style.scale)?;
    let layers = [
        (
            ground_truth,
            style.ground_truth_color,
            LineKind::Solid,
            style.marker_radius_px,
        ),
        (
            prediction,
            style.prediction_color,
            LineKind::Dashed,
            style.marker_radius_px * PREDICTION_MARKER_RATIO,
        ),
    ];
    for (trace, color, kind, _) in layers {
        if let Some(trace) = trace {
            draw_line(&mut canvas, trace, color, kind, style);
        }
    }
    // Markers last, so a line never hides where a trace starts or ends.
    for (trace, color, _, radius) in layers {
        if let Some(trace) = trace {
            draw_markers(&mut canvas, trace, color, radius, style);
        }
    }
    Ok(canvas)
}

/// Frames side by side, left to right, `gap_px` pixels of `background` apart; frames shorter
/// than the tallest are top-aligned on `background`.
///
/// ```
/// use image::{Rgb, RgbImage};
///
/// let a = RgbImage::from_pixel(10, 8, Rgb([255, 0, 0]));
/// let b = RgbImage::from_pixel(6, 12, Rgb([0, 0, 255]));
/// let s = llarva_trace::draw::strip(&[a, b], 2, Rgb([255, 255, 255]))?;
/// assert_eq!(s.dimensions(), (18, 12));
/// assert_eq!(*s.get_pixel(11, 0), Rgb([255, 255, 255]));
/// assert_eq!(*s.get_pixel(12, 0), Rgb([0, 0, 255]));
/// assert!(llarva_trace::draw::strip(&[], 2, Rgb([0, 0, 0])).is_err());
/// # Ok::<(), llarva_trace::TraceError>(())
/// ```
pub fn strip(
    frames: &[RgbImage],
    gap_px: u32,
    background: Rgb<u8>,
) -> Result<RgbImage, TraceError> {
    if frames.is_empty() {
        return Err(TraceError::NoFrames);
    }
    let width: u64 = frames.iter().map(|f| u64::from(f.width())).sum::<u64>()
        + u64::from(gap_px) * (frames.len() as u64 - 1);
    let height = frames
        .iter()
        .map(|f| u64::from(f.height()))
        .max()
        .unwrap_or(0);
    let (w, h) = check_size(width, height)?;
    let mut out = RgbImage::from_pixel(w, h, background);
    let mut x0: u32 = 0;
    for frame in frames {
        for (x, y, p) in frame.enumerate_pixels() {
            out.put_pixel(x0 + x, y, *p);
        }
        x0 += frame.width() + gap_px;
    }
    Ok(out)
}

/// Writes `image` as a PNG file.
///
/// ```
/// use image::{Rgb, RgbImage};
///
/// let dir = tempfile::tempdir().unwrap();
/// let path = dir.path().join("frame.png");
/// llarva_trace::draw::save_png(&RgbImage::from_pixel(4, 4, Rgb([1, 2, 3])), &path)?;
/// assert!(path.exists());
/// assert!(llarva_trace::draw::save_png(&RgbImage::new(4, 4), dir.path().join("no/such/dir.png")).is_err());
/// # Ok::<(), llarva_trace::TraceError>(())
/// ```
pub fn save_png(image: &RgbImage, path: impl AsRef<Path>) -> Result<(), TraceError> {
    let path = path.as_ref();
    image
        .save_with_format(path, ImageFormat::Png)
        .map_err(|source| TraceError::Png {
            path: path.to_path_buf(),
            source,
        })
}
