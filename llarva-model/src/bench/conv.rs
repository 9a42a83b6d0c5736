//! The training step of the LLARVA keyframe model that points (`llarva pretrain --config
//! llarva-tiny-conv`, with the fed-value loss of the real runs): the convolutional tower,
//! the projector, llarva-tiny's decoder, the pointing head that writes the trace's points and
//! the fed-value head, on a batch of reach_target keyframe examples built in memory (one
//! trace of two points, one 7-d action sitting at the second).
//!
//! FLOPs are counted from the shapes ([`conv_training_flops`]): `6 x rows x in x out` per
//! linear map (the forward product and the backward pass's two), a 3 x 3 convolution a map
//! of `9 x in` inputs at each output cell, and `4 x` for the tower's first convolution, whose
//! input (the image) takes no gradient, and for the fixed fed-value directions, which take no
//! weight gradient. The rows: every position of the decoder's layers, the supervised answer
//! positions (the points the pointing head writes are not) for `lm_head`, the image tokens
//! for the projector, the image tokens' keys and the pointing states' queries for the pointing
//! head. The attention products are not counted, as in the rest of the bench.
use candle_core::{Device, Tensor};
use llarva_nn::{Trainable, Trainer};
use llarva_prompt::{ControlPhrase, Instruction, Point, Response};
use serde::{Deserialize, Serialize};

use super::{median, time_ms, BenchConfig, TrainingFigure};
use crate::config::LlarvaConfig;
use crate::error::{ModelError, Result};
use crate::model::{Llarva, TrainExample};
use crate::stats::NormStats;
use crate::tokenizer::Tokenizer;
use llarva_kernels::Kernels;

/// The examples per step of the real runs (`llarva pretrain --batch-size 32`).
pub const CONV_BATCH: usize = 32;

/// The model the real runs train: [`LlarvaConfig::llarva_tiny_conv`] with the fed-value
/// loss at weight 30 (`/work/runs/p13/config.json` and `scripts/pointing_model.sh`).
pub fn llarva_tiny_conv_config() -> Result<LlarvaConfig> {
    let mut config = LlarvaConfig::llarva_tiny_conv(Tokenizer::grammar()?.vocab_size());
    config.fed_value_weight = 30.0;
    Ok(config)
}

/// Where the tokens of one training sequence lie: what a PyTorch peer needs to build the
/// same sequences (`scripts/bench/torch_llarva_conv_train.py` takes these as flags).
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct SequenceLayout {
    /// Prompt tokens, beginning of sequence and the one image token included.
    pub prompt_tokens: usize,
    /// Image tokens that replace the image token.
    pub image_tokens: usize,
    /// Answer tokens, end of sequence included.
    pub answer_tokens: usize,
    /// Positions of the sequence: `prompt_tokens - 1 + image_tokens + answer_tokens`.
    pub positions: usize,
    /// Each written point: its first answer token and how many tokens the pointing head
    /// writes (left out of the next-token loss).
    pub points: Vec<[usize; 2]>,
    /// Each action that sits at a point: its answer tokens (start, end) and the point.
    pub actions: Vec<[usize; 3]>,
    /// The answer tokens the next-token loss supervises (those not written by the head).
    pub supervised: usize,
    /// Of those, the three-digit tokens, whose targets are smoothed.
    pub smoothed: Vec<usize>,
    /// The values of each action.
    pub action_values: usize,
}

impl SequenceLayout {
    /// The layout of `example` for `model`.
    fn of(model: &Llarva, example: &TrainExample) -> SequenceLayout {
        let image_tokens = model.config().image_tokens();
        let written = |j: usize| {
            example
                .pointing
                .iter()
                .any(|p| (p.answer_token..p.answer_token + p.writes).contains(&j))
        };
        let surfaces = model.tokenizer().surfaces();
        let three_digits = |id: u32| {
            surfaces
                .get(id as usize)
                .is_some_and(|s| s.len() == 3 && s.bytes().all(|b| b.is_ascii_digit()))
        };
        let smoothed = (0..example.answer.len())
            .filter(|&j| !written(j) && three_digits(example.answer[j]))
            .collect();
        SequenceLayout {
            prompt_tokens: example.prompt.len(),
            image_tokens,
            answer_tokens: example.answer.len(),
            positions: example.prompt.len() - 1 + image_tokens + example.answer.len(),
            points: example
                .pointing
                .iter()
                .map(|p| [p.answer_token, p.writes])
                .collect(),
            actions: example
                .fed_actions
                .iter()
                .map(|a| [a.tokens.start, a.tokens.end, a.point])
                .collect(),
            supervised: (0..example.answer.len()).filter(|&j| !written(j)).count(),
            smoothed,
            action_values: example.fed_actions.first().map_or(0, |a| a.values.len()),
        }
    }
}

