//! Loss curves of training runs as PNG (`OUT/loss_curve.png`, as `llarva pretrain`,
//! `fine-tune`, `image-bc` and `train-keyframes` draw them), drawn with plotters' bitmap
//! backend and a font shipped inside a crate, so that no system font is needed. The curves are
//! read from the runs' logs: llarva-model's `train_log.jsonl` and `val_log.jsonl`
//! ([`draw_run_loss_curve`]), or the keyframe training's `keyframe_log.jsonl`
//! ([`draw_keyframe_loss_curve`]), which is this crate's.

use std::path::{Path, PathBuf};
use std::sync::Once;

use anyhow::Context;
use plotters::prelude::*;

/// The font family name the bundled font is registered under.
const FONT: &str = "llarva-sans";

fn register_font() {
    static ONCE: Once = Once::new();
    ONCE.call_once(|| {
        if plotters::style::register_font(
            FONT,
            FontStyle::Normal,
            epaint_default_fonts::UBUNTU_LIGHT,
        )
        .is_err()
        {
            tracing::warn!("the bundled font did not load; the plot will have no text");
        }
    });
}

/// One line of a plot: (x, y) points.
#[derive(Debug, Clone)]
pub struct Curve {
    /// The legend's label.
    pub name: &'static str,
    /// The points, in x order.
    pub points: Vec<(f64, f64)>,
    /// Draw the raw points faintly and an exponential moving average over them.
    pub smooth: bool,
}

/// An exponential moving average with a window of about 2% of the points.
fn smoothed(points: &[(f64, f64)]) -> Vec<(f64, f64)> {
    let alpha = 2.0 / ((points.len() as f64 / 50.0).max(1.0) + 1.0);
    let mut avg = None;
    points
        .iter()
        .map(|&(x, y)| {
            let a = avg.map_or(y, |a: f64| a + alpha * (y - a));
            avg = Some(a);
            (x, a)
        })
        .collect()
}

/// Draws `curves` against the optimizer step, loss (named `y_desc`) on a log axis, into the PNG
/// `path` (written atomically).
///
/// # Errors
/// When drawing or writing fails.
pub fn loss_curve(path: &Path, title: &str, y_desc: &str, curves: &[Curve]) -> anyhow::Result<()> {
    register_font();
    let (width, height) = (900u32, 540u32);
    let mut buffer = vec![255u8; (width * height * 3) as usize];
    let all: Vec<(f64, f64)> = curves
        .iter()
        .flat_map(|c| c.points.iter().copied())
        .filter(|(_, y)| y.is_finite() && *y > 0.0)
        .collect();
    let x_max = all.iter().map(|p| p.0).fold(1.0, f64::max);
    let y_min = all.iter().map(|p| p.1).fold(f64::INFINITY, f64::min);
    let y_max = all.iter().map(|p| p.1).fold(0.0, f64::max);
    let (y_min, y_max) = if all.is_empty() {
        (0.1, 10.0)
    } else {
        (y_min * 0.9, (y_max * 1.1).max(y_min * 1.2))
    };
    {
        let root = BitMapBackend::with_buffer(&mut buffer, (width, height)).into_drawing_area();
        root.fill(&WHITE).map_err(|e| anyhow::anyhow!("{e}"))?;
        // A log axis when the loss spans a decade or more, else a linear one (a log axis over
        // a narrow range gets no tick labels).
        if y_max / y_min >= 10.0 {
            let chart = builder(&root, title)
                .build_cartesian_2d(0f64..x_max, (y_min..y_max).log_scale())
                .map_err(|e| anyhow::anyhow!("{e}"))?;
            draw_curves(chart, y_desc, curves)?;
        } else {
            let chart = builder(&root, title)
                .build_cartesian_2d(0f64..x_max, y_min..y_max)
                .map_err(|e| anyhow::anyhow!("{e}"))?;
            draw_curves(chart, y_desc, curves)?;
        }
        root.present().map_err(|e| anyhow::anyhow!("{e}"))?;
    }
    let image = image::RgbImage::from_raw(width, height, buffer)
        .context("the plot buffer has the wrong size")?;
    let mut bytes = Vec::new();
    image
        .write_to(
            &mut std::io::Cursor::new(&mut bytes),
            image::ImageFormat::Png,
        )
        .context("cannot encode the plot")?;
    llarva_model::write_atomic(path, &bytes)?;
    Ok(())
}

/// Draws `OUT/loss_curve.png` from a training run's `OUT/train_log.jsonl` (smoothed) and
/// `OUT/val_log.jsonl` ([`llarva_model::run::TrainingRun`]'s logs), the loss named `y_desc`,
/// and returns its path.
///
/// # Errors
/// A log that does not parse, or a plot that cannot be drawn or written (naming the file).
pub fn draw_run_loss_curve(out: &Path, title: &str, y_desc: &str) -> anyhow::Result<PathBuf> {
    use llarva_model::run::{read_points, TRAIN_LOG, VAL_LOG};
    let curve_path = out.join("loss_curve.png");
    let train_curve = read_points(&out.join(TRAIN_LOG), 1)?;
    let val_curve = read_points(&out.join(VAL_LOG), 0)?;
    loss_curve(
        &curve_path,
        title,
        y_desc,
        &[
            Curve {
                name: "train",
                points: train_curve,
                smooth: true,
            },
            Curve {
                name: "validation",
                points: val_curve,
                smooth: false,
            },
        ],
    )
    .with_context(|| format!("cannot draw {}", curve_path.display()))?;
    Ok(curve_path)
}

