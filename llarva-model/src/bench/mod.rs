//! Measures this machine on the default model (llarva-tiny, random weights: speed does not
//! depend on their values): training throughput with the fused and the reference kernels as a
//! share of the measured matmul peak, predict latency, prefill and decode rates, and the
//! decoder against candle's stock llama at equal dimensions. `llarva bench` prints it.
//!
//! Built with the crate's `bench` feature only (it needs `candle-transformers` for the stock
//! llama). Its parts: `training` (training throughput), `conv` (the training step of the
//! LLARVA keyframe model that points, [`conv_training`]), `predict` (predict latency, prefill
//! and decode rates, the stock comparison) and `table` (the plain-text report). Predictions and
//! decoding run with [`DecodeThreads::for_machine`](crate::DecodeThreads::for_machine), as the
//! `llarva` binary predicts; nothing here is part of the model.
//!
//! How FLOPs are counted: `6 x rows x in x out` per Linear (forward, and the two products of
//! the backward pass) over the rows each Linear sees in a step: every position of the decoder's
//! layers, the supervised positions for `lm_head`, the patches (and class token) for the ViT
//! and the projector. The attention products (`q k^T`, `p v`) are not counted, so the share of
//! peak is a lower bound of the matmul units' use.
use std::time::Instant;

use candle_core::{Device, Tensor};
use llarva_prompt::{AnswerOrder, Instruction, Point, Response};
use serde::{Deserialize, Serialize};

use crate::config::LlarvaConfig;
use crate::error::Result;
use crate::llama::Llama;
use crate::model::Llarva;
use crate::tokenizer::Tokenizer;
use llarva_kernels::Kernels;
use llarva_nn::ParamStore;
use llarva_nn::TrainingMode;

mod conv;
mod predict;
mod table;
mod training;

pub use conv::{
    conv_training, conv_training_flops, llarva_tiny_conv_config, reach_target_batch, ConvFlops,
    ConvTrainingFigure, SequenceLayout, CONV_BATCH, STATS_RECORDS,
};
pub use predict::{decoder, predict, stock_llama};
pub use training::{decoder_training, training, DECODER_SUPERVISED};

/// What to measure and how long.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct BenchConfig {
    /// Few iterations (a smoke test of the command, a minute or less); the figures are rough.
    pub quick: bool,
    /// Positions per training sequence.
    pub train_positions: usize,
    /// Sequences per training step.
    pub train_batch: usize,
    /// Seed of the random weights.
    pub seed: u64,
}

impl Default for BenchConfig {
    fn default() -> Self {
        BenchConfig {
            quick: false,
            train_positions: 256,
            train_batch: 8,
            seed: 0,
        }
    }
}

impl BenchConfig {
    fn iterations(&self, full: usize) -> usize {
        if self.quick {
            (full / 5).max(2)
        } else {
            full
        }
    }
}

/// The matmul peak: the best time of a square f32 matmul.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MatmulPeak {
    /// The side of the square matrices.
    pub size: usize,
    /// `2 n^3` over the best time, in GFLOP/s.
    pub gflops: f64,
}

/// Training throughput with one set of kernels.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrainingFigure {
    /// `fused` or `reference`.
    pub kernels: Kernels,
    /// Positions per sequence.
    pub positions: usize,
    /// Sequences per step.
    pub batch: usize,
    /// Supervised (answer) positions per sequence.
    pub supervised: usize,
    /// Steps timed (after one warm-up step).
    pub steps: usize,
    /// Median time of a full optimizer step (forward, backward, clipping, AdamW), in ms.
    pub step_ms: f64,
    /// `batch / step` at the median step.
    pub samples_per_s: f64,
    /// Linear FLOPs of one step (see the module documentation).
    pub flops_per_step: f64,
    /// The FLOP rate of the median step over [`MatmulPeak::gflops`].
    pub share_of_peak: f64,
}

impl TrainingFigure {
    /// The figure of step times `times` (ms) of `batch` sequences with `supervised` answer
    /// positions each and `flops` per step, against a matmul peak of `peak` GFLOP/s.
    fn from_times(
        kernels: Kernels,
        config: &BenchConfig,
        batch: usize,
        supervised: usize,
        mut times: Vec<f64>,
        flops: f64,
        peak: f64,
    ) -> TrainingFigure {
        let steps = times.len();
        let step_ms = median(&mut times);
        TrainingFigure {
            kernels,
            positions: config.train_positions,
            batch,
            supervised,
            steps,
            step_ms,
            samples_per_s: batch as f64 / (step_ms * 1e-3),
            flops_per_step: flops,
            share_of_peak: flops / (step_ms * 1e-3) / (peak * 1e9),
        }
    }
}

