//! Draws a ground-truth trace (solid yellow) and a predicted one (dashed green) over a synthetic
//! 128x128 front-camera frame, upscaled 4x, plus a strip of three frames of the same episode.
//!
//! ```text
//! cargo run -p llarva-trace --example overlay -- [OUTPUT_DIR]
//! ```
//!
//! Writes `trace_overlay.png` and `trace_strip.png` to `OUTPUT_DIR` (default: the system's
//! temporary directory).
#![allow(clippy::unwrap_used)]

use std::path::PathBuf;

use image::{Rgb, RgbImage};
use imageproc::drawing::{draw_filled_circle_mut, draw_polygon_mut};
use imageproc::point::Point;
use llarva_trace::draw::{overlay, save_png, strip, OverlayStyle};
use llarva_trace::{metrics::TraceMetrics, Camera, IntPixel, Trace};

/// A 150-step reach from above the robot to a block on the table, metres.
fn episode() -> Vec<[f64; 3]> {
    (0..150)
        .map(|i| {
            let s = i as f64 / 149.0;
            let ease = 0.5 - 0.5 * (std::f64::consts::PI * s).cos();
            [
                0.30 + 0.30 * ease,
                -0.18 + 0.36 * ease + 0.06 * (std::f64::consts::PI * ease).sin(),
                1.15 - 0.37 * ease + 0.10 * (std::f64::consts::PI * ease).sin(),
            ]
        })
        .collect()
}

fn quad(cam: &Camera, corners: [[f64; 3]; 4]) -> Option<Vec<Point<i32>>> {
    corners
        .iter()
        .map(|&c| {
            cam.project(c)
                .map(|p| Point::new(p.x.round() as i32, p.y.round() as i32))
        })
        .collect()
}

/// A flat-shaded stand-in for a simulator frame: wall, table, robot base and two blocks.
fn scene(cam: &Camera, gripper: Option<[f64; 3]>) -> RgbImage {
    let mut img = RgbImage::from_fn(128, 128, |_, y| {
        let shade = 150 + (y / 4) as u8;
        Rgb([shade, shade, shade.saturating_add(12)])
    });
    let top = 0.75;
    let mut fill = |corners: [[f64; 3]; 4], color: Rgb<u8>| {
        if let Some(poly) = quad(cam, corners) {
            draw_polygon_mut(&mut img, &poly, color);
        }
    };
    fill(
        [
            [-0.3, -0.7, top],
            [-0.3, 0.7, top],
            [0.9, 0.7, top],
            [0.9, -0.7, top],
        ],
        Rgb([150, 110, 75]),
    );
    fill(
        [
            [0.0, -0.1, top],
            [0.0, 0.1, top],
            [0.0, 0.1, 0.95],
            [0.0, -0.1, 0.95],
        ],
        Rgb([70, 70, 80]),
    );
    let block = |x: f64, y: f64, h: f64| {
        [
            [x, y - 0.03, h],
            [x, y + 0.03, h],
            [x + 0.06, y + 0.03, h],
            [x + 0.06, y - 0.03, h],
        ]
    };
    fill(block(0.57, 0.15, top + 0.05), Rgb([200, 40, 40]));
    fill(block(0.45, -0.25, top + 0.05), Rgb([40, 70, 200]));
    if let Some(p) = gripper.and_then(|g| cam.project(g)) {
        draw_filled_circle_mut(&mut img, (p.x as i32, p.y as i32), 3, Rgb([230, 230, 235]));
    }
    img
}

/// What a decent model might write: the text trace, drifting a few pixels towards the end.
fn fake_prediction(target: &Trace) -> Trace {
    let n = target.len().max(1) as f64;
    let ints: Vec<IntPixel> = target
        .pixels()
        .enumerate()
        .map(|(i, p)| {
            let drift = 4.0 * i as f64 / n;
            IntPixel::new(
                (p.x + drift).floor() as i32,
                (p.y - 0.6 * drift).floor() as i32,
            )
        })
        .collect();
    Trace::from_int_pixels(&ints)
}

fn main() -> Result<(), llarva_trace::TraceError> {
    let out_dir = std::env::args()
        .nth(1)
        .map(PathBuf::from)
        .unwrap_or_else(std::env::temp_dir);
    let cam = Camera::look_at(
        [1.3, 0.0, 1.6],
        [0.3, 0.0, 0.8],
        [0.0, 0.0, 1.0],
        45.0,
        128,
        128,
    )?;
    let positions = episode();
    let full = Trace::from_positions(&cam, &positions)?;

    let gt = full.from(0).subsample_release(30)?;
    let pred = fake_prediction(&gt);
    let m = TraceMetrics::compute(&pred, &gt)?;
    println!(
        "frame 0: {} points; ADE {:.2} px, FDE {:.2} px, Frechet {:.2} px, DTW {:.1} px",
        gt.len(),
        m.ade_px,
        m.fde_px,
        m.frechet_px,
        m.dtw_px
    );
    let picture = overlay(
        &scene(&cam, Some(positions[0])),
        Some(&gt),
        Some(&pred),
        &OverlayStyle::scaled(4),
    )?;
    let path = out_dir.join("trace_overlay.png");
    save_png(&picture, &path)?;
    println!("wrote {}", path.display());

    let frames = [0, 60, 120]
        .into_iter()
        .map(|t| {
            let gt = full.from(t).subsample_release(30)?;
            let pred = fake_prediction(&gt);
            overlay(
                &scene(&cam, Some(positions[t])),
                Some(&gt),
                Some(&pred),
                &OverlayStyle::scaled(2),
            )
        })
        .collect::<Result<Vec<_>, _>>()?;
    let path = out_dir.join("trace_strip.png");
    save_png(&strip(&frames, 6, Rgb([255, 255, 255]))?, &path)?;
    println!("wrote {}", path.display());
    Ok(())
}
