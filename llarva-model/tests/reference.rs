//! Our decoder against `candle_transformers::models::llama` on the same random weights.
#![allow(clippy::unwrap_used)]

use std::collections::HashMap;

use candle_core::{DType, Device, IndexOp, Tensor};
use candle_nn::VarBuilder;
use candle_transformers::models::llama as stock;
use llarva_model::layers::{KvCache, Llama};
use llarva_model::{ParamStore, TextConfig, TrainingMode};

fn text_config() -> TextConfig {
    TextConfig {
        vocab_size: 97,
        hidden_size: 64,
        intermediate_size: 96,
        num_hidden_layers: 2,
        num_attention_heads: 8,
        num_key_value_heads: Some(2),
        rms_norm_eps: 1e-5,
        rope_theta: 10000.0,
        max_position_embeddings: 128,
        tie_word_embeddings: false,
        bos_token_id: None,
        eos_token_id: None,
        ..TextConfig::default()
    }
}

fn stock_config(c: &TextConfig) -> stock::Config {
    stock::LlamaConfig {
        hidden_size: c.hidden_size,
        intermediate_size: c.intermediate_size,
        vocab_size: c.vocab_size,
        num_hidden_layers: c.num_hidden_layers,
        num_attention_heads: c.num_attention_heads,
        num_key_value_heads: c.num_key_value_heads,
        rms_norm_eps: c.rms_norm_eps,
        rope_theta: c.rope_theta as f32,
        bos_token_id: None,
        eos_token_id: None,
        rope_scaling: None,
        max_position_embeddings: c.max_position_embeddings,
        tie_word_embeddings: Some(false),
    }
    .into_config(false)
}

/// Our decoder with random weights (norm weights perturbed so they matter), and candle's on
/// the same tensors.
fn both() -> (Llama, stock::Llama, stock::Config) {
    let cfg = text_config();
    let dev = Device::Cpu;
    let store = ParamStore::random(11, false);
    Llama::new(&cfg, store.var_builder(&dev), None, TrainingMode::default()).unwrap();
    let mut tensors: HashMap<String, Tensor> = store.tensors().unwrap().into_iter().collect();
    for (name, t) in tensors.iter_mut() {
        if name.ends_with("norm.weight") {
            *t = (t.clone() + t.randn_like(0.0, 0.1).unwrap()).unwrap();
        }
    }
    let ours = Llama::new(
        &cfg,
        ParamStore::from_tensors(tensors.clone().into_iter().collect(), false).var_builder(&dev),
        None,
        TrainingMode::default(),
    )
    .unwrap();
    let scfg = stock_config(&cfg);
    let theirs =
        stock::Llama::load(VarBuilder::from_tensors(tensors, DType::F32, &dev), &scfg).unwrap();
    (ours, theirs, scfg)
}

fn max_diff(a: &Tensor, b: &Tensor) -> f32 {
    (a - b)
        .unwrap()
        .abs()
        .unwrap()
        .max_all()
        .unwrap()
        .to_scalar()
        .unwrap()
}

#[test]
fn logits_match_candle_llama_on_a_full_sequence() {
    let (ours, theirs, scfg) = both();
    let dev = Device::Cpu;
    let ids = Tensor::new(&[[3u32, 17, 42, 5, 96, 0, 8, 8, 51, 23, 77, 1]], &dev).unwrap();
    let mut cache = stock::Cache::new(false, DType::F32, &scfg, &dev).unwrap();
    let reference = theirs.forward(&ids, 0, &mut cache).unwrap();
    let hidden = ours
        .forward_embeds(&ours.embed(&ids).unwrap(), None)
        .unwrap();
    let logits = ours
        .logits(&hidden.i((.., 11..12, ..)).unwrap())
        .unwrap()
        .squeeze(1)
        .unwrap();
    let diff = max_diff(&logits, &reference);
    assert!(diff < 1e-3, "max |logit difference| {diff}");
    // And the logits are not trivially equal (e.g. all zero).
    let spread: f32 = reference.max_all().unwrap().to_scalar::<f32>().unwrap()
        - reference.min_all().unwrap().to_scalar::<f32>().unwrap();
    assert!(spread > 1e-2, "degenerate reference logits");
}

#[test]
fn kv_cache_decoding_matches_candle_llama_step_by_step() {
    let (ours, theirs, scfg) = both();
    let dev = Device::Cpu;
    let ids = [9u32, 4, 61, 33, 2, 88, 15];
    let mut stock_cache = stock::Cache::new(true, DType::F32, &scfg, &dev).unwrap();
    let mut cache = KvCache::new();
    // Prefill 4 tokens, then one at a time.
    let prefill = Tensor::new(&ids[..4], &dev).unwrap().unsqueeze(0).unwrap();
    let reference = theirs.forward(&prefill, 0, &mut stock_cache).unwrap();
    let hidden = ours
        .forward_embeds(&ours.embed(&prefill).unwrap(), Some(&mut cache))
        .unwrap();
    let logits = ours.logits(&hidden.i((.., 3, ..)).unwrap()).unwrap();
    assert!(max_diff(&logits, &reference) < 1e-3);
    for (pos, id) in ids.iter().enumerate().skip(4) {
        let x = Tensor::new(&[[*id]], &dev).unwrap();
        let reference = theirs.forward(&x, pos, &mut stock_cache).unwrap();
        let hidden = ours
            .forward_embeds(&ours.embed(&x).unwrap(), Some(&mut cache))
            .unwrap();
        let logits = ours.logits(&hidden.i((.., 0, ..)).unwrap()).unwrap();
        let diff = max_diff(&logits, &reference);
        assert!(diff < 1e-3, "position {pos}: max |logit difference| {diff}");
    }
    assert_eq!(cache.len(), ids.len());
}

