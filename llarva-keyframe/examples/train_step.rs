//! The keyframe U-Net's training step, timed: the shipped configuration
//! (`models/llarva-tiny/adapters/keyframe/height`), batch 16 of random frames, AdamW at
//! lr 2e-3, the median of `STEPS` steps after two untimed ones. The project's measure of issue
//! 40's convolutional path; `/work/shared/bench/torch_keyframe_train.py` is its PyTorch peer.
//!
//! `cargo run --release -p llarva-keyframe --example train_step [steps] [reference|layers]`:
//! the second argument times the plain-op layers or the per-layer fused ops instead of the
//! whole-trunk op.
use std::path::Path;
use std::sync::Arc;
use std::time::Instant;

use candle_core::Device;
use image::RgbImage;
use llarva_keyframe::layers::ConvKernels;
use llarva_keyframe::{EpisodeFrame, KeyframeConfig, KeyframeExample, KeyframeNet, KeyframeTarget};
use llarva_nn::Trainable;

/// A small deterministic generator, so that runs time the same data.
struct Lcg(u64);

impl Lcg {
    fn next(&mut self) -> f32 {
        self.0 = self
            .0
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        (self.0 >> 40) as f32 / (1u64 << 24) as f32
    }
}

fn frame(c: &KeyframeConfig, r: &mut Lcg) -> EpisodeFrame {
    let n = c.image_size as u32;
    let rgb = RgbImage::from_fn(n, n, |_, _| {
        image::Rgb([
            (r.next() * 255.0) as u8,
            (r.next() * 255.0) as u8,
            (r.next() * 255.0) as u8,
        ])
    });
    let depth = (0..n * n).map(|_| 0.8 + r.next()).collect();
    EpisodeFrame {
        rgb: Arc::new(rgb),
        depth_m: Some(Arc::new(depth)),
    }
}

fn examples(c: &KeyframeConfig, n: usize) -> Vec<KeyframeExample> {
    let mut r = Lcg(7);
    let map = c.map_size;
    (0..n)
        .map(|i| {
            let now = frame(c, &mut r);
            let first = frame(c, &mut r);
            let mut rays: Vec<f32> = (0..map * map).map(|_| 1.0 + 0.5 * r.next()).collect();
            rays.extend((0..map * map).map(|_| -0.8 - 0.2 * r.next()));
            KeyframeExample {
                rgb: now.rgb,
                depth_m: now.depth_m,
                description: "push the red button, then the blue one".into(),
                keyframe: i % c.keyframes,
                first: Some(first),
                ray_depths_m: Some(Arc::new(rays)),
                target: KeyframeTarget {
                    pixel: [
                        f64::from(r.next()) * c.image_size as f64,
                        f64::from(r.next()) * c.image_size as f64,
                    ],
                    depth_m: 0.8 + f64::from(r.next()) * 0.6,
                    yaw: f64::from(r.next()) - 0.5,
                    hold: i % 3 == 0,
                    gripper_open: i % 2 == 0,
                },
            }
        })
        .collect()
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let mut args = std::env::args().skip(1);
    let steps: usize = args.next().map(|s| s.parse()).transpose()?.unwrap_or(10);
    let kernels = match args.next().as_deref() {
        Some("reference") => ConvKernels::Reference,
        Some("layers") => ConvKernels::Layers,
        _ => ConvKernels::Fused,
    };
    let dir = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../models/llarva-tiny/adapters/keyframe/height/keyframe_config.json");
    let config: KeyframeConfig = serde_json::from_str(&std::fs::read_to_string(dir)?)?;
    let dev = Device::Cpu;
    let net = KeyframeNet::new(config.clone(), 0, &dev)?;
    net.set_kernels(kernels);
    let batch = examples(&config, 16);
    let mut trainer = llarva_nn::Trainer::new(
        &net,
        llarva_nn::TrainConfig {
            schedule: llarva_nn::LrSchedule {
                peak: 2e-3,
                warmup_steps: 0,
                total_steps: 1_000_000,
                min_ratio: 1.0,
            },
            weight_decay: 1e-4,
            max_grad_norm: None,
            batch_size: 16,
            augment: None,
            ..llarva_nn::TrainConfig::default()
        },
    )?;
    for _ in 0..2 {
        trainer.step(&net, &batch)?;
    }
    let mut times = Vec::with_capacity(steps);
    let mut loss = 0.0;
    for _ in 0..steps {
        let t = Instant::now();
        loss = trainer.step(&net, &batch)?.loss;
        times.push(t.elapsed().as_secs_f64());
    }
    times.sort_by(f64::total_cmp);
    // Where a step goes: the loss's forward pass and its backward pass, timed apart (the
    // rest of a step is the optimizer's update).
    let (mut fwd, mut bwd) = (Vec::new(), Vec::new());
    net.set_training(0, true);
    for _ in 0..steps.min(5) {
        let t = Instant::now();
        let loss = net.loss(&batch)?;
        fwd.push(t.elapsed().as_secs_f64());
        let t = Instant::now();
        let grads = loss.backward()?;
        bwd.push(t.elapsed().as_secs_f64());
        drop(grads);
    }
    net.set_training(0, false);
    fwd.sort_by(f64::total_cmp);
    bwd.sort_by(f64::total_cmp);
    println!(
        "forward (loss) median {:.1} ms, backward {:.1} ms",
        fwd[fwd.len() / 2] * 1e3,
        bwd[bwd.len() / 2] * 1e3
    );
    let median = times[times.len() / 2];
    println!(
        "{kernels:?} kernels, {} parameters, {} threads: {steps} steps of 16, median {:.1} ms \
         (min {:.1}, max {:.1}), {:.1} samples/s, loss {loss:.4}",
        net.parameter_count(),
        candle_core::utils::get_num_threads(),
        median * 1e3,
        times[0] * 1e3,
        times[times.len() - 1] * 1e3,
        16.0 / median
    );
    Ok(())
}