/// FLOPs of one training step, split by part (see the module documentation).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ConvFlops {
    /// The convolutional tower and the projector.
    pub tower: f64,
    /// The decoder's layers and its `lm_head`.
    pub decoder: f64,
    /// The pointing head and the fed-value head.
    pub pointer: f64,
}

impl ConvFlops {
    /// The whole step.
    pub fn total(&self) -> f64 {
        self.tower + self.decoder + self.pointer
    }
}

/// The training figure of the LLARVA keyframe model.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ConvTrainingFigure {
    /// The step: median time, samples/s, FLOPs and share of the matmul peak (`positions` is
    /// the longest sequence's).
    pub figure: TrainingFigure,
    /// Trainable parameters.
    pub parameters: usize,
    /// The first example's layout (every example of the batch has the same lengths).
    pub layout: SequenceLayout,
    /// The step's FLOPs by part.
    pub flops: ConvFlops,
    /// The tower and projector alone, forward and backward on the batch, median ms: what
    /// they cost of a step.
    pub tower_ms: f64,
    /// `tower_ms` over the step's median time.
    pub tower_share: f64,
    /// The tower, projector and pointer's share of the step's FLOPs.
    pub tower_pointer_flop_share: f64,
}

/// Uniform draws from a seeded generator, so that runs time the same data.
struct Draw(llarva_nn::SplitMix64);

impl Draw {
    fn unit(&mut self) -> f64 {
        (self.0.next_u64() >> 11) as f64 / (1u64 << 53) as f64
    }

    fn between(&mut self, lo: f64, hi: f64) -> f64 {
        lo + (hi - lo) * self.unit()
    }
}

/// The colours reach_target names.
const COLOURS: [&str; 8] = [
    "red", "cyan", "lime", "blue", "yellow", "magenta", "orange", "purple",
];

/// `n` reach_target keyframe records as `llarva demos --control keyframe` writes them (the
/// first keyframe: the history four zero states and the ready pose, a trace from the
/// gripper's pixel to the target's, one 7-d pose action), drawn from `seed`.
fn reach_target_records(n: usize, seed: u64, image_size: usize) -> Vec<(Instruction, Response)> {
    let mut r = Draw(llarva_nn::SplitMix64::new(seed ^ 0x7eac4));
    let side = image_size as f64;
    (0..n)
        .map(|i| {
            let mut history = vec![vec![0.0; 7]; 4];
            history.push(vec![0.3069, 0.0, 1.2369, 0.0, -0.0, -0.0, 1.0]);
            let instruction = Instruction {
                robot: "Franka".into(),
                control: ControlPhrase::EndEffectorKeyframe,
                task: format!("reach the {} target", COLOURS[i % COLOURS.len()]),
                history,
                horizon: Some(1),
                ask_trace: true,
            };
            let pixel = |r: &mut Draw| (r.between(0.1, 0.9) * side) as i32;
            let trace = vec![
                Point {
                    x: (0.49 * side) as i32,
                    y: (0.11 * side) as i32,
                },
                Point {
                    x: pixel(&mut r),
                    y: pixel(&mut r),
                },
            ];
            let action = vec![
                r.between(0.1, 0.6),
                r.between(-0.35, 0.35),
                r.between(0.8, 1.3),
                0.0,
                0.0,
                0.0,
                1.0,
            ];
            let response = Response {
                trace: Some(trace),
                actions: vec![action],
            };
            (instruction, response)
        })
        .collect()
}

/// A batch of `n` reach_target keyframe examples for `model`, with random images, after
/// setting the model's normalisation statistics from at least [`STATS_RECORDS`] such records
/// (as a fresh `llarva pretrain` run sets them from its records: the varying values of the
/// action, its position, are then three-digit tokens, the constant ones shorter).
///
/// # Errors
/// [`ModelError::Data`] when the model does not point at its trace (the examples then have
/// no pointing targets), or a tokenizer error.
pub fn reach_target_batch(model: &mut Llarva, n: usize, seed: u64) -> Result<Vec<TrainExample>> {
    let size = model.config().vision_config.image_size;
    let mut records = reach_target_records(n.max(STATS_RECORDS), seed, size);
    let stats = NormStats::from_samples_scaled(
        records.iter().map(|(i, r)| (i, r)),
        model.config().action_scale,
    );
    model.set_stats(Some(stats));
    records.truncate(n);
    let mut rng = Draw(llarva_nn::SplitMix64::new(seed));
    let mut out = Vec::with_capacity(n);
    for (instruction, response) in &records {
        let image = image::RgbImage::from_fn(size as u32, size as u32, |_, _| {
            let mut c = || (rng.unit() * 255.0) as u8;
            image::Rgb([c(), c(), c()])
        });
        let example = model.example_from_image(image, instruction, response)?;
        if example.pointing.is_empty() {
            return Err(ModelError::Data(
                "the model does not point at its trace (pointing_writes is off)".into(),
            ));
        }
        out.push(example);
    }
    Ok(out)
}

