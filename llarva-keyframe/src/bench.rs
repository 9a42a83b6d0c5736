//! The keyframe network's training step, timed: what `llarva bench --train` reports for the
//! U-Net and what `cargo run --release -p llarva-keyframe --example train_step` prints.
//!
//! A step here is what a step of `llarva train-keyframes` is once its batch is drawn: the
//! inputs and Gaussian targets built from the examples' frames, the loss's forward and
//! backward passes, the gradient norm and the AdamW update ([`llarva_nn::Trainer::step`],
//! lr 2e-3, weight decay 1e-4, no clipping, as the shipped recipe trains). The frames are
//! random ([`synthetic_examples`]): the time of a step does not depend on what they show.
//!
//! FLOPs are counted from the shapes ([`training_flops`]): `2 x rows x in x out` per linear
//! map for the forward pass (a 3 x 3 convolution is one of `9 x in` inputs at each output
//! cell), twice that for the backward pass (the gradients of the input and of the weight), and
//! no input gradient for the layers that read the data (the patch embedding and the
//! conditioning MLP's first layer). On the shipped configuration at batch 16 this gives the
//! 10.75 GFLOP that PyTorch's FLOP counter reports for the same network. BatchNorm, FiLM,
//! upsampling and the loss's elementwise work are not counted, so a share of the matmul peak
//! is a lower bound of the arithmetic units' use.
use std::sync::Arc;
use std::time::Instant;

use candle_core::Device;
use image::RgbImage;
use llarva_nn::{LrSchedule, Result, TrainConfig, Trainable, Trainer};

use crate::layers::ConvKernels;
use crate::{EpisodeFrame, KeyframeConfig, KeyframeExample, KeyframeNet, KeyframeTarget};
use crate::{COND_HIDDEN, FILMED};

/// What to time: a network of `config` with weights from `seed`, trained on `batch` random
/// examples for `warmup` untimed steps, then `steps` timed ones.
#[derive(Debug, Clone, PartialEq)]
pub struct StepBench {
    /// The network's shape.
    pub config: KeyframeConfig,
    /// Examples per step (the shipped recipe's is 16).
    pub batch: usize,
    /// Untimed steps first.
    pub warmup: usize,
    /// Timed steps.
    pub steps: usize,
    /// Which implementation of the layers runs.
    pub kernels: ConvKernels,
    /// Seed of the weights and the examples.
    pub seed: u64,
}

impl StepBench {
    /// The shipped recipe's step on `config`: batch 16, two untimed steps, `steps` timed ones,
    /// the fused kernels.
    pub fn new(config: KeyframeConfig, steps: usize) -> StepBench {
        StepBench {
            config,
            batch: 16,
            warmup: 2,
            steps,
            kernels: ConvKernels::Fused,
            seed: 0,
        }
    }
}

/// The step times of one [`StepBench`].
#[derive(Debug, Clone, PartialEq)]
pub struct StepTimes {
    /// Trainable parameters of the network.
    pub parameters: usize,
    /// Examples per step.
    pub batch: usize,
    /// Each timed step, in ms, in the order they ran.
    pub step_ms: Vec<f64>,
    /// The loss of the last step.
    pub loss: f32,
    /// [`training_flops`] of one step.
    pub flops_per_step: f64,
}

impl StepTimes {
    /// The median step, in ms (NaN with no step timed).
    pub fn median_ms(&self) -> f64 {
        median(&self.step_ms)
    }

    /// Examples per second at the median step.
    pub fn samples_per_s(&self) -> f64 {
        self.batch as f64 / (self.median_ms() * 1e-3)
    }
}

/// The median of `values` (NaN for none): the middle one, or the mean of the two middle ones.
pub fn median(values: &[f64]) -> f64 {
    let mut v = values.to_vec();
    v.sort_by(f64::total_cmp);
    match v.len() {
        0 => f64::NAN,
        n if n % 2 == 1 => v[n / 2],
        n => 0.5 * (v[n / 2 - 1] + v[n / 2]),
    }
}

