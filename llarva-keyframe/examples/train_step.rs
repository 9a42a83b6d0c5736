//! The keyframe U-Net's training step, timed ([`llarva_keyframe::bench`]): the shipped
//! configuration (`models/llarva-tiny/adapters/keyframe/height`), batch 16 of random frames,
//! AdamW at lr 2e-3, the median of `STEPS` steps after two untimed ones, then the loss's
//! forward and backward passes timed apart. The project's measure of issue 40's convolutional
//! path; `llarva bench --train` reports the same step beside its PyTorch peer
//! (`../shared/bench/torch_keyframe_train.py`).
//!
//! `cargo run --release -p llarva-keyframe --example train_step [steps] [reference|layers]`:
//! the second argument times the plain-op layers or the per-layer fused ops instead of the
//! whole-trunk op.
use std::path::Path;

use llarva_keyframe::bench::{time_forward_backward, time_training_steps, StepBench};
use llarva_keyframe::layers::ConvKernels;
use llarva_keyframe::KeyframeConfig;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let mut args = std::env::args().skip(1);
    let steps: usize = args.next().map(|s| s.parse()).transpose()?.unwrap_or(10);
    let kernels = match args.next().as_deref() {
        Some("reference") => ConvKernels::Reference,
        Some("layers") => ConvKernels::Layers,
        _ => ConvKernels::Fused,
    };
    let file = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../models/llarva-tiny/adapters/keyframe/height/keyframe_config.json");
    let config: KeyframeConfig = serde_json::from_str(&std::fs::read_to_string(file)?)?;
    let bench = StepBench {
        kernels,
        ..StepBench::new(config, steps.max(1))
    };
    let times = time_training_steps(&bench)?;
    let (fwd, bwd) = time_forward_backward(&bench, steps.clamp(1, 5))?;
    println!("forward (loss) median {fwd:.1} ms, backward {bwd:.1} ms");
    let (min, max) = times
        .step_ms
        .iter()
        .fold((f64::INFINITY, 0f64), |(lo, hi), &t| (lo.min(t), hi.max(t)));
    println!(
        "{kernels:?} kernels, {} parameters, {} threads: {} steps of {}, median {:.1} ms \
         (min {min:.1}, max {max:.1}), {:.1} samples/s, {:.2} GFLOP a step, loss {:.4}",
        times.parameters,
        candle_core::utils::get_num_threads(),
        times.step_ms.len(),
        times.batch,
        times.median_ms(),
        times.samples_per_s(),
        times.flops_per_step / 1e9,
        times.loss
    );
    Ok(())
}
