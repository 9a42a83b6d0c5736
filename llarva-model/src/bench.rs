//! Measures this machine on the default model (llarva-tiny, random weights: speed does not
//! depend on their values): training throughput with the fused and the reference kernels as a
//! share of the measured matmul peak, predict latency, prefill and decode rates, and the
//! decoder against candle's stock llama at equal dimensions. `llarva bench` prints it.
//!
//! How FLOPs are counted: `6 x rows x in x out` per Linear (forward, and the two products of
//! the backward pass) over the rows each Linear sees in a step: every position of the decoder's
//! layers, the supervised positions for `lm_head`, the patches (and class token) for the ViT
//! and the projector. The attention products (`q k^T`, `p v`) are not counted, so the share of
//! peak is a lower bound of the matmul units' use.
use std::collections::HashMap;
use std::time::Instant;

use candle_core::{DType, Device, IndexOp, Tensor};
use candle_nn::VarBuilder;
use candle_transformers::models::llama as stock;
use llarva_prompt::{AnswerOrder, AnswerShape, ImageSize, Instruction, Point, Response};
use serde::{Deserialize, Serialize};

use crate::config::Config;
use crate::error::Result;
use crate::fused::Kernels;
use crate::llama::{KvCache, Llama};
use crate::lora::Mode;
use crate::model::{Llarva, TrainExample};
use crate::store::ParamStore;
use crate::tokenizer::{Tokenizer, BOS_ID, IMAGE_ID};
use crate::train::{LrSchedule, TrainConfig, Trainer};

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
pub struct BenchReport {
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
    let mut config = Config::llarva_tiny(tokenizer.vocab_size());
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

/// A batch of `batch` training sequences of exactly `positions` positions: the predict
/// prompt's tokens (repeated or cut to length) around the image, then a trace-first answer.
fn training_batch(model: &Llarva, positions: usize, batch: usize) -> Result<Vec<TrainExample>> {
    let patches = model.config().vision_config.num_patches();
    let pixels = model.preprocess(&image::RgbImage::from_pixel(
        128,
        128,
        image::Rgb([120, 90, 60]),
    ))?;
    let real = model.example(pixels, &instruction(1, true), &response(1, true))?;
    let text: Vec<u32> = real
        .prompt
        .iter()
        .copied()
        .filter(|&id| id != IMAGE_ID && id != BOS_ID)
        .collect();
    // positions = prompt - 1 (the image token) + patches + answer.
    let prompt_len = (positions + 1)
        .checked_sub(patches + real.answer.len())
        .filter(|&p| p >= 2)
        .ok_or_else(|| {
            crate::ModelError::Config(format!("{positions} positions cannot hold the answer"))
        })?;
    let mut prompt = vec![BOS_ID, IMAGE_ID];
    prompt.extend(text.iter().cycle().take(prompt_len - 2));
    let example = TrainExample { prompt, ..real };
    Ok(vec![example; batch])
}

/// Linear FLOPs of one training step on `batch` (see the module documentation).
fn training_flops(config: &Config, batch: &[TrainExample]) -> f64 {
    let t = &config.text_config;
    let v = &config.vision_config;
    let (d, hd) = (t.hidden_size, t.head_dim());
    let per_position = d * t.num_attention_heads * hd * 2
        + 2 * d * t.kv_heads() * hd
        + 3 * d * t.intermediate_size;
    let patches = v.num_patches();
    let vit_per_token = 4 * v.hidden_size * v.hidden_size + 2 * v.hidden_size * v.intermediate_size;
    let mut macs = 0f64;
    for e in batch {
        let positions = e.prompt.len() - 1 + patches + e.answer.len();
        macs += (positions * per_position * t.num_hidden_layers) as f64;
        macs += (e.answer.len() * d * t.vocab_size) as f64;
        macs += ((patches + 1) * vit_per_token * v.num_hidden_layers) as f64;
        macs += (patches * 3 * v.patch_size * v.patch_size * v.hidden_size) as f64;
        macs += (patches * (v.hidden_size * d + d * d)) as f64;
    }
    6.0 * macs
}

/// Training throughput of full steps with each of `kernels`, the steps of the kinds
/// interleaved (one of each in turn) so that the machine's noise falls on all alike.
///
/// # Errors
/// Tensor errors.
pub fn training(
    config: &BenchConfig,
    kernels: &[Kernels],
    peak: f64,
) -> Result<Vec<TrainingFigure>> {
    let mut runs = Vec::new();
    for &k in kernels {
        let mut model = model(config.seed, true, AnswerOrder::TraceFirst)?;
        model.set_kernels(k);
        let batch = training_batch(&model, config.train_positions, config.train_batch)?;
        let mut trainer = Trainer::new(&model, train_config(batch.len()))?;
        // One warm-up step.
        trainer.step(&model, &batch)?;
        runs.push((k, model, batch, trainer, Vec::new()));
    }
    let steps = config.iterations(8);
    for _ in 0..steps {
        for (_, model, batch, trainer, times) in runs.iter_mut() {
            times.extend(time_ms(1, || trainer.step(model, batch).map(|_| ()))?);
        }
    }
    Ok(runs
        .into_iter()
        .map(|(kernels, model, batch, _, times)| {
            let flops = training_flops(model.config(), &batch);
            TrainingFigure::from_times(
                kernels,
                config,
                batch.len(),
                batch[0].answer.len(),
                times,
                flops,
                peak,
            )
        })
        .collect())
}

/// The decoder of llarva-tiny alone, set up as the prototype that DESIGN.md measured (and
/// issue 7 quotes): sequences whose first 64 positions are fixed image embeddings (no vision
/// tower), the rest text, the loss on the last [`DECODER_SUPERVISED`] positions.
struct DecoderOnly {
    llama: Llama,
    store: ParamStore,
    image: Tensor,
}

/// Supervised positions per sequence of the decoder-only figure.
pub const DECODER_SUPERVISED: usize = 60;

/// Image-embedding positions per sequence of the decoder-only figure.
const DECODER_IMAGE_POSITIONS: usize = 64;

impl crate::train::Trainable for DecoderOnly {
    type Example = Vec<u32>;