#[test]
fn cached_and_uncached_forward_agree() {
    let (ours, _, _) = both();
    let dev = Device::Cpu;
    let ids = Tensor::new(&[[5u32, 6, 7, 8, 9, 10]], &dev).unwrap();
    let full = ours
        .forward_embeds(&ours.embed(&ids).unwrap(), None)
        .unwrap();
    let mut cache = KvCache::new();
    let first = ours
        .forward_embeds(
            &ours.embed(&ids.i((.., ..3)).unwrap()).unwrap(),
            Some(&mut cache),
        )
        .unwrap();
    let rest = ours
        .forward_embeds(
            &ours.embed(&ids.i((.., 3..)).unwrap()).unwrap(),
            Some(&mut cache),
        )
        .unwrap();
    let stitched = Tensor::cat(&[first, rest], 1).unwrap();
    assert!(max_diff(&full, &stitched) < 1e-5);
}

/// Our CLIP-layout ViT against `candle_transformers::models::clip` on the same random weights:
/// the features LLaVA takes (layer -2, class token dropped) agree.
#[test]
fn vision_features_match_candle_clip() {
    use candle_transformers::models::clip::{text_model::Activation as ClipAct, vision_model};
    use llarva_model::layers::VisionTransformer;
    use llarva_model::{Activation, VisionConfig};
    let dev = Device::Cpu;
    let cfg = VisionConfig {
        hidden_size: 32,
        intermediate_size: 48,
        num_hidden_layers: 3,
        num_attention_heads: 4,
        image_size: 28,
        patch_size: 14,
        hidden_act: Activation::QuickGelu,
        layer_norm_eps: 1e-5,
        stem_channels: Vec::new(),
    };
    let store = ParamStore::random(12, false);
    VisionTransformer::new(
        &cfg,
        3,
        store.var_builder(&dev).pp("vision_tower"),
        &TrainingMode::default(),
    )
    .unwrap();
    let mut tensors: HashMap<String, Tensor> = store.tensors().unwrap().into_iter().collect();
    for (name, t) in tensors.iter_mut() {
        if name.contains("norm") || name.ends_with("bias") {
            *t = (t.clone() + t.randn_like(0.0, 0.1).unwrap()).unwrap();
        }
    }
    let post = "vision_tower.vision_model.post_layernorm";
    tensors.insert(
        format!("{post}.weight"),
        Tensor::ones(32, DType::F32, &dev).unwrap(),
    );
    tensors.insert(
        format!("{post}.bias"),
        Tensor::zeros(32, DType::F32, &dev).unwrap(),
    );
    // LLaVA's layer -2: the first two of three layers.
    let ours = VisionTransformer::new(
        &cfg,
        2,
        ParamStore::from_tensors(tensors.clone().into_iter().collect(), false)
            .var_builder(&dev)
            .pp("vision_tower"),
        &TrainingMode::default(),
    )
    .unwrap();
    let stock_cfg = vision_model::ClipVisionConfig {
        embed_dim: 32,
        activation: ClipAct::QuickGelu,
        intermediate_size: 48,
        num_hidden_layers: 3,
        num_attention_heads: 4,
        projection_dim: 16,
        num_channels: 3,
        image_size: 28,
        patch_size: 14,
    };
    let vb = VarBuilder::from_tensors(tensors, DType::F32, &dev);
    let theirs = vision_model::ClipVisionTransformer::new(
        vb.pp("vision_tower").pp("vision_model"),
        &stock_cfg,
    )
    .unwrap();
    let images = Tensor::randn(0f32, 1.0, (2, 3, 28, 28), &dev).unwrap();
    let features = ours.forward(&images).unwrap();
    let hidden = theirs.output_hidden_states(&images).unwrap();
    let expected = hidden[1].narrow(1, 1, 4).unwrap();
    assert_eq!(features.dims(), &[2, 4, 32]);
    let diff = max_diff(&features, &expected);
    assert!(diff < 1e-4, "max |feature difference| {diff}");
}

#[test]
fn fused_inference_path_matches_the_differentiable_one() {
    let (ours, theirs, scfg) = both();
    let dev = Device::Cpu;
    let ids = Tensor::new(&[[5u32, 60, 7, 81, 9, 10, 33, 2]], &dev).unwrap();
    let x = ours.embed(&ids).unwrap();
    let plain = ours.forward_embeds(&x, None).unwrap();
    let fused = ours.forward_embeds_fused(&x, None).unwrap();
    assert!(max_diff(&plain, &fused) < 1e-4);
    // Step by step with a cache, against candle's llama.
    let mut cache = KvCache::new();
    let mut stock_cache = stock::Cache::new(true, DType::F32, &scfg, &dev).unwrap();
    for pos in 0..8 {
        let x = ids.i((.., pos..pos + 1)).unwrap();
        let h = ours
            .forward_embeds_fused(&ours.embed(&x).unwrap(), Some(&mut cache))
            .unwrap();
        let logits = ours.logits(&h.i((.., 0, ..)).unwrap()).unwrap();
        let reference = theirs.forward(&x, pos, &mut stock_cache).unwrap();
        assert!(max_diff(&logits, &reference) < 1e-3, "position {pos}");
    }
}
