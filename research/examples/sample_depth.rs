//! Writes the depth image of `samples/open_drawer.png` (the first frame of the simulator's
//! `open_drawer` scene with seed 0, front camera, 128 x 128) as `samples/open_drawer_depth.png`:
//! 16-bit grey, millimetres, 0 where a ray hits nothing, as `llarva predict --depth` reads it.
//! It also checks that the colour frame it renders is the sample's.
//!
//! ```sh
//! cargo run -p llarva-research --example sample_depth
//! ```
#![allow(missing_docs)]

use std::path::Path;

use llarva_sim::{Env, EnvConfig, Task};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let samples = Path::new(env!("CARGO_MANIFEST_DIR")).join("../samples");
    let mut env = Env::new(EnvConfig::default())?;
    let obs = env.reset(Task::OpenDrawer, 0)?;
    let frame = obs.frame.ok_or("no frame rendered")?;
    let sample = image::open(samples.join("open_drawer.png"))?.into_rgb8();
    if sample != frame.rgb {
        return Err("the rendered frame is not samples/open_drawer.png any more".into());
    }
    let mm: Vec<u16> = frame
        .depth_m
        .iter()
        .map(|d| {
            if d.is_finite() {
                (d * 1000.0).round().clamp(1.0, 65535.0) as u16
            } else {
                0
            }
        })
        .collect();
    let depth =
        image::ImageBuffer::<image::Luma<u16>, _>::from_raw(frame.width(), frame.height(), mm)
            .ok_or("depth size")?;
    let out = samples.join("open_drawer_depth.png");
    depth.save(&out)?;
    println!("wrote {}", out.display());
    Ok(())
}