/// The fewest records the batch's normalisation statistics come from.
pub const STATS_RECORDS: usize = 64;

/// FLOPs of one training step of `config` on `batch`, by part (see the module
/// documentation).
pub fn conv_training_flops(config: &LlarvaConfig, batch: &[TrainExample]) -> ConvFlops {
    let t = &config.text_config;
    let (d, hd) = (t.hidden_size, t.head_dim());
    let per_position = d * t.num_attention_heads * hd * 2
        + 2 * d * t.kv_heads() * hd
        + 3 * d * t.intermediate_size;
    let patches = config.image_tokens();
    // The tower's multiply-accumulates per image; the first convolution's apart.
    let (mut first, mut rest) = (0usize, 0usize);
    if let Some(tower) = &config.conv_tower {
        let mut size = config.vision_config.image_size;
        let mut c_in = if tower.coordinates { 5 } else { 3 };
        for &c_out in &tower.channels {
            size = size.div_ceil(2);
            let cells = size * size;
            if first == 0 {
                first = cells * 9 * c_in * c_out;
            } else {
                rest += cells * 9 * c_in * c_out;
            }
            rest += cells * 9 * c_out * c_out;
            c_in = c_out;
        }
    }
    let projector = patches * (config.vision_width() * d + d * d);
    let width = crate::model::POINTING_WIDTH;
    let mut flops = ConvFlops {
        tower: 0.0,
        decoder: 0.0,
        pointer: 0.0,
    };
    for e in batch {
        let positions = e.prompt.len() - 1 + patches + e.answer.len();
        let written: usize = e.pointing.iter().map(|p| p.writes).sum();
        let supervised = e.answer.len().saturating_sub(written);
        flops.tower += 4.0 * first as f64 + 6.0 * (rest + projector) as f64;
        flops.decoder += 6.0
            * (positions * per_position * t.num_hidden_layers + supervised * d * t.vocab_size)
                as f64;
        let points = e.pointing.len();
        flops.pointer +=
            6.0 * (points * (d * width + patches * d * width + patches * width)) as f64;
        if config.fed_value_weight > 0.0 {
            flops.pointer += 4.0 * (e.fed_actions.len() * config.default_action_dim * d) as f64;
        }
    }
    flops
}

/// Training throughput of `model_config` (a convolutional tower that points: by default
/// [`llarva_tiny_conv_config`]) at `batch` reach_target examples per step, against a matmul
/// peak of `peak` GFLOP/s: full optimizer steps (AdamW, no gradient clipping, as the real
/// runs train), the median over `config`'s iterations after one warm-up step, and the tower
/// and projector's forward and backward timed alone.
///
/// # Errors
/// [`ModelError::Config`] for a config without a convolutional tower or pointing head, or a
/// batch of 0; tensor errors.
pub fn conv_training(
    config: &BenchConfig,
    model_config: &LlarvaConfig,
    batch: usize,
    peak: f64,
) -> Result<ConvTrainingFigure> {
    if model_config.conv_tower.is_none() || !model_config.pointing_writes {
        return Err(ModelError::Config(
            "the pointing model's bench needs a conv_tower and pointing_writes".into(),
        ));
    }
    if batch == 0 {
        return Err(ModelError::Config(
            "the pointing model's bench needs a batch of at least one example".into(),
        ));
    }
    let mut model = Llarva::random(
        model_config.clone(),
        Tokenizer::grammar()?,
        config.seed,
        true,
        &Device::Cpu,
    )?;
    model.set_kernels(Kernels::Layer);
    let examples = reach_target_batch(&mut model, batch, config.seed)?;
    let parameters = trainable_parameters(&model);
    let mut train_config = super::training::train_config(batch);
    train_config.max_grad_norm = None;
    let mut trainer = Trainer::new(&model, train_config)?;
    trainer.step(&model, &examples)?;
    let times = time_ms(config.iterations(8), || {
        trainer
            .step(&model, &examples)
            .map(|_| ())
            .map_err(ModelError::from)
    })?;
    let tower_ms = tower_time(&model, &examples, config.iterations(5))?;
    let flops = conv_training_flops(model.config(), &examples);
    let steps = times.len();
    let step_ms = median(&mut times.clone());
    let layout = SequenceLayout::of(&model, &examples[0]);
    let positions = examples
        .iter()
        .map(|e| e.prompt.len() - 1 + layout.image_tokens + e.answer.len())
        .max()
        .unwrap_or(0);
    Ok(ConvTrainingFigure {
        figure: TrainingFigure {
            kernels: Kernels::Layer,
            positions,
            batch,
            supervised: layout.supervised,
            steps,
            step_ms,
            samples_per_s: batch as f64 / (step_ms * 1e-3),
            flops_per_step: flops.total(),
            share_of_peak: flops.total() / (step_ms * 1e-3) / (peak * 1e9),
        },
        parameters,
        layout,
        flops,
        tower_ms,
        tower_share: tower_ms / step_ms,
        tower_pointer_flop_share: (flops.tower + flops.pointer) / flops.total(),
    })
}