/// Latency of one predict case.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PredictFigure {
    /// What is predicted.
    pub case: String,
    /// Prompt positions (image embeddings included).
    pub prompt_positions: usize,
    /// Tokens of the answer.
    pub answer_tokens: usize,
    /// Actions in the answer.
    pub actions: usize,
    /// Calls timed.
    pub calls: usize,
    /// Median latency, in ms.
    pub p50_ms: f64,
    /// 95th percentile (nearest rank), in ms.
    pub p95_ms: f64,
    /// Passes through the decoder per call, the prefill included (jump-forward decoding
    /// skips the tokens the grammar forces).
    #[serde(default)]
    pub forwards: usize,
    /// Median latency with one decoder pass per answer token (jump-forward decoding off),
    /// timed in turn with [`PredictFigure::p50_ms`], in ms.
    #[serde(default)]
    pub p50_ms_every_token: f64,
    /// The median over the answer's actions: the cost of one control step when a chunk of
    /// actions is executed open loop.
    pub per_control_step_ms: f64,
    /// Mean time to list the allowed tokens (the constrained-decoding mask) per answer token,
    /// in microseconds.
    pub mask_us_per_token: f64,
}

/// The decoder's inference rates.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DecoderFigure {
    /// Median time of the vision tower and projector on one 128x128 image (preprocessing
    /// included) as prediction runs them, the part of a predict call before the prefill, in
    /// ms.
    #[serde(default)]
    pub vision_ms: f64,
    /// Positions of the prefill (the predict prompt with its image embeddings).
    pub prefill_positions: usize,
    /// Median prefill time, in ms.
    pub prefill_ms: f64,
    /// Prefill positions per second.
    pub prefill_tokens_per_s: f64,
    /// Median time of one decoding step after the prefill (logits included), in ms.
    pub decode_ms: f64,
    /// Decoded tokens per second.
    pub decode_tokens_per_s: f64,
    /// Positions of the forward pass compared with candle's stock llama.
    pub stock_positions: usize,
    /// Our inference forward over `stock_positions` (last position's logits), median ms.
    pub ours_forward_ms: f64,
    /// `candle_transformers::models::llama` at equal dimensions and weights, median ms.
    pub stock_forward_ms: f64,
    /// `stock_forward_ms / ours_forward_ms`: above 1 means ours is faster.
    pub speedup_vs_stock: f64,
}

/// Everything `llarva bench` measures.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ModelBenchReport {
    /// The settings.
    pub config: BenchConfig,
    /// Threads of candle's matmuls (`RAYON_NUM_THREADS` or the physical cores).
    pub threads: usize,
    /// `CANDLE_NUM_THREADS` as set for the run (threads of candle's elementwise ops; unset:
    /// as many as `threads`).
    pub candle_num_threads: Option<String>,
    /// `RAYON_NUM_THREADS` as set for the run (unset: candle reads the core count at every
    /// matmul, which costs decoding about a third of its time on Linux).
    pub rayon_num_threads: Option<String>,
    /// Trainable parameters of the model (every weight).
    pub parameters: usize,
    /// The matmul peak.
    pub matmul: MatmulPeak,
    /// Training with the whole-layer op, the per-op fused kernels, then the reference ones.
    pub training: Vec<TrainingFigure>,
    /// Training throughput, the whole-layer op over the reference kernels.
    pub training_speedup: f64,
    /// Trainable parameters of the decoder alone (embeddings and head included).
    pub decoder_parameters: usize,
    /// The decoder alone (the 3.2M-parameter config), whole-layer op and reference.
    pub decoder_training: Vec<TrainingFigure>,
    /// Predict latency cases.
    pub predict: Vec<PredictFigure>,
    /// Prefill, decode, and the stock llama comparison.
    pub decoder: DecoderFigure,
}

fn median(samples: &mut [f64]) -> f64 {
    percentile(samples, 0.5)
}

/// Nearest-rank percentile.
fn percentile(samples: &mut [f64], p: f64) -> f64 {
    if samples.is_empty() {
        return f64::NAN;
    }
    samples.sort_by(f64::total_cmp);
    let rank = ((p * samples.len() as f64).ceil() as usize).clamp(1, samples.len());
    samples[rank - 1]
}

/// Milliseconds of each of `n` calls of `f`.
fn time_ms(n: usize, mut f: impl FnMut() -> Result<()>) -> Result<Vec<f64>> {
    let mut out = Vec::with_capacity(n);
    for _ in 0..n {
        let start = Instant::now();
        f()?;
        out.push(start.elapsed().as_secs_f64() * 1e3);
    }
    Ok(out)
}

/// Times `f` once as warm-up, then `n` times.
fn warm_time_ms(n: usize, mut f: impl FnMut() -> Result<()>) -> Result<Vec<f64>> {
    f()?;
    time_ms(n, f)
}

/// h = 5 states of 7 values, `steps` actions asked.
fn instruction(steps: usize, trace: bool) -> Instruction {
    let mut instruction = Instruction::example();
    instruction.history = (0..5)
        .map(|t| {
            (0..7)
                .map(|j| 0.1 * f64::from(t) - 0.05 * f64::from(j))
                .collect()
        })
        .collect();
    instruction.horizon = Some(steps);
    instruction.ask_trace = trace;
    instruction
}

