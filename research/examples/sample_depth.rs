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
    let out = samples.join("open_drawer_depth.png");
    llarva_sim::write_depth_png(&out, frame.width(), frame.height(), &frame.depth_m)?;
    println!("wrote {}", out.display());
    Ok(())
}