/// The network, its trainer as the shipped recipe sets it up, and the batch of `bench`.
///
/// # Errors
/// A configuration that does not validate.
fn setup(bench: &StepBench) -> Result<(KeyframeNet, Trainer, Vec<KeyframeExample>)> {
    let net = KeyframeNet::new(bench.config.clone(), bench.seed, &Device::Cpu)?;
    net.set_kernels(bench.kernels);
    let batch = synthetic_examples(&bench.config, bench.batch, bench.seed);
    let trainer = Trainer::new(
        &net,
        TrainConfig {
            schedule: LrSchedule {
                peak: 2e-3,
                warmup_steps: 0,
                total_steps: 1_000_000,
                min_ratio: 1.0,
            },
            weight_decay: 1e-4,
            max_grad_norm: None,
            batch_size: bench.batch.max(1),
            augment: None,
            ..TrainConfig::default()
        },
    )?;
    Ok((net, trainer, batch))
}

/// Times the training steps of `bench`.
///
/// # Errors
/// [`llarva_nn::NnError::Config`] for a configuration that does not validate or a batch of
/// 0; tensor errors.
pub fn time_training_steps(bench: &StepBench) -> Result<StepTimes> {
    if bench.batch == 0 {
        return Err(llarva_nn::NnError::Config(
            "the keyframe bench needs a batch of at least one example".into(),
        ));
    }
    let (net, mut trainer, batch) = setup(bench)?;
    for _ in 0..bench.warmup {
        trainer.step(&net, &batch)?;
    }
    let mut step_ms = Vec::with_capacity(bench.steps);
    let mut loss = f32::NAN;
    for _ in 0..bench.steps {
        let t = Instant::now();
        loss = trainer.step(&net, &batch)?.loss;
        step_ms.push(t.elapsed().as_secs_f64() * 1e3);
    }
    Ok(StepTimes {
        parameters: net.parameter_count(),
        batch: bench.batch,
        step_ms,
        loss,
        flops_per_step: training_flops(&bench.config, bench.batch),
    })
}

/// Where a step of `bench` goes: the median time of the loss's forward pass (inputs and
/// targets built from the frames included) and of its backward pass, over `passes` passes
/// each, in ms (the rest of a step is the optimizer's update).
///
/// # Errors
/// As [`time_training_steps`].
pub fn time_forward_backward(bench: &StepBench, passes: usize) -> Result<(f64, f64)> {
    let (net, _, batch) = setup(bench)?;
    let (mut fwd, mut bwd) = (Vec::new(), Vec::new());
    net.set_training(0, true);
    let result = (|| -> Result<()> {
        for _ in 0..passes {
            let t = Instant::now();
            let loss = net.loss(&batch)?;
            fwd.push(t.elapsed().as_secs_f64() * 1e3);
            let t = Instant::now();
            let grads = loss.backward()?;
            bwd.push(t.elapsed().as_secs_f64() * 1e3);
            drop(grads);
        }
        Ok(())
    })();
    net.set_training(0, false);
    result?;
    Ok((median(&fwd), median(&bwd)))
}

/// FLOPs of one training step of a network of `config` on `batch` examples, counted from the
/// shapes as the module documentation says.
///
/// ```
/// use llarva_keyframe::bench::training_flops;
/// let config: llarva_keyframe::KeyframeConfig = serde_json::from_str(&std::fs::read_to_string(
///     concat!(env!("CARGO_MANIFEST_DIR"), "/../models/llarva-tiny/adapters/keyframe/height/keyframe_config.json"),
/// )?)?;
/// // PyTorch's FLOP counter gives 10.75 GFLOP for the same network at batch 16.
/// assert!((training_flops(&config, 16) / 1e9 - 10.75).abs() < 0.01);
/// # Ok::<(), Box<dyn std::error::Error>>(())
/// ```
pub fn training_flops(config: &KeyframeConfig, batch: usize) -> f64 {
    let g = config.grid();
    let w = config.width;
    let half = g.div_ceil(2);
    let quarter = half.div_ceil(2);
    let sub = config.map_size / g.max(1);
    // Multiply-accumulates per example: (macs, whether the input's gradient is computed).
    let conv = 9 * w * w;
    let layers = [
        (
            g * g * config.patch * config.patch * config.channels() * w,
            false,
        ),
        (g * g * conv, true),                          // e2
        (half * half * conv, true),                    // d2, stride 2
        (quarter * quarter * conv, true),              // d3, stride 2
        (quarter * quarter * conv, true),              // d4
        (half * half * conv, true),                    // u16
        (g * g * conv, true),                          // u32
        (g * g * w * config.maps() * sub * sub, true), // head
        (config.condition_len() * COND_HIDDEN, false), // film1
        (COND_HIDDEN * 2 * FILMED * w, true),          // film2
        (COND_HIDDEN * 2, true),                       // cond_head
    ];
    let per_example: f64 = layers
        .iter()
        .map(|&(macs, input_grad)| macs as f64 * if input_grad { 6.0 } else { 4.0 })
        .sum();
    per_example * batch as f64
}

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

