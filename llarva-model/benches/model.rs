//! Benchmarks of the default model (llarva-tiny, random weights: speed does not depend on
//! their values): predict latency, prefill and decode rates, training throughput, and our
//! decoder against candle's stock llama at equal dimensions.
#![allow(missing_docs, clippy::unwrap_used)]

use std::time::Duration;

use candle_core::{DType, Device, IndexOp, Tensor};
use candle_transformers::models::llama as stock;
use criterion::{criterion_group, criterion_main, Criterion, Throughput};
use llarva_model::layers::{KvCache, Llama};
use llarva_model::{
    DecodeThreads, Llarva, LlarvaConfig, LrSchedule, ParamStore, Tokenizer, TrainConfig, Trainer,
    TrainingMode,
};
use llarva_prompt::{AnswerShape, ImageSize, Instruction, Point, Response};

fn tiny(trainable: bool) -> Llarva {
    let tokenizer = Tokenizer::grammar().unwrap();
    let config = LlarvaConfig::llarva_tiny(tokenizer.vocab_size());
    Llarva::random(config, tokenizer, 0, trainable, &Device::Cpu).unwrap()
}

/// h = 5, n = 1, 7-d states; a 16-point trace and an 8-d action.
fn sample() -> (Instruction, Response) {
    let mut instruction = Instruction::example();
    instruction.history = (0..5)
        .map(|t| {
            (0..7)
                .map(|j| 0.1 * f64::from(t) - 0.05 * f64::from(j))
                .collect()
        })
        .collect();
    let trace = (0..16)
        .map(|i| Point {
            x: 20 + 5 * i,
            y: 100 - 4 * i,
        })
        .collect();
    let response = Response {
        trace: Some(trace),
        actions: vec![vec![0.012, -0.034, 0.5, -0.25, 0.0, 0.101, -0.9, 1.0]],
    };
    (instruction, response)
}

fn predict(c: &mut Criterion) {
    let mut model = tiny(false);
    // As `llarva predict` decodes.
    model.set_decode_threads(DecodeThreads::for_machine());
    let (instruction, response) = sample();
    let image = image::RgbImage::from_pixel(128, 128, image::Rgb([120, 90, 60]));
    let pixels = model.preprocess(&image).unwrap();
    let prompt = model.prompt_ids(&instruction).unwrap();
    let size = ImageSize {
        width: 128,
        height: 128,
    };
    let shape = AnswerShape::new(1, 8)
        .with_trace(16, size)
        .with_format(model.config().answer_format);
    let answer = response.to_text(&model.config().answer_format);
    let answer_tokens = model.tokenizer().encode(&answer).unwrap().len();
    eprintln!(
        "llarva-tiny: prompt {} tokens + 64 image tokens, answer {answer_tokens} tokens",
        prompt.len() - 1
    );
    let mut group = c.benchmark_group("predict");
    group
        .sample_size(20)
        .measurement_time(Duration::from_secs(8));
    // The full predict path (preprocess, prompt, prefill, constrained decode of a 16-point
    // answer, parse); the answer is forced so its length is that of a real one.
    group.bench_function("llarva_tiny_128px_h5_n1_trace16", |b| {
        b.iter(|| {
            let pixels = model.preprocess(&image).unwrap();
            let prompt = model.prompt_ids(&instruction).unwrap();
            let score = model
                .score_answer(&pixels, &prompt, shape, &answer)
                .unwrap();
            let parsed = Response::parse(&answer).unwrap();
            (score, parsed)
        })
    });
    // Actions first, stopping after the actions: the cost of an answer without trace.
    let actions_shape = AnswerShape::new(1, 8).with_format(model.config().answer_format);
    let actions_only = Response {
        trace: None,
        actions: response.actions.clone(),
    }
    .to_text(&model.config().answer_format);
    eprintln!(
        "actions-only answer: {} tokens",
        model.tokenizer().encode(&actions_only).unwrap().len()
    );
    group.bench_function("llarva_tiny_128px_h5_n1_actions_first_stop", |b| {
        b.iter(|| {
            let pixels = model.preprocess(&image).unwrap();
            let prompt = model.prompt_ids(&instruction).unwrap();
            model
                .score_answer(&pixels, &prompt, actions_shape, &actions_only)
                .unwrap()
        })
    });
    // Free generation from random weights (length varies: at most 16 points).
    group.bench_function("generate_random_weights", |b| {
        b.iter(|| {
            model
                .generate(
                    &pixels,
                    &prompt,
                    shape,
                    &llarva_model::GenerationConfig::default(),
                )
                .unwrap()
        })
    });
    group.finish();

    let mut group = c.benchmark_group("decoder");
    group
        .sample_size(20)
        .measurement_time(Duration::from_secs(6));
    let features = model.image_features(&pixels.unsqueeze(0).unwrap()).unwrap();
    let x = model
        .embed_sequence(&prompt, &features.get(0).unwrap())
        .unwrap()
        .unsqueeze(0)
        .unwrap();
    let positions = x.dim(1).unwrap();
    let llm = model.language_model();
    group.throughput(Throughput::Elements(positions as u64));
    group.bench_function(format!("prefill_{positions}_positions_fused"), |b| {
        b.iter(|| {
            let mut cache = KvCache::new();
            llm.forward_embeds_fused(&x, Some(&mut cache)).unwrap()
        })
    });
    group.bench_function(
        format!("prefill_{positions}_positions_differentiable"),
        |b| {
            b.iter(|| {
                let mut cache = KvCache::new();
                llm.forward_embeds(&x, Some(&mut cache)).unwrap()
            })
        },
    );
    let mut cache = KvCache::new();
    llm.forward_embeds_fused(&x, Some(&mut cache)).unwrap();
    let token = llm
        .embed(&Tensor::new(&[[40u32]], &Device::Cpu).unwrap())
        .unwrap();
    group.throughput(Throughput::Elements(1));
    group.bench_function("decode_one_token_after_prefill_fused", |b| {
        b.iter(|| {
            let mut c = cache.clone();
            let h = llm.forward_embeds_fused(&token, Some(&mut c)).unwrap();
            llm.logits(&h.i((0, 0)).unwrap()).unwrap()
        })
    });
    group.bench_function("decode_one_token_after_prefill_differentiable", |b| {
        b.iter(|| {
            let mut c = cache.clone();
            let h = llm.forward_embeds(&token, Some(&mut c)).unwrap();
            llm.logits(&h.i((0, 0)).unwrap()).unwrap()
        })
    });
    group.finish();
}

