//! Overlays: colours land where the trace is, and hostile inputs neither panic nor hang.

use image::{Rgb, RgbImage};
use llarva_trace::draw::{draw_trace_mut, overlay, strip, upscale, LineKind, OverlayStyle};
use llarva_trace::{Pixel, Trace, TraceError};

fn line(y: f64) -> Trace {
    Trace::from_pixels((0..=20).map(|i| Pixel::new(14.0 + 5.0 * f64::from(i), y)))
        .expect("finite points make a trace")
}

#[test]
fn ground_truth_is_solid_and_prediction_dashed() {
    let frame = RgbImage::from_pixel(128, 128, Rgb([90, 90, 110]));
    let style = OverlayStyle::scaled(4);
    let out = overlay(&frame, Some(&line(40.0)), Some(&line(90.0)), &style).unwrap();
    assert_eq!(out.dimensions(), (512, 512));
    // Along the middle of each line, away from the markers, in output pixels.
    let row = |y: u32, color: Rgb<u8>| (80..400).filter(|&x| *out.get_pixel(x, y) == color).count();
    assert_eq!(
        row(160, style.ground_truth_color),
        320,
        "solid: every pixel"
    );
    let dashed = row(360, style.prediction_color);
    assert!(dashed > 120 && dashed < 280, "dashed: {dashed} of 320");
    // The halo separates the line from the background.
    assert_eq!(*out.get_pixel(200, 160 - 3), style.outline_color.unwrap());
}

#[test]
fn markers_are_drawn_at_both_ends() {
    let frame = RgbImage::new(128, 128);
    let style = OverlayStyle::scaled(2);
    let t = line(64.0);
    let out = overlay(&frame, Some(&t), None, &style).unwrap();
    let (first, last) = (t.first().unwrap().pixel, t.last().unwrap().pixel);
    // Above the line, inside the marker radius.
    for p in [first, last] {
        let (x, y) = ((p.x * 2.0) as u32, (p.y * 2.0) as u32 - 3);
        assert_eq!(
            *out.get_pixel(x, y),
            style.ground_truth_color,
            "marker at {p:?}"
        );
    }
}

#[test]
fn far_off_and_degenerate_traces_are_clipped() {
    let frame = RgbImage::new(64, 64);
    let style = OverlayStyle::scaled(3);
    let wild = Trace::from_pixels([
        Pixel::new(-1e12, -1e12),
        Pixel::new(1e300, 5.0),
        Pixel::new(f64::MAX, -f64::MAX),
        Pixel::new(30.0, 30.0),
        Pixel::new(30.0, 30.0),
    ])
    .unwrap();
    let out = overlay(&frame, Some(&wild), Some(&wild), &style).unwrap();
    assert_eq!(out.dimensions(), (192, 192));
    let single = Trace::from_pixels([Pixel::new(10.0, 10.0)]).unwrap();
    let mut canvas = upscale(&frame, 3).unwrap();
    draw_trace_mut(
        &mut canvas,
        &single,
        Rgb([255, 0, 0]),
        LineKind::Dashed,
        &style,
    )
    .unwrap();
    assert_eq!(*canvas.get_pixel(31, 31), Rgb([255, 0, 0]));
    draw_trace_mut(
        &mut canvas,
        &Trace::default(),
        Rgb([255, 0, 0]),
        LineKind::Solid,
        &style,
    )
    .unwrap();
}

#[test]
fn bad_styles_and_sizes_are_errors() {
    let frame = RgbImage::new(128, 128);
    let mut style = OverlayStyle::scaled(0);
    assert!(matches!(
        overlay(&frame, None, None, &style),
        Err(TraceError::InvalidScale(0))
    ));
    style.scale = 1000;
    let err = overlay(&frame, None, None, &style).unwrap_err();
    assert_eq!(
        err.to_string(),
        "output image of 128000x128000 pixels is empty or too large (1 to 16384 a side)"
    );
    let mut style = OverlayStyle::scaled(2);
    style.dash_px = f64::NAN;
    let err = overlay(&frame, None, None, &style).unwrap_err();
    assert!(err.to_string().contains("`dash_px`") && err.to_string().contains("NaN"));
    style.dash_px = 0.0;
    assert!(overlay(&frame, None, None, &style).is_err());
    assert!(upscale(&RgbImage::new(0, 5), 2).is_err());
}

#[test]
fn strip_places_frames_left_to_right() {
    let a = RgbImage::from_pixel(4, 4, Rgb([1, 1, 1]));
    let b = RgbImage::from_pixel(4, 2, Rgb([2, 2, 2]));
    let s = strip(&[a.clone(), b, a], 1, Rgb([9, 9, 9])).unwrap();
    assert_eq!(s.dimensions(), (14, 4));
    assert_eq!(*s.get_pixel(4, 0), Rgb([9, 9, 9]));
    assert_eq!(*s.get_pixel(5, 1), Rgb([2, 2, 2]));
    assert_eq!(*s.get_pixel(5, 3), Rgb([9, 9, 9]));
    assert_eq!(*s.get_pixel(13, 3), Rgb([1, 1, 1]));
}