/// The numbers the optimizer updates (the BatchNorms' running statistics are not).
fn trainable_parameters(model: &Llarva) -> usize {
    model
        .named_trainable_vars()
        .iter()
        .map(|(_, v)| v.elem_count())
        .sum()
}

/// The median time of the tower and projector's forward and backward passes on the images of
/// `batch` (in training mode, as a step runs them), over `passes` passes after one untimed.
fn tower_time(model: &Llarva, batch: &[TrainExample], passes: usize) -> Result<f64> {
    let images: Vec<&Tensor> = batch.iter().map(|e| &e.image).collect();
    let images = Tensor::stack(&images, 0)?;
    model.set_training(0, true);
    let pass = || -> Result<()> {
        let features = model.image_features(&images)?;
        let grads = features.sqr()?.mean_all()?.backward()?;
        drop(grads);
        Ok(())
    };
    let result = pass().and_then(|()| time_ms(passes, pass));
    model.set_training(0, false);
    Ok(median(&mut result?))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// llarva-micro's decoder on a two-stage tower over 32 x 32 images: 8 x 8 image tokens.
    fn micro_conv() -> Result<LlarvaConfig> {
        let mut c = llarva_tiny_conv_config()?;
        let micro = LlarvaConfig::llarva_micro(c.text_config.vocab_size);
        c.text_config = micro.text_config;
        c.vision_config.image_size = 32;
        c.conv_tower = Some(crate::ConvTowerConfig {
            channels: vec![4, 8],
            coordinates: true,
        });
        Ok(c)
    }

    #[test]
    fn the_pointing_model_trains_timed_on_a_small_batch() -> Result<()> {
        let config = BenchConfig {
            quick: true,
            ..BenchConfig::default()
        };
        let figure = conv_training(&config, &micro_conv()?, 2, 100.0)?;
        assert_eq!(figure.figure.batch, 2);
        assert_eq!(figure.figure.steps, 2);
        assert!(figure.figure.samples_per_s > 0.0 && figure.tower_ms > 0.0);
        let layout = &figure.layout;
        assert_eq!(layout.image_tokens, 64);
        // Two written points, one action at the second, its seven values smoothed.
        assert_eq!(layout.points.len(), 2);
        assert_eq!(layout.actions.len(), 1);
        assert_eq!(layout.actions[0][2], 1);
        assert_eq!(layout.action_values, 7);
        assert!(!layout.smoothed.is_empty() && layout.smoothed.len() <= 3);
        let written: usize = layout.points.iter().map(|p| p[1]).sum();
        assert_eq!(layout.supervised + written, layout.answer_tokens);
        assert!((figure.flops.total() - figure.figure.flops_per_step).abs() < 1.0);
        assert!(figure.tower_pointer_flop_share > 0.0 && figure.tower_pointer_flop_share < 1.0);
        Ok(())
    }

    #[test]
    fn the_real_runs_model_has_their_parameter_count_and_flops_by_part() -> Result<()> {
        let mut model = Llarva::random(
            llarva_tiny_conv_config()?,
            Tokenizer::grammar()?,
            0,
            true,
            &Device::Cpu,
        )?;
        // `trainable_parameters` of /work/runs/p13/training.json.
        assert_eq!(trainable_parameters(&model), 4_125_664);
        let batch = reach_target_batch(&mut model, 2, 0)?;
        let flops = conv_training_flops(model.config(), &batch[..1]);
        // The tower: 156.8M multiply-accumulates, the first convolution's 5.9M at 4 x.
        let tower_macs = 4096 * 9 * (5 * 32 + 32 * 32)
            + 1024 * 9 * (32 * 64 + 64 * 64)
            + 256 * 9 * (64 * 128 + 128 * 128);
        let projector = 256 * (128 * 256 + 256 * 256);
        let first = 4096 * 9 * 5 * 32;
        let expected = 6.0 * (tower_macs + projector) as f64 - 2.0 * first as f64;
        assert_eq!(flops.tower, expected);
        let layout = SequenceLayout::of(&model, &batch[0]);
        assert_eq!(layout.image_tokens, 256);
        assert_eq!(layout.points.len(), 2);
        // The action's position: three values of three digits, but for a trailing zero.
        assert!(!layout.smoothed.is_empty() && layout.smoothed.len() <= 3);
        Ok(())
    }
}
