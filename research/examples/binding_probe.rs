//! Does a decoder trained from scratch learn which object a word names? Two squares, a red and
//! a blue one, at two of four spots of a 32x32 image; the grounding question "where is the red
//! square in the image?" answered with its centre. The image alone says where the two squares
//! are, only the word says which of them is meant, so an answer that ignores the word scores
//! chance between the two (24 px of L1 error). Prints the mean L1 error of
//! [`Llarva::point_at`] and the loss after each block of steps.
//!
//! `cargo run --release -p llarva-research --example binding_probe -- [STEPS] [WIDTH] [LAYERS]
//! [POINTING_WEIGHT]` (defaults 1200, 32, 2, 0: llarva-micro's decoder). With `ONLY_RED=1`
//! in the environment the images hold the red square alone and only it is asked about: the
//! answer then needs the image but no word (the control that the decoder can read the image).
use llarva_model::{Llarva, LrSchedule, TrainConfig, Trainer};
use llarva_prompt::{Grounding, Point};

/// A grey image with a red 8x8 square at `red` and, unless `only_red`, a blue one at `blue`.
fn two_squares(red: (u32, u32), blue: (u32, u32), only_red: bool) -> image::RgbImage {
    let mut img = image::RgbImage::from_pixel(32, 32, image::Rgb([90, 90, 90]));
    let squares = [(red, [230, 30, 30]), (blue, [30, 30, 230])];
    for ((x, y), colour) in squares.into_iter().take(if only_red { 1 } else { 2 }) {
        for dy in 0..8 {
            for dx in 0..8 {
                img.put_pixel(x + dx, y + dy, image::Rgb(colour));
            }
        }
    }
    img
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let arg = |i: usize, default: f64| -> Result<f64, Box<dyn std::error::Error>> {
        Ok(match std::env::args().nth(i) {
            Some(a) => a.parse()?,
            None => default,
        })
    };
    let steps = arg(1, 1200.0)? as usize;
    let width = arg(2, 32.0)? as usize;
    let layers = arg(3, 2.0)? as usize;
    let pointing = arg(4, 0.0)?;
    let only_red = std::env::var_os("ONLY_RED").is_some();
    let tokenizer = llarva_model::Tokenizer::grammar()?;
    let mut config = llarva_model::LlarvaConfig::llarva_micro(tokenizer.vocab_size());
    config.text_config.hidden_size = width;
    config.text_config.intermediate_size = width * 11 / 4;
    config.text_config.num_hidden_layers = layers;
    config.text_config.max_position_embeddings = 512;
    config.pointing_weight = pointing;
    let model = Llarva::random(config, tokenizer, 8, true, &candle_core::Device::Cpu)?;
    let spots = [(0u32, 0u32), (24, 0), (0, 24), (24, 24)];
    let mut cases = Vec::new();
    for &red in &spots {
        for &blue in spots.iter().filter(|s| **s != red) {
            for (name, (x, y)) in [("red square", red), ("blue square", blue)] {
                if only_red && name == "blue square" {
                    continue;
                }
                let at = Point {
                    x: x as i32 + 4,
                    y: y as i32 + 4,
                };
                cases.push((two_squares(red, blue, only_red), Grounding::new(name), at));
            }
        }
    }
    let examples = cases
        .iter()
        .map(|(image, q, at)| model.grounding_example(image.clone(), q, *at))
        .collect::<Result<Vec<_>, _>>()?;
    let error = |model: &Llarva| -> Result<f64, llarva_model::ModelError> {
        let mut sum = 0.0;
        for (image, q, at) in &cases {
            let p = model.point_at(image, q)?;
            sum += f64::from((p.x - at.x).abs() + (p.y - at.y).abs());
        }
        Ok(sum / cases.len() as f64)
    };
    let mut trainer = Trainer::new(
        &model,
        TrainConfig {
            schedule: LrSchedule {
                peak: 3e-3,
                warmup_steps: 20,
                total_steps: steps,
                min_ratio: 0.1,
            },
            batch_size: 8,
            ..TrainConfig::default()
        },
    )?;
    println!(
        "decoder width {width}, {layers} layers, pointing weight {pointing}: {} parameters",
        trainer.parameter_count()
    );
    println!("step 0: L1 error {:.1} px", error(&model)?);
    let block = (steps / 6).max(1);
    let started = std::time::Instant::now();
    while trainer.steps() < steps {
        let epochs = (trainer.steps() + block) * 8 / examples.len();
        let losses = trainer.fit(&model, &examples, epochs.max(1))?;
        let loss = losses.last().copied().unwrap_or(f32::NAN);
        println!(
            "step {}: loss {loss:.3}, L1 error {:.1} px ({:.0} s)",
            trainer.steps(),
            error(&model)?,
            started.elapsed().as_secs_f64()
        );
        if losses.is_empty() {
            break;
        }
    }
    Ok(())
}
