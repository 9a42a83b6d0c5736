//! Training throughput: full optimizer steps of the whole model, and of llarva-tiny's decoder
//! alone, with each set of kernels, the steps of the kinds interleaved.
use candle_core::{Device, Tensor};
use llarva_prompt::AnswerOrder;

use super::{instruction, model, response, time_ms, BenchConfig, TrainingFigure};
use crate::config::LlarvaConfig;
use crate::error::{ModelError, Result};
use crate::llama::Llama;
use crate::model::{Llarva, TrainExample};
use crate::tokenizer::{Tokenizer, BOS_ID, IMAGE_ID};
use llarva_kernels::Kernels;
use llarva_nn::ParamStore;
use llarva_nn::TrainingMode;
use llarva_nn::{LrSchedule, TrainConfig, Trainer};

/// A batch of `batch` training sequences of exactly `positions` positions: the predict
/// prompt's tokens (repeated or cut to length) around the image, then a trace-first answer.
fn training_batch(model: &Llarva, positions: usize, batch: usize) -> Result<Vec<TrainExample>> {
    let patches = model.config().image_tokens();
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
fn training_flops(config: &LlarvaConfig, batch: &[TrainExample]) -> f64 {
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
            times.extend(time_ms(1, || {
                trainer
                    .step(model, batch)
                    .map(|_| ())
                    .map_err(ModelError::from)
            })?);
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

/// The decoder of llarva-tiny alone, set up as the prototype measured before the model was
/// written (and issue 7 quotes: 7.6 samples/s on 2 cores at 256 positions, batch 8):
/// sequences whose first 64 positions are fixed image embeddings (no vision tower), the rest
/// text, the loss on the last [`DECODER_SUPERVISED`] positions.
struct DecoderOnly {
    llama: Llama,
    store: ParamStore,
    image: Tensor,
}

/// Supervised positions per sequence of the decoder-only figure.
pub const DECODER_SUPERVISED: usize = 60;

/// Image-embedding positions per sequence of the decoder-only figure.
const DECODER_IMAGE_POSITIONS: usize = 64;

impl DecoderOnly {
    /// The decoder's next-token loss on the last supervised positions of `batch`.
    fn decoder_loss(&self, batch: &[Vec<u32>]) -> Result<Tensor> {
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
}

impl llarva_nn::Trainable for DecoderOnly {
    type Example = Vec<u32>;

    fn named_trainable_vars(&self) -> Vec<(String, candle_core::Var)> {
        self.store.named_vars().into_iter().collect()
    }

    fn loss(&self, batch: &[Vec<u32>]) -> llarva_nn::Result<Tensor> {
        self.decoder_loss(batch).map_err(llarva_nn::NnError::model)
    }

    fn save_to(&self, dir: &std::path::Path) -> llarva_nn::Result<()> {
        Err(llarva_nn::NnError::Config(format!(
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
    let cfg = LlarvaConfig::llarva_tiny(tokenizer.vocab_size()).text_config;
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
    let mut rng = llarva_nn::SplitMix64::new(config.seed);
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
        let mut llama = Llama::new(
            &cfg,
            store.var_builder(&Device::Cpu),
            None,
            TrainingMode::default(),
        )?;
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
            times.extend(time_ms(1, || {
                trainer
                    .step(model, &batch)
                    .map(|_| ())
                    .map_err(ModelError::from)
            })?);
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
pub(super) fn train_config(batch_size: usize) -> TrainConfig {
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