fn training(c: &mut Criterion) {
    let model = tiny(true);
    let (instruction, response) = sample();
    let image = image::RgbImage::from_pixel(128, 128, image::Rgb([120, 90, 60]));
    let pixels = model.preprocess(&image).unwrap();
    let example = model.example(pixels, &instruction, &response).unwrap();
    let batch: Vec<_> = (0..8).map(|_| example.clone()).collect();
    eprintln!(
        "training sequence: {} positions, {} supervised",
        example.prompt.len() - 1 + 64 + example.answer.len(),
        example.answer.len()
    );
    let config = TrainConfig {
        schedule: LrSchedule {
            peak: 1e-4,
            warmup_steps: 1,
            total_steps: 1000,
            min_ratio: 0.1,
        },
        batch_size: 8,
        ..TrainConfig::default()
    };
    let mut trainer = Trainer::new(&model, config).unwrap();
    let mut group = c.benchmark_group("train");
    group
        .sample_size(10)
        .measurement_time(Duration::from_secs(20));
    group.throughput(Throughput::Elements(batch.len() as u64));
    group.bench_function("llarva_tiny_full_step_batch8", |b| {
        b.iter(|| trainer.step(&model, &batch).unwrap())
    });
    group.finish();
}

fn against_stock(c: &mut Criterion) {
    let tokenizer = Tokenizer::grammar().unwrap();
    let cfg = LlarvaConfig::llarva_tiny(tokenizer.vocab_size()).text_config;
    let dev = Device::Cpu;
    let store = ParamStore::random(1, false);
    let ours = Llama::new(&cfg, store.var_builder(&dev), None, TrainingMode::default()).unwrap();
    let (theirs, scfg) = llarva_model::bench::stock_llama(&cfg, &store).unwrap();
    let ids: Vec<u32> = (0..256u32)
        .map(|i| (i * 7) % cfg.vocab_size as u32)
        .collect();
    let ids = Tensor::new(ids.as_slice(), &dev)
        .unwrap()
        .unsqueeze(0)
        .unwrap();
    let mut group = c.benchmark_group("decoder_vs_stock_256_positions");
    group
        .sample_size(20)
        .measurement_time(Duration::from_secs(6));
    group.bench_function("ours", |b| {
        b.iter(|| {
            let h = ours
                .forward_embeds(&ours.embed(&ids).unwrap(), None)
                .unwrap();
            ours.logits(&h.i((.., 255..256, ..)).unwrap()).unwrap()
        })
    });
    group.bench_function("ours_fused", |b| {
        b.iter(|| {
            let h = ours
                .forward_embeds_fused(&ours.embed(&ids).unwrap(), None)
                .unwrap();
            ours.logits(&h.i((.., 255..256, ..)).unwrap()).unwrap()
        })
    });
    let mut cache = stock::Cache::new(false, DType::F32, &scfg, &dev).unwrap();
    group.bench_function("candle_stock_llama", |b| {
        b.iter(|| theirs.forward(&ids, 0, &mut cache).unwrap())
    });
    group.finish();
}

criterion_group!(benches, predict, training, against_stock);
criterion_main!(benches);