/// Draws `OUT/loss_curve.png` from the keyframe training's `OUT/keyframe_log.jsonl`
/// ([`crate::keyframe::KeyframeTraining::run`]) and returns its path.
///
/// # Errors
/// A log that does not parse, or a plot that cannot be drawn or written.
pub fn draw_keyframe_loss_curve(out: &Path, title: &str) -> anyhow::Result<PathBuf> {
    let curve = out.join("loss_curve.png");
    let points = llarva_model::run::read_points(&out.join(crate::keyframe::KEYFRAME_LOG), 1)?;
    loss_curve(
        &curve,
        title,
        "loss (heat-map cross-entropy + weighted depth, yaw, heads)",
        &[Curve {
            name: "train",
            points,
            smooth: true,
        }],
    )?;
    Ok(curve)
}

fn builder<'a, 'b>(
    root: &'a DrawingArea<BitMapBackend<'b>, plotters::coord::Shift>,
    title: &str,
) -> ChartBuilder<'a, 'b, BitMapBackend<'b>> {
    let mut b = ChartBuilder::on(root);
    b.caption(title, (FONT, 22))
        .margin(16)
        .x_label_area_size(44)
        .y_label_area_size(64);
    b
}

type Chart<'a, Y> =
    ChartContext<'a, BitMapBackend<'a>, Cartesian2d<plotters::coord::types::RangedCoordf64, Y>>;

fn draw_curves<'a, Y>(mut chart: Chart<'a, Y>, y_desc: &str, curves: &[Curve]) -> anyhow::Result<()>
where
    Y: Ranged<ValueType = f64> + plotters::coord::ranged1d::ValueFormatter<f64>,
{
    chart
        .configure_mesh()
        .x_desc("optimizer step")
        .x_label_formatter(&|x| format!("{x:.0}"))
        .y_desc(y_desc)
        .label_style((FONT, 15))
        .axis_desc_style((FONT, 16))
        .light_line_style(RGBColor(235, 235, 235))
        .draw()
        .map_err(|e| anyhow::anyhow!("{e}"))?;
    let colours = [RGBColor(31, 119, 180), RGBColor(214, 39, 40)];
    for (i, curve) in curves.iter().enumerate() {
        let colour = colours[i % colours.len()];
        let points: Vec<(f64, f64)> = curve
            .points
            .iter()
            .copied()
            .filter(|(_, y)| y.is_finite() && *y > 0.0)
            .collect();
        if points.is_empty() {
            continue;
        }
        if curve.smooth {
            chart
                .draw_series(LineSeries::new(points.clone(), colour.mix(0.25)))
                .map_err(|e| anyhow::anyhow!("{e}"))?;
            chart
                .draw_series(LineSeries::new(smoothed(&points), colour.stroke_width(2)))
                .map_err(|e| anyhow::anyhow!("{e}"))?
                .label(format!("{} (smoothed)", curve.name))
                .legend(move |(x, y)| {
                    PathElement::new([(x, y), (x + 20, y)], colour.stroke_width(2))
                });
        } else {
            chart
                .draw_series(LineSeries::new(points.clone(), colour.stroke_width(2)))
                .map_err(|e| anyhow::anyhow!("{e}"))?
                .label(curve.name)
                .legend(move |(x, y)| {
                    PathElement::new([(x, y), (x + 20, y)], colour.stroke_width(2))
                });
            chart
                .draw_series(points.iter().map(|&p| Circle::new(p, 4, colour.filled())))
                .map_err(|e| anyhow::anyhow!("{e}"))?;
        }
    }
    chart
        .configure_series_labels()
        .label_font((FONT, 15))
        .background_style(WHITE.mix(0.9))
        .border_style(BLACK.mix(0.3))
        .draw()
        .map_err(|e| anyhow::anyhow!("{e}"))?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_loss_curve_is_a_png_with_ink() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("loss.png");
        let train: Vec<(f64, f64)> = (1..=200)
            .map(|s| (s as f64, 3.0 * (-(s as f64) / 60.0).exp() + 0.2))
            .collect();
        let val = vec![(100.0, 0.6), (200.0, 0.4)];
        loss_curve(
            &path,
            "test",
            "loss",
            &[
                Curve {
                    name: "train",
                    points: train,
                    smooth: true,
                },
                Curve {
                    name: "validation",
                    points: val,
                    smooth: false,
                },
            ],
        )
        .unwrap();
        let image = image::open(&path).unwrap().to_rgb8();
        assert_eq!(image.dimensions(), (900, 540));
        let inked = image.pixels().filter(|p| p.0 != [255, 255, 255]).count();
        assert!(inked > 5_000, "only {inked} non-white pixels");
    }

    #[test]
    fn smoothing_keeps_the_first_point_and_the_trend() {
        let points: Vec<(f64, f64)> = (0..100).map(|i| (i as f64, 100.0 - i as f64)).collect();
        let s = smoothed(&points);
        assert_eq!(s[0], points[0]);
        assert!(s.windows(2).all(|w| w[1].1 <= w[0].1));
    }
}