/// `n` training examples of random frames (colour and depth, and the episode's first frame
/// and the height reading's ray depths, which the network reads only where `config` asks),
/// with targets spread over the image, drawn from `seed`: a batch of the right shapes for
/// timing a step.
pub fn synthetic_examples(config: &KeyframeConfig, n: usize, seed: u64) -> Vec<KeyframeExample> {
    let mut r = Lcg(7 ^ seed);
    let map = config.map_size;
    let size = config.image_size as f64;
    (0..n)
        .map(|i| {
            let now = frame(config, &mut r);
            let first = frame(config, &mut r);
            let mut rays: Vec<f32> = (0..map * map).map(|_| 1.0 + 0.5 * r.next()).collect();
            rays.extend((0..map * map).map(|_| -0.8 - 0.2 * r.next()));
            KeyframeExample {
                rgb: now.rgb,
                depth_m: now.depth_m,
                description: "push the red button, then the blue one".into(),
                keyframe: i % config.keyframes.max(1),
                first: Some(first),
                ray_depths_m: Some(Arc::new(rays)),
                target: KeyframeTarget {
                    pixel: [f64::from(r.next()) * size, f64::from(r.next()) * size],
                    depth_m: 0.8 + f64::from(r.next()) * 0.6,
                    yaw: f64::from(r.next()) - 0.5,
                    hold: i % 3 == 0,
                    gripper_open: i % 2 == 0,
                },
            }
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A network a few times smaller than the shipped one in every direction.
    fn small() -> KeyframeConfig {
        let mut c = KeyframeConfig::new(
            vec!["push".into(), "button".into()],
            vec!["red".into(), "blue".into()],
            [
                ("red".to_string(), [230, 25, 25]),
                ("blue".into(), [20, 40, 235]),
            ]
            .into(),
        );
        c.image_size = 32;
        c.map_size = 16;
        c.width = 8;
        c.keyframes = 4;
        c.first_frame = true;
        c.height_reading = Some(crate::HeightReading::default());
        c
    }

    #[test]
    fn a_small_network_trains_timed_and_its_flops_follow_the_shapes() -> Result<()> {
        let bench = StepBench {
            batch: 3,
            warmup: 1,
            steps: 2,
            ..StepBench::new(small(), 2)
        };
        let times = time_training_steps(&bench)?;
        assert_eq!(times.step_ms.len(), 2);
        assert!(times.loss.is_finite());
        assert!(times.samples_per_s() > 0.0);
        let net = KeyframeNet::new(small(), 0, &Device::Cpu)?;
        assert_eq!(times.parameters, net.parameter_count());
        // FLOPs scale with the batch.
        assert_eq!(times.flops_per_step, 3.0 * training_flops(&small(), 1));
        let (fwd, bwd) = time_forward_backward(&bench, 1)?;
        assert!(fwd > 0.0 && bwd > 0.0);
        Ok(())
    }

    #[test]
    fn an_empty_batch_is_refused() {
        let bench = StepBench {
            batch: 0,
            ..StepBench::new(small(), 1)
        };
        assert!(time_training_steps(&bench).is_err());
    }

    #[test]
    fn the_median_of_odd_even_and_empty_lists() {
        assert_eq!(median(&[3.0, 1.0, 2.0]), 2.0);
        assert_eq!(median(&[4.0, 1.0, 2.0, 3.0]), 2.5);
        assert!(median(&[]).is_nan());
    }
}