/// A 16-point trace (or none) and `steps` 8-d actions.
fn response(steps: usize, trace: bool) -> Response {
    let points = (0..16)
        .map(|i| Point {
            x: 20 + 5 * i,
            y: 100 - 4 * i,
        })
        .collect();
    Response {
        trace: trace.then_some(points),
        actions: (0..steps)
            .map(|s| {
                let s = s as f64 * 0.01;
                vec![0.012 + s, -0.034, 0.5, -0.25 - s, 0.0, 0.101, -0.9, 1.0]
            })
            .collect(),
    }
}

/// A model with random weights, of `config`, with its answers in `order`.
fn model(seed: u64, trainable: bool, order: AnswerOrder) -> Result<Llarva> {
    let tokenizer = Tokenizer::grammar()?;
    let mut config = LlarvaConfig::llarva_tiny(tokenizer.vocab_size());
    config.answer_format.order = order;
    Llarva::random(config, tokenizer, seed, trainable, &Device::Cpu)
}

/// The matmul peak of this machine through candle.
///
/// # Errors
/// Only on backend failure.
pub fn matmul_peak(size: usize, iterations: usize) -> Result<MatmulPeak> {
    let dev = Device::Cpu;
    let a = Tensor::randn(0f32, 1.0, (size, size), &dev)?;
    let b = Tensor::randn(0f32, 1.0, (size, size), &dev)?;
    let times = warm_time_ms(iterations, || {
        a.matmul(&b)?;
        Ok(())
    })?;
    let best = times.iter().copied().fold(f64::INFINITY, f64::min);
    Ok(MatmulPeak {
        size,
        gflops: 2.0 * (size as f64).powi(3) / (best * 1e-3) / 1e9,
    })
}

/// Trainable parameters of llarva-tiny (every weight), as [`training`] trains it.
///
/// # Errors
/// Only on backend failure.
pub fn parameters(seed: u64) -> Result<usize> {
    Ok(model(seed, true, AnswerOrder::TraceFirst)?
        .trainable_vars()
        .iter()
        .map(|v| v.elem_count())
        .sum())
}

/// Trainable parameters of llarva-tiny's decoder alone (embeddings and head included), as
/// [`decoder_training`] trains it.
///
/// # Errors
/// Only on backend failure.
pub fn decoder_parameters(seed: u64) -> Result<usize> {
    let cfg = LlarvaConfig::llarva_tiny(Tokenizer::grammar()?.vocab_size()).text_config;
    let store = ParamStore::random(seed, true);
    Llama::new(
        &cfg,
        store.var_builder(&Device::Cpu),
        None,
        TrainingMode::default(),
    )?;
    Ok(store.vars().iter().map(|v| v.elem_count()).sum())
}

/// Runs every measurement, calling `progress` with a line before each.
///
/// # Errors
/// Tensor errors.
pub fn run(config: &BenchConfig, progress: &mut dyn FnMut(&str)) -> Result<ModelBenchReport> {
    progress("matmul peak (1024 x 1024 x 1024 f32)");
    let matmul = matmul_peak(1024, config.iterations(10))?;
    let parameters = parameters(config.seed)?;
    progress(&format!(
        "training, layer, fused and reference kernels in turn ({} positions, batch {})",
        config.train_positions, config.train_batch
    ));
    let training_figures = training(
        config,
        &[Kernels::Layer, Kernels::Fused, Kernels::Reference],
        matmul.gflops,
    )?;
    let training_speedup = training_figures[0].samples_per_s / training_figures[2].samples_per_s;
    progress("training the decoder alone, layer and reference kernels in turn");
    let decoder_training =
        decoder_training(config, &[Kernels::Layer, Kernels::Reference], matmul.gflops)?;
    let decoder_parameters = decoder_parameters(config.seed)?;
    let cases = [
        (
            "h5_n1_trace16_trace_first",
            1,
            true,
            AnswerOrder::TraceFirst,
        ),
        (
            "h5_n1_actions_first_stop",
            1,
            false,
            AnswerOrder::ActionsFirst,
        ),
        (
            "h5_n16_actions_first_stop",
            16,
            false,
            AnswerOrder::ActionsFirst,
        ),
    ];
    let mut predict_figures = Vec::new();
    for (case, steps, trace, order) in cases {
        progress(&format!("predict {case}"));
        predict_figures.push(predict(config, case, steps, trace, order)?);
    }
    progress("prefill, decode and candle's stock llama");
    let decoder = decoder(config)?;
    Ok(ModelBenchReport {
        config: *config,
        threads: candle_core::utils::get_num_threads(),
        candle_num_threads: std::env::var("CANDLE_NUM_THREADS").ok(),
        rayon_num_threads: std::env::var("RAYON_NUM_THREADS").ok(),
        parameters,
        matmul,
        training: training_figures,
        training_speedup,
        decoder_parameters,
        decoder_training,
        predict: predict_figures,
        decoder,
    })
}
