//! Render speed on the frames an episode shows, and a digest of those frames.
//!
//! The scripted expert plays `SCENES` scenes of every task in keyframe control (Franka); at
//! each keyframe the scene is rendered at 128 x 128 with and without shadows, and each render
//! is timed. The digest (FNV-1a over every frame's colour, depth and segmentation) must not
//! change when the renderer is made faster: print it before and after.
//!
//! `cargo run --release -p llarva-sim --example render_speed -- [SCENES] [REPEAT]`: REPEAT
//! renders of each frame (default 1; more to profile the renderer rather than the physics).
#![allow(clippy::unwrap_used)]

use std::time::Instant;

use llarva_sim::{render, ControlMode, Env, EnvConfig, ExpertPolicy, Policy, RenderSettings, Task};

fn fnv(hash: &mut u64, bytes: &[u8]) {
    for b in bytes {
        *hash ^= u64::from(*b);
        *hash = hash.wrapping_mul(0x0100_0000_01b3);
    }
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let scenes: u64 = std::env::args().nth(1).map_or(Ok(2), |a| a.parse())?;
    let repeat: usize = std::env::args().nth(2).map_or(Ok(1), |a| a.parse())?;
    let mut env = Env::new(EnvConfig {
        control: ControlMode::EndEffectorKeyframe,
        render_images: false,
        ..EnvConfig::default()
    })?;
    let camera = *env.camera();
    let mut digest = 0xcbf2_9ce4_8422_2325u64;
    let mut times = [Vec::new(), Vec::new()];
    for task in Task::ALL {
        for seed in 0..scenes {
            let mut obs = env.reset(task, seed)?;
            let mut expert = ExpertPolicy::new();
            expert.reset(&env)?;
            'episode: loop {
                for (k, shadows) in [true, false].into_iter().enumerate() {
                    let world = env.world().ok_or("no world")?;
                    let settings = RenderSettings {
                        shadows,
                        ..RenderSettings::default()
                    };
                    let mut frame = None;
                    for _ in 0..repeat.max(1) {
                        let started = Instant::now();
                        frame = Some(render(world, &camera, &settings));
                        times[k].push(started.elapsed().as_secs_f64());
                    }
                    let frame = frame.ok_or("no frame")?;
                    fnv(&mut digest, frame.rgb.as_raw());
                    for d in &frame.depth_m {
                        fnv(&mut digest, &d.to_le_bytes());
                    }
                    for s in &frame.segmentation {
                        fnv(&mut digest, &s.to_le_bytes());
                    }
                }
                for action in expert.act(&obs)? {
                    let out = env.step(&action)?;
                    obs = out.observation;
                    if out.done {
                        break 'episode;
                    }
                }
            }
        }
    }
    for (k, name) in ["shadows", "no shadows"].iter().enumerate() {
        let t = &mut times[k];
        t.sort_by(f64::total_cmp);
        let median = t[t.len() / 2];
        println!(
            "render 128 x 128, {name}: {} frames, median {:.3} ms ({:.0} frames/s)",
            t.len(),
            1e3 * median,
            1.0 / median
        );
    }
    println!("digest {digest:016x}");
    Ok(())
}
