//! Times the phases of one training step of llarva-tiny (256 positions, batch 8).
#![allow(missing_docs, clippy::unwrap_used)]
use std::time::Instant;

use candle_core::{Device, Tensor};
use llarva_model::{Llarva, LlarvaConfig, Tokenizer, TrainExample};

fn main() {
    let tokenizer = Tokenizer::grammar().unwrap();
    let vocab = tokenizer.vocab_size();
    let config = LlarvaConfig::llarva_tiny(vocab);
    let mut model = Llarva::random(config, tokenizer, 0, true, &Device::Cpu).unwrap();
    if std::env::var("REF").is_ok() {
        model.set_kernels(llarva_model::Kernels::Reference);
    }
    let image = Tensor::randn(0f32, 1.0, (3, 128, 128), &Device::Cpu).unwrap();
    // 256 positions: BOS, image (64), 131 prompt tokens, 60 answer tokens.
    let mut prompt = vec![llarva_model::BOS_ID, llarva_model::IMAGE_ID];
    prompt.extend((0..131u32).map(|i| 10 + i % 40));
    let answer: Vec<u32> = (0..60u32).map(|i| 10 + (i * 7) % 40).collect();
    let ex = TrainExample {
        image,
        prompt,
        answer,
        source: None,
        pointing: Vec::new(),
        fed_actions: Vec::new(),
    };
    let batch: Vec<_> = (0..8).map(|_| ex.clone()).collect();
    let vars = model.trainable_vars();
    let params: usize = vars.iter().map(|v| v.elem_count()).sum();
    eprintln!("params {params}, vocab {vocab}");
    for _ in 0..4 {
        let t0 = Instant::now();
        let images: Vec<&Tensor> = batch.iter().map(|e| &e.image).collect();
        let f = model
            .image_features(&Tensor::stack(&images, 0).unwrap())
            .unwrap();
        let t1 = Instant::now();
        let loss = model.loss(&batch).unwrap();
        let t2 = Instant::now();
        let g = loss.backward().unwrap();
        let t3 = Instant::now();
        drop((f, g));
        eprintln!(
            "vit fwd {:.1} ms, loss fwd (incl vit) {:.1} ms, backward {:.1} ms",
            (t1 - t0).as_secs_f64() * 1e3,
            (t2 - t1).as_secs_f64() * 1e3,
            (t3 - t2).as_secs_f64() * 1e3
        );
    }
}