    fn named_trainable_vars(&self) -> Vec<(String, candle_core::Var)> {
        self.store.named_vars().into_iter().collect()
    }

    fn loss(&self, batch: &[Vec<u32>]) -> Result<Tensor> {
        let b = batch.len();
        let text_len = batch.first().map_or(0, Vec::len);
        let flat: Vec<u32> = batch.iter().flatten().copied().collect();
        let ids = Tensor::from_vec(flat, (b, text_len), &Device::Cpu)?;
        let text = self.llama.embed(&ids)?;
        let image = self.image.unsqueeze(0)?.repeat((b, 1, 1))?;
        let x = Tensor::cat(&[&image, &text], 1)?;
        let states = self.llama.forward_embeds(&x, None)?;
        let positions = x.dim(1)?;
        // The state at position p predicts the token at p + 1.
        let first = positions - 1 - DECODER_SUPERVISED;
        let states = states.narrow(1, first, DECODER_SUPERVISED)?;
        let logits = self.llama.logits(&states)?.flatten_to(1)?;
        let targets = ids
            .narrow(1, text_len - DECODER_SUPERVISED, DECODER_SUPERVISED)?
            .flatten_all()?;
        Ok(candle_nn::loss::cross_entropy(&logits, &targets)?)
    }

    fn save_to(&self, dir: &std::path::Path) -> Result<()> {
        Err(crate::ModelError::Config(format!(
            "the bench's decoder is not saved (asked for {})",
            dir.display()
        )))
    }
}

/// Training throughput of llarva-tiny's decoder alone (the 3.2M-parameter config:
/// width 256, 4 layers, no vision tower) with each of `kernels`, steps interleaved.
///
/// # Errors
/// Tensor errors.
pub fn decoder_training(
    config: &BenchConfig,
    kernels: &[Kernels],
    peak: f64,
) -> Result<Vec<TrainingFigure>> {
    let tokenizer = Tokenizer::grammar()?;
    let cfg = Config::llarva_tiny(tokenizer.vocab_size()).text_config;
    let text_len = config
        .train_positions
        .checked_sub(DECODER_IMAGE_POSITIONS)
        .filter(|&n| n > DECODER_SUPERVISED)
        .ok_or_else(|| {
            crate::ModelError::Config(format!(
                "{} positions cannot hold {DECODER_IMAGE_POSITIONS} image and \
                 {DECODER_SUPERVISED} supervised positions",
                config.train_positions
            ))
        })?;
    let vocab = cfg.vocab_size as u64;
    let mut rng = crate::store::SplitMix64::new(config.seed);
    let batch: Vec<Vec<u32>> = (0..config.train_batch)
        .map(|_| {
            (0..text_len)
                .map(|_| (rng.next_u64() % vocab) as u32)
                .collect()
        })
        .collect();
    let mut runs = Vec::new();
    for &k in kernels {
        let store = ParamStore::random(config.seed, true);
        let mut llama = Llama::new(&cfg, store.var_builder(&Device::Cpu), None, Mode::default())?;
        llama.set_kernels(k);
        let image = Tensor::randn(
            0f32,
            0.02,
            (DECODER_IMAGE_POSITIONS, cfg.hidden_size),
            &Device::Cpu,
        )?;
        let model = DecoderOnly {
            llama,
            store,
            image,
        };
        let mut trainer = Trainer::new(&model, train_config(batch.len()))?;
        trainer.step(&model, &batch)?;
        runs.push((k, model, trainer, Vec::new()));
    }
    let steps = config.iterations(8);
    for _ in 0..steps {
        for (_, model, trainer, times) in runs.iter_mut() {
            times.extend(time_ms(1, || trainer.step(model, &batch).map(|_| ()))?);
        }
    }
    let (d, hd) = (cfg.hidden_size, cfg.head_dim());
    let per_position = d * cfg.num_attention_heads * hd * 2
        + 2 * d * cfg.kv_heads() * hd
        + 3 * d * cfg.intermediate_size;
    let macs = batch.len()
        * (config.train_positions * per_position * cfg.num_hidden_layers
            + DECODER_SUPERVISED * d * cfg.vocab_size);
    let flops = 6.0 * macs as f64;
    Ok(runs
        .into_iter()
        .map(|(kernels, _, _, times)| {
            TrainingFigure::from_times(
                kernels,
                config,
                batch.len(),
                DECODER_SUPERVISED,
                times,
                flops,
                peak,
            )
        })
        .collect())
}

/// The trainer settings of every timed step (AdamW, no augmentation).
fn train_config(batch_size: usize) -> TrainConfig {
    TrainConfig {
        schedule: LrSchedule {
            peak: 1e-4,
            warmup_steps: 1,
            total_steps: 1000,
            min_ratio: 0.1,
        },
        batch_size,
        augment: None,
        ..TrainConfig::default()
    }
}

/// Latency of the full predict path (preprocess, prompt, vision, prefill, constrained decode,
/// parse) for an answer of `steps` actions, with or without trace, in `order`. With random
/// weights the answer is forced to a realistic one (scored along the generation path), so its
/// length is that of a trained model's answer.
///
/// # Errors
/// Tensor errors.
pub fn predict(
    config: &BenchConfig,
    case: &str,
    steps: usize,
    trace: bool,
    order: AnswerOrder,
) -> Result<PredictFigure> {
    let model = model(config.seed, false, order)?;
    let instruction = instruction(steps, trace);
    let image = image::RgbImage::from_pixel(128, 128, image::Rgb([120, 90, 60]));
    let size = ImageSize {
        width: 128,
        height: 128,
    };
    let mut shape = AnswerShape::new(steps, 8).with_format(model.config().answer_format);
    if trace {
        shape = shape.with_trace(16, size);
    }
    let answer = response(steps, trace).to_text(&model.config().answer_format);
    let answer_tokens = model.tokenizer().encode(&answer)?.len();
    let prompt_positions =
        model.prompt_ids(&instruction)?.len() - 1 + model.config().vision_config.num_patches();
    let calls = config.iterations(30);
    let mut every_token = model.clone();
    every_token.set_jump_forward(false);
    let call = |model: &Llarva| -> Result<usize> {
        let pixels = model.preprocess(&image)?;
        let prompt = model.prompt_ids(&instruction)?;
        let (_, generation) = model.score(&pixels, &prompt, shape, &answer)?;
        Response::parse(&answer)?;
        Ok(generation.forwards)
    };
    let forwards = call(&model)?;
    call(&every_token)?;
    // In turn, so that both see the same machine.
    let (mut times, mut reference) = (Vec::with_capacity(calls), Vec::with_capacity(calls));
    for _ in 0..calls {
        for (model, out) in [(&model, &mut times), (&every_token, &mut reference)] {
            let start = Instant::now();
            call(model)?;
            out.push(start.elapsed().as_secs_f64() * 1e3);
        }
    }
    let p95 = percentile(&mut times, 0.95);
    let p50 = median(&mut times);
    // The mask alone: replay the answer's tokens through the allowed sets.
    let ids = model.tokenizer().encode(&answer)?;
    let mask_start = Instant::now();
    let mut listed = 0usize;
    for _ in 0..calls {
        let mut prefix = llarva_prompt::ResponsePrefix::new(shape)?;
        for id in &ids {
            let allowed = model.allowed_tokens(&prefix);
            listed += 1;
            match allowed.iter().find(|(t, _)| t == id) {
                Some((_, next)) => prefix = *next,
                None => break,
            }
        }
    }
    let mask_us_per_token = mask_start.elapsed().as_secs_f64() * 1e6 / listed.max(1) as f64;
    Ok(PredictFigure {
        case: case.to_string(),
        prompt_positions,
        answer_tokens,
        actions: steps,
        calls,
        p50_ms: p50,
        p95_ms: p95,
        forwards,
        p50_ms_every_token: median(&mut reference),
        per_control_step_ms: p50 / steps as f64,
        mask_us_per_token,
    })
}

/// candle's stock `candle_transformers::models::llama` with the dimensions of `cfg` and the
/// decoder weights of `store` (llava-hf names), the peer the decoder is measured against.
///
/// # Errors
/// When a weight is missing or has the wrong shape.
pub fn stock_llama(
    cfg: &crate::TextConfig,
    store: &ParamStore,
) -> Result<(stock::Llama, stock::Config)> {
    let tensors: HashMap<String, Tensor> = store.tensors()?.into_iter().collect();
    let scfg = stock::LlamaConfig {
        hidden_size: cfg.hidden_size,
        intermediate_size: cfg.intermediate_size,
        vocab_size: cfg.vocab_size,
        num_hidden_layers: cfg.num_hidden_layers,
        num_attention_heads: cfg.num_attention_heads,
        num_key_value_heads: cfg.num_key_value_heads,
        rms_norm_eps: cfg.rms_norm_eps,
        rope_theta: cfg.rope_theta as f32,
        bos_token_id: None,
        eos_token_id: None,
        rope_scaling: None,
        max_position_embeddings: cfg.max_position_embeddings,
        tie_word_embeddings: Some(false),
    }
    .into_config(false);
    let llama = stock::Llama::load(
        VarBuilder::from_tensors(tensors, DType::F32, &Device::Cpu),
        &scfg,
    )?;
    Ok((llama, scfg))
}

/// Prefill and decode rates on the predict prompt, and one forward over 256 positions against
/// candle's stock llama with the same weights.
///
/// # Errors
/// Tensor errors.
pub fn decoder(config: &BenchConfig) -> Result<DecoderFigure> {
    let dev = Device::Cpu;
    let model = model(config.seed, false, AnswerOrder::TraceFirst)?;
    let image = image::RgbImage::from_pixel(128, 128, image::Rgb([120, 90, 60]));
    let pixels = model.preprocess(&image)?;
    let prompt = model.prompt_ids(&instruction(1, true))?;
    let features = model.image_features(&pixels.unsqueeze(0)?)?;
    let x = model
        .embed_sequence(&prompt, &features.get(0)?)?
        .unsqueeze(0)?;
    let positions = x.dim(1)?;
    let llm = model.language_model();
    let n = config.iterations(20);
    let mut vision = warm_time_ms(n, || {
        let pixels = model.preprocess(&image)?;
        model.image_features_inference(&pixels.unsqueeze(0)?)?;
        Ok(())
    })?;
    let vision_ms = median(&mut vision);
    let mut prefill = warm_time_ms(n, || {
        let mut cache = KvCache::new();
        llm.forward_embeds_fused(&x, Some(&mut cache))?;
        Ok(())
    })?;
    let prefill_ms = median(&mut prefill);
    // Decoding: a fresh prefill, then 32 tokens one at a time, each timed.
    let token = llm.embed(&Tensor::new(&[[40u32]], &dev)?)?;
    let mut decode = Vec::new();
    for _ in 0..config.iterations(5) {
        let mut cache = KvCache::new();
        llm.forward_embeds_fused(&x, Some(&mut cache))?;
        decode.extend(time_ms(32, || {
            let h = llm.forward_embeds_fused(&token, Some(&mut cache))?;
            llm.logits(&h.i((0, 0))?)?;
            Ok(())
        })?);
    }
    let decode_ms = median(&mut decode);

    let cfg = model.config().text_config.clone();
    let store = ParamStore::random(config.seed ^ 1, false);
    let ours = Llama::new(&cfg, store.var_builder(&dev), None, Mode::default())?;
    let (theirs, scfg) = stock_llama(&cfg, &store)?;
    let stock_positions = 256.min(cfg.max_position_embeddings);
    let ids: Vec<u32> = (0..stock_positions as u32)
        .map(|i| (i * 7) % cfg.vocab_size as u32)
        .collect();
    let ids = Tensor::new(ids.as_slice(), &dev)?.unsqueeze(0)?;
    let last = stock_positions - 1;
    // Interleave the two so that machine noise falls on both alike.
    let (mut mine, mut stock_times) = (Vec::new(), Vec::new());
    let mut cache = stock::Cache::new(false, DType::F32, &scfg, &dev)?;
    theirs.forward(&ids, 0, &mut cache)?;
    for _ in 0..config.iterations(20) {
        mine.extend(time_ms(1, || {
            let h = ours.forward_embeds_fused(&ours.embed(&ids)?, None)?;
            ours.logits(&h.i((.., last..last + 1, ..))?)?;
            Ok(())
        })?);
        stock_times.extend(time_ms(1, || {
            theirs.forward(&ids, 0, &mut cache)?;
            Ok(())
        })?);
    }
    let ours_forward_ms = median(&mut mine);
    let stock_forward_ms = median(&mut stock_times);
    Ok(DecoderFigure {
        vision_ms,
        prefill_positions: positions,
        prefill_ms,
        prefill_tokens_per_s: positions as f64 / (prefill_ms * 1e-3),
        decode_ms,
        decode_tokens_per_s: 1e3 / decode_ms,
        stock_positions,
        ours_forward_ms,
        stock_forward_ms,
        speedup_vs_stock: stock_forward_ms / ours_forward_ms,
    })
}

/// Runs every measurement, calling `progress` with a line before each.
///
/// # Errors
/// Tensor errors.
pub fn run(config: &BenchConfig, progress: &mut dyn FnMut(&str)) -> Result<BenchReport> {
    progress("matmul peak (1024 x 1024 x 1024 f32)");
    let matmul = matmul_peak(1024, config.iterations(10))?;
    let parameters = model(config.seed, true, AnswerOrder::TraceFirst)?
        .trainable_vars()
        .iter()
        .map(|v| v.elem_count())
        .sum();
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
    let decoder_parameters = {
        let cfg = Config::llarva_tiny(Tokenizer::grammar()?.vocab_size()).text_config;
        let store = ParamStore::random(config.seed, true);
        Llama::new(&cfg, store.var_builder(&Device::Cpu), None, Mode::default())?;
        store.vars().iter().map(|v| v.elem_count()).sum()
    };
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
    Ok(BenchReport {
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

impl BenchReport {
    /// The report as a plain-text table.
    pub fn table(&self) -> String {
        use std::fmt::Write;
        let mut s = String::new();
        let _ = writeln!(
            s,
            "llarva-tiny, random weights, {} parameters, {} matmul threads \
             (RAYON_NUM_THREADS={}, CANDLE_NUM_THREADS={})",
            self.parameters,
            self.threads,
            self.rayon_num_threads.as_deref().unwrap_or("unset"),
            self.candle_num_threads.as_deref().unwrap_or("unset")
        );
        let _ = writeln!(
            s,
            "matmul peak ({0}x{0}x{0} f32): {1:.1} GFLOP/s",
            self.matmul.size, self.matmul.gflops
        );
        let _ = writeln!(s, "\ntraining (full AdamW step)");
        let _ = writeln!(
            s,
            "  {:<10} {:>9} {:>6} {:>10} {:>10} {:>14}",
            "kernels", "positions", "batch", "step ms", "samples/s", "share of peak"
        );
        for t in &self.training {
            training_row(&mut s, t);
        }
        let _ = writeln!(s, "  layer / reference: {:.2}x", self.training_speedup);
        let _ = writeln!(
            s,
            "\ndecoder alone ({} parameters: no vision tower, 64 image embeddings, loss on {})",
            self.decoder_parameters, DECODER_SUPERVISED
        );
        let _ = writeln!(
            s,
            "  {:<10} {:>9} {:>6} {:>10} {:>10} {:>14}",
            "kernels", "positions", "batch", "step ms", "samples/s", "share of peak"
        );
        for t in &self.decoder_training {
            training_row(&mut s, t);
        }
        let _ = writeln!(s, "\npredict (full path)");
        let _ = writeln!(
            s,
            "  {:<28} {:>7} {:>7} {:>9} {:>8} {:>8} {:>13} {:>12} {:>19}",
            "case",
            "prompt",
            "answer",
            "forwards",
            "p50 ms",
            "p95 ms",
            "ms/ctrl step",
            "mask us/tok",
            "p50, every token"
        );
        for p in &self.predict {
            let _ = writeln!(
                s,
                "  {:<28} {:>7} {:>7} {:>9} {:>8.1} {:>8.1} {:>13.2} {:>12.1} {:>19.1}",
                p.case,
                p.prompt_positions,
                p.answer_tokens,
                p.forwards,
                p.p50_ms,
                p.p95_ms,
                p.per_control_step_ms,
                p.mask_us_per_token,
                p.p50_ms_every_token
            );
        }
        let d = &self.decoder;
        let _ = writeln!(s, "\nthe pieces of a predict call (inference)");
        let _ = writeln!(
            s,
            "  vision tower and projector, one image: {:.1} ms",
            d.vision_ms
        );
        let _ = writeln!(
            s,
            "  prefill {} positions: {:.1} ms, {:.0} tokens/s",
            d.prefill_positions, d.prefill_ms, d.prefill_tokens_per_s
        );
        let _ = writeln!(
            s,
            "  decode: {:.2} ms/token, {:.0} tokens/s",
            d.decode_ms, d.decode_tokens_per_s
        );
        let _ = writeln!(
            s,
            "  forward of {} positions: ours {:.1} ms, candle stock llama {:.1} ms: {:.2}x",
            d.stock_positions, d.ours_forward_ms, d.stock_forward_ms, d.speedup_vs_stock
        );
        s
    }
}

/// One row of a training table.
fn training_row(s: &mut String, t: &TrainingFigure) {
    use std::fmt::Write;
    let _ = writeln!(
        s,
        "  {:<10} {:>9} {:>6} {:>10.1} {:>10.2} {:>13.1}%",
        format!("{:?}", t.kernels).to_lowercase(),
        t.positions,
        t.batch,
        t.step_ms,
        t.samples_per_s,
        100.0 * t.share_of_peak
    );
}
