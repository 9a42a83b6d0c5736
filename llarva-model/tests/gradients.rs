//! Every trainable variable gets a non-zero gradient: candle's fused ops would silently stop
//! them, ours must not.
#![allow(clippy::unwrap_used)]
mod common;

use candle_core::Tensor;
use llarva_model::{LoraConfig, TrainConfig, Trainer};

fn assert_all_nonzero(model: &llarva_model::Llarva, loss: &Tensor) {
    common::assert_every_var_learns(&model.named_trainable_vars(), loss);
}

#[test]
fn full_training_reaches_every_weight() {
    let model = common::micro_model(1, true);
    let examples = common::synthetic_examples(&model, 2);
    let names: Vec<String> = model
        .named_trainable_vars()
        .into_iter()
        .map(|v| v.0)
        .collect();
    // Vision tower, projector and decoder are all there.
    for part in [
        "vision_tower.vision_model.embeddings.patch_embedding.weight",
        "vision_tower.vision_model.encoder.layers.1.mlp.fc2.bias",
        "multi_modal_projector.linear_2.weight",
        "language_model.model.layers.1.self_attn.k_proj.weight",
        "language_model.model.norm.weight",
        "language_model.lm_head.weight",
    ] {
        assert!(names.iter().any(|n| n == part), "{part} is not trainable");
    }
    assert_all_nonzero(&model, &model.loss(&examples).unwrap());
}

#[test]
fn full_training_reaches_every_weight_with_reference_kernels() {
    let mut model = common::micro_model(1, true);
    model.set_kernels(llarva_model::Kernels::Reference);
    let examples = common::synthetic_examples(&model, 2);
    assert_all_nonzero(&model, &model.loss(&examples).unwrap());
}

#[test]
fn a_convolutional_stem_learns_with_the_rest() {
    let tokenizer = llarva_model::Tokenizer::grammar().unwrap();
    let mut config = common::micro_config(&tokenizer);
    // Two halvings: 32 px to 8 px maps, then 4x4 patches of 6 channels (2x2 image tokens).
    config.vision_config.stem_channels = vec![4, 6];
    config.validate().unwrap();
    let model = llarva_model::Llarva::random(config, tokenizer, 3, true, &candle_core::Device::Cpu)
        .unwrap();
    let names: Vec<String> = model
        .named_trainable_vars()
        .into_iter()
        .map(|v| v.0)
        .collect();
    for part in [
        "vision_tower.vision_model.embeddings.stem.0.weight",
        "vision_tower.vision_model.embeddings.stem.1.bias",
    ] {
        assert!(names.iter().any(|n| n == part), "{part} is not trainable");
    }
    let examples = common::synthetic_examples(&model, 2);
    assert_all_nonzero(&model, &model.loss(&examples).unwrap());
}

#[test]
fn lora_training_reaches_every_adapter_and_the_projector() {
    let base = common::micro_model(2, false);
    assert!(base.trainable_vars().is_empty());
    let model = base.with_new_adapter(LoraConfig::new(4, 8.0), 3).unwrap();
    let examples = common::synthetic_examples(&model, 2);
    // B starts at zero, so A's gradient is zero until B moves: take one step first.
    let mut trainer = Trainer::new(&model, TrainConfig::default()).unwrap();
    trainer.step(&model, &examples).unwrap();
    let names: Vec<String> = model
        .named_trainable_vars()
        .into_iter()
        .map(|v| v.0)
        .collect();
    // 7 Linears x 2 layers x (A, B) + projector (2 weights, 2 biases).
    assert_eq!(names.len(), 7 * 2 * 2 + 4, "{names:?}");
    assert!(names
        .iter()
        .any(|n| n == "language_model.model.layers.0.mlp.down_proj.lora_A.weight"));
    assert_all_nonzero(&model, &model.loss(&examples).unwrap());
}

/// The fused softmax against the same softmax built from separate candle ops: values and
/// gradients.
#[test]
fn scaled_softmax_matches_plain_ops_forward_and_backward() {
    use candle_core::{Device, Var, D};
    let dev = Device::Cpu;
    for (t, kv, causal) in [
        (5usize, 5usize, true),
        (3, 7, true),
        (4, 6, false),
        (1, 9, true),
    ] {
        let x = Var::from_tensor(&Tensor::randn(0f32, 2.0, (2, 3, t, kv), &dev).unwrap()).unwrap();
        let w = Tensor::randn(0f32, 1.0, (2, 3, t, kv), &dev).unwrap();
        let scale = 0.37;
        let fused = llarva_kernels::scaled_softmax(x.as_tensor(), scale, causal).unwrap();
        let past = kv - t;
        let mask: Vec<f32> = (0..t)
            .flat_map(|i| {
                (0..kv).map(move |j| {
                    if !causal || j <= past + i {
                        0.0
                    } else {
                        f32::NEG_INFINITY
                    }
                })
            })
            .collect();
        let mask = Tensor::from_vec(mask, (t, kv), &dev).unwrap();
        let plain = candle_nn::ops::softmax(
            &(x.as_tensor() * scale)
                .unwrap()
                .broadcast_add(&mask)
                .unwrap(),
            D::Minus1,
        )
        .unwrap();
        assert!(common::max_diff(&fused, &plain) < 1e-6);
        let g1 = (&fused * &w)
            .unwrap()
            .sum_all()
            .unwrap()
            .backward()
            .unwrap();
        let g2 = (&plain * &w)
            .unwrap()
            .sum_all()
            .unwrap()
            .backward()
            .unwrap();
        let (g1, g2) = (
            g1.get(x.as_tensor()).unwrap(),
            g2.get(x.as_tensor()).unwrap(),
        );
        assert!(
            common::max_diff(g1, g2) < 1e-5,
            "t={t} kv={kv}: {}",
            common::max_diff(g1, g2)
        );
        assert!(common::abs_sum(g1) > 0.0);
    }
}
