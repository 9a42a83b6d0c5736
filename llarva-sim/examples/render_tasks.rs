//! Renders every task's first frame at the model's 128 x 128 with the expert's ground-truth
//! trace drawn over it (upscaled 2x), into `DIR/sim_<task>.png`, plus `DIR/sim_views.png`: a
//! colour, depth and segmentation strip of one scene.
//!
//! `cargo run --release -p llarva-sim --example render_tasks -- docs`
#![allow(clippy::unwrap_used)]

use image::{imageops, RgbImage};
use llarva_sim::{record_episode, Env, EnvConfig, ExpertPolicy, RobotKind, Task};
use llarva_trace::draw::{overlay, OverlayStyle};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let dir = std::env::args()
        .nth(1)
        .unwrap_or_else(|| String::from("docs"));
    let robot: RobotKind = std::env::args()
        .nth(2)
        .map_or(Ok(RobotKind::Franka), |a| a.parse())?;
    let mut env = Env::new(EnvConfig {
        robot,
        ..EnvConfig::default()
    })?;
    for task in Task::ALL {
        let (episode, outcome) = record_episode(&mut env, &mut ExpertPolicy::new(), task, 0)?;
        let trace = episode.trace()?;
        let image = overlay(
            &episode.frames[0],
            Some(&trace),
            None,
            &OverlayStyle::scaled(2),
        )?;
        let path = format!("{dir}/sim_{}.png", task.name());
        image.save(&path)?;
        println!(
            "{path}: \"{}\", success {}, {} steps",
            episode.descriptions[0], outcome.success, outcome.steps
        );
    }
    // Colour, depth and segmentation of one mid-episode scene, side by side.
    let (episode, _) = record_episode(&mut env, &mut ExpertPolicy::new(), Task::StackBlocks, 3)?;
    let _ = episode;
    let obs = env.reset(Task::StackBlocks, 3)?;
    let frame = obs.frame.ok_or("no frame")?;
    let depth = image::DynamicImage::ImageLuma8(frame.depth_image(1.0, 2.5)).to_rgb8();
    let mut strip = RgbImage::new(3 * 128, 128);
    imageops::replace(&mut strip, &frame.rgb, 0, 0);
    imageops::replace(&mut strip, &depth, 128, 0);
    imageops::replace(&mut strip, &frame.segmentation_image(), 256, 0);
    let strip = imageops::resize(&strip, 3 * 256, 256, imageops::FilterType::Nearest);
    strip.save(format!("{dir}/sim_views.png"))?;
    Ok(())
}
