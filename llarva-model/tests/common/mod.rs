//! Helpers shared by the integration tests: a very small config and synthetic data.
#![allow(dead_code, clippy::unwrap_used)]

use candle_core::Device;
use llarva_model::{Llarva, LlarvaConfig, Tokenizer, TrainExample};
use llarva_prompt::{ControlPhrase, Instruction, Point, Response};

/// Width 32, 2 layers, 4 query / 2 key-value heads; a 1-layer ViT with patch 16 on 32x32
/// (4 image tokens).
pub fn micro_config(tokenizer: &Tokenizer) -> LlarvaConfig {
    let mut c = LlarvaConfig::llarva_micro(tokenizer.vocab_size());
    c.text_config.max_position_embeddings = 512;
    c.vision_config.num_hidden_layers = 2;
    c
}

pub fn micro_model(seed: u64, trainable: bool) -> Llarva {
    let tokenizer = Tokenizer::grammar().unwrap();
    let config = micro_config(&tokenizer);
    Llarva::random(config, tokenizer, seed, trainable, &Device::Cpu).unwrap()
}

/// A short instruction: robot "Franka", joint velocity, one 2-d state.
pub fn short_instruction(state: [f64; 2], ask_trace: bool) -> Instruction {
    Instruction {
        robot: "Franka".into(),
        control: ControlPhrase::JointVelocity,
        task: "push".into(),
        history: vec![state.to_vec()],
        horizon: Some(1),
        ask_trace,
    }
}

/// A solid-colour image: red for `which == 0`, blue otherwise.
pub fn colour_image(which: usize, size: u32) -> image::RgbImage {
    let colour = if which == 0 {
        [220, 30, 30]
    } else {
        [30, 30, 220]
    };
    image::RgbImage::from_pixel(size, size, image::Rgb(colour))
}

/// Synthetic records whose answer depends on the image colour and the state.
pub fn synthetic_examples(model: &Llarva, count: usize) -> Vec<TrainExample> {
    (0..count)
        .map(|i| {
            let which = i % 2;
            let state = [(i % 3) as f64 * 0.5, 0.0];
            let instruction = short_instruction(state, true);
            let response = Response {
                trace: Some(vec![
                    Point {
                        x: 3 + which as i32 * 20,
                        y: 7,
                    },
                    Point {
                        x: 10,
                        y: 12 + (i % 3) as i32,
                    },
                ]),
                actions: vec![vec![if which == 0 { 0.5 } else { -0.5 }, state[0]]],
            };
            let image = model.preprocess(&colour_image(which, 32)).unwrap();
            model.example(image, &instruction, &response).unwrap()
        })
        .collect()
}

/// The sum of `t`'s absolute values.
/// The largest absolute difference between two tensors of the same shape.
pub fn max_diff(a: &candle_core::Tensor, b: &candle_core::Tensor) -> f32 {
    assert_eq!(a.dims(), b.dims());
    (a - b)
        .unwrap()
        .abs()
        .unwrap()
        .max_all()
        .unwrap()
        .to_scalar()
        .unwrap()
}

pub fn abs_sum(t: &candle_core::Tensor) -> f32 {
    t.abs()
        .unwrap()
        .sum_all()
        .unwrap()
        .to_scalar::<f32>()
        .unwrap()
}

/// Asserts that every one of `vars` gets a non-zero gradient from `loss`, naming those that
/// do not (candle's fused ops stop gradients silently).
pub fn assert_every_var_learns(vars: &[(String, candle_core::Var)], loss: &candle_core::Tensor) {
    let grads = loss.backward().unwrap();
    assert!(!vars.is_empty());
    let missing: Vec<&String> = vars
        .iter()
        .filter(|(_, var)| !grads.get(var.as_tensor()).is_some_and(|g| abs_sum(g) > 0.0))
        .map(|(name, _)| name)
        .collect();
    assert!(missing.is_empty(), "no gradient reaches {missing:?}");
}

/// A grey image with a red and a blue 8x8 square, corners at `red` and `blue`.
pub fn two_squares(red: (u32, u32), blue: (u32, u32)) -> image::RgbImage {
    let mut img = image::RgbImage::from_pixel(32, 32, image::Rgb([90, 90, 90]));
    for ((x, y), colour) in [(red, [230, 30, 30]), (blue, [30, 30, 230])] {
        for dy in 0..8 {
            for dx in 0..8 {
                img.put_pixel(x + dx, y + dy, image::Rgb(colour));
            }
        }
    }
    img
}
