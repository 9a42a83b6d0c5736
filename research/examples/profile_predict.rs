//! Phases of one predict call of the bench's actions-first case, timed.
#![allow(missing_docs, clippy::unwrap_used)]
use candle_core::{Device, IndexOp, Tensor};
use llarva_model::layers::KvCache;
use llarva_model::{Llarva, LlarvaConfig, Tokenizer};
use std::time::Instant;

fn main() {
    let tokenizer = Tokenizer::grammar().unwrap();
    let config = LlarvaConfig::llarva_tiny(tokenizer.vocab_size());
    let model = Llarva::random(config, tokenizer, 0, false, &Device::Cpu).unwrap();
    let image = image::RgbImage::from_pixel(128, 128, image::Rgb([120, 90, 60]));
    let mut instruction = llarva_prompt::Instruction::example();
    instruction.history = (0..5)
        .map(|t| (0..7).map(|j| 0.1 * t as f64 - 0.05 * j as f64).collect())
        .collect();
    instruction.horizon = Some(1);
    instruction.ask_trace = false;
    for _ in 0..5 {
        let t0 = Instant::now();
        let pixels = model.preprocess(&image).unwrap();
        let prompt = model.prompt_ids(&instruction).unwrap();
        let t1 = Instant::now();
        let features = model.image_features(&pixels.unsqueeze(0).unwrap()).unwrap();
        let t2 = Instant::now();
        let x = model
            .embed_sequence(&prompt, &features.get(0).unwrap())
            .unwrap()
            .unsqueeze(0)
            .unwrap();
        let mut cache = KvCache::new();
        let llama = model.language_model();
        let states = llama.forward_embeds_fused(&x, Some(&mut cache)).unwrap();
        let n = x.dim(1).unwrap();
        let logits = llama.logits(&states.i((0, n - 1)).unwrap()).unwrap();
        let _v: Vec<f32> = logits.to_vec1().unwrap();
        let t3 = Instant::now();
        let mut layers = 0.0;
        for i in 0..29u32 {
            let e = llama
                .embed(&Tensor::new(&[[5 + i]], &Device::Cpu).unwrap())
                .unwrap();
            let a = Instant::now();
            let s = llama.forward_embeds_fused(&e, Some(&mut cache)).unwrap();
            layers += a.elapsed().as_secs_f64();
            let l = llama.logits(&s.i((0, 0)).unwrap()).unwrap();
            let _v: Vec<f32> = l.to_vec1().unwrap();
        }
        let t4 = Instant::now();
        let ms = |a: Instant, b: Instant| (b - a).as_secs_f64() * 1e3;
        eprintln!(
            "prep {:.1} | vision {:.1} | prefill {:.1} | 29 decode {:.1} (layers+norm {:.1})",
            ms(t0, t1),
            ms(t1, t2),
            ms(t2, t3),
            ms(t3, t4),
            layers * 1e3
        );
    }
}
