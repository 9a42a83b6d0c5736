//! The pointing head writing an answer's points ([`LlarvaConfig::pointing_writes`]) over the
//! convolutional tower's image tokens: the examples it trains on, and what it writes after
//! training on the two-squares toy (only the word says which square is meant); and the label
//! smoothing of the number tokens ([`LlarvaConfig::number_smoothing`]).
#![allow(clippy::unwrap_used)]
mod common;

use candle_core::Device;
use llarva_model::{ConvTowerConfig, Llarva, LlarvaConfig, Tokenizer, TrainConfig, Trainer};
use llarva_model::{GenerationConfig, LrSchedule};
use llarva_prompt::{Grounding, Point, Response};

/// llarva-micro's decoder over a two-stage convolutional tower on 32 x 32 images (8 x 8 tokens
/// of 4 px), the pointing head writing the points.
fn pointing_micro(seed: u64) -> Llarva {
    let tokenizer = Tokenizer::grammar().unwrap();
    let mut config = LlarvaConfig::llarva_micro(tokenizer.vocab_size());
    config.text_config.max_position_embeddings = 512;
    config.conv_tower = Some(ConvTowerConfig {
        channels: vec![8, 16],
        coordinates: true,
    });
    config.pointing_weight = 1.0;
    config.pointing_sigma_px = 2.0;
    config.pointing_writes = true;
    config.number_smoothing = 4.0;
    config.validate().unwrap();
    Llarva::random(config, tokenizer, seed, true, &Device::Cpu).unwrap()
}

/// "reach the red square": the trace is the square's centre, the action says which it was.
fn reach_answer(at: Point, red: bool) -> Response {
    let v = if red { 0.5 } else { -0.5 };
    Response {
        trace: Some(vec![at]),
        actions: vec![vec![v; 8]],
    }
}

#[test]
fn the_pointing_head_writes_the_named_squares_point_in_grounding_and_instruction_answers() {
    let model = pointing_micro(4);
    assert_eq!(model.config().image_tokens(), 64);
    let spots = [(0u32, 0u32), (24, 0), (0, 24), (24, 24)];
    let (mut grounding, mut instructions) = (Vec::new(), Vec::new());
    for &red in &spots {
        for &blue in spots.iter().filter(|s| **s != red) {
            for (name, (x, y)) in [("red", red), ("blue", blue)] {
                let at = Point {
                    x: x as i32 + 4,
                    y: y as i32 + 4,
                };
                let image = common::two_squares(red, blue);
                let mut instruction = common::short_instruction([0.0, 0.0], true);
                instruction.task = format!("reach the {name} square");
                grounding.push((image.clone(), Grounding::new(format!("{name} square")), at));
                instructions.push((image, instruction, reach_answer(at, name == "red")));
            }
        }
    }
    let mut examples = Vec::new();
    for (image, q, at) in &grounding {
        examples.push(model.grounding_example(image.clone(), q, *at).unwrap());
    }
    for (image, instruction, response) in &instructions {
        examples.push(
            model
                .example_from_image(image.clone(), instruction, response)
                .unwrap(),
        );
    }
    // A grounding answer `[x, y]</s>` is pointed from the state after `[`; the head writes
    // `x`, `, ` and `y`, which leave the next-token loss.
    let g = &examples[0].pointing;
    assert_eq!(g.len(), 1);
    assert_eq!((g[0].answer_token, g[0].writes), (1, 3));
    // An instruction answer points at each trace point, from the state after its `[`.
    let last = examples.last().unwrap();
    assert_eq!(last.pointing.len(), 1);
    let p = last.pointing[0];
    let text: String = last.answer[..p.answer_token]
        .iter()
        .map(|t| model.tokenizer().surfaces()[*t as usize].clone())
        .collect();
    assert_eq!(text, "The trajectory: [[");
    assert_eq!(p.writes, 3);

    let train = TrainConfig {
        schedule: LrSchedule {
            peak: 3e-3,
            warmup_steps: 20,
            total_steps: 300,
            min_ratio: 0.1,
        },
        batch_size: 8,
        ..TrainConfig::default()
    };
    let mut trainer = Trainer::new(&model, train).unwrap();
    // 48 examples in batches of 8: 50 epochs are the schedule's 300 steps.
    let losses = trainer.fit(&model, &examples, 50).unwrap();
    llarva_model::Trainable::set_training(&model, 0, false);
    let mut grounding_error = 0.0;
    for (image, q, at) in &grounding {
        let p = model.point_at(image, q).unwrap();
        grounding_error += f64::from((p.x - at.x).abs() + (p.y - at.y).abs());
    }
    grounding_error /= grounding.len() as f64;
    let mut trace_error = 0.0;
    for (image, instruction, response) in &instructions {
        let answer = model
            .predict_with(image, instruction, &GenerationConfig::default())
            .unwrap();
        let (got, want) = (
            answer.trace.unwrap()[0],
            response.trace.as_ref().unwrap()[0],
        );
        trace_error += f64::from((got.x - want.x).abs() + (got.y - want.y).abs());
    }
    trace_error /= instructions.len() as f64;
    eprintln!(
        "pointing micro: loss {:.3} -> {:.3}; grounding L1 {grounding_error:.2} px, trace L1 {trace_error:.2} px",
        losses[0],
        losses[losses.len() - 1]
    );
    // Chance between the two squares is 24 px.
    assert!(grounding_error < 2.0, "grounding {grounding_error} px");
    assert!(trace_error < 2.0, "trace {trace_error} px");
}

/// The smoothed loss of a three-digit token is the expected negative log-probability under a
/// Gaussian over the 1 000 three-digit tokens; every other token's is its cross-entropy.
#[test]
fn number_smoothing_spreads_a_three_digit_target_over_its_neighbours() {
    let tokenizer = Tokenizer::grammar().unwrap();
    let mut config = LlarvaConfig::llarva_micro(tokenizer.vocab_size());
    config.number_smoothing = 4.0;
    let model = Llarva::random(config, tokenizer, 2, true, &Device::Cpu).unwrap();
    let image = model
        .preprocess(&image::RgbImage::from_pixel(
            32,
            32,
            image::Rgb([90, 120, 60]),
        ))
        .unwrap();
    let mut instruction = common::short_instruction([0.0, 0.0], false);
    instruction.task = "reach".into();
    let response = Response {
        trace: None,
        actions: vec![vec![0.437, -0.5, 0.25, 0.0, 0.0, 0.0, 0.0, 1.0]],
    };
    let example = model
        .example(image.clone(), &instruction, &response)
        .unwrap();
    let loss = model
        .loss(std::slice::from_ref(&example))
        .unwrap()
        .to_scalar::<f32>()
        .unwrap();

    // The same from the model's logits.
    let surfaces = model.tokenizer().surfaces();
    let digits: Vec<usize> = (0..1000)
        .map(|v| {
            surfaces
                .iter()
                .position(|s| *s == format!("{v:03}"))
                .unwrap()
        })
        .collect();
    let ids: Vec<u32> = example
        .prompt
        .iter()
        .chain(&example.answer)
        .copied()
        .collect();
    let logits = model.logits(&image, &ids).unwrap();
    let patches = model.config().image_tokens();
    let first = example.prompt.len() - 1 + patches;
    let mut total = 0.0;
    let mut smoothed = 0;
    for (j, token) in example.answer.iter().enumerate() {
        let row: Vec<f64> = logits
            .get(first + j - 1)
            .unwrap()
            .to_vec1::<f32>()
            .unwrap()
            .into_iter()
            .map(f64::from)
            .collect();
        let top = row.iter().copied().fold(f64::MIN, f64::max);
        let log_z = top + row.iter().map(|v| (v - top).exp()).sum::<f64>().ln();
        let surface = &surfaces[*token as usize];
        total += match surface.parse::<u32>() {
            Ok(value) if surface.len() == 3 => {
                smoothed += 1;
                let w: Vec<f64> = (0..1000)
                    .map(|v| (-(f64::from(v) - f64::from(value)).powi(2) / 32.0).exp())
                    .collect();
                let sum: f64 = w.iter().sum();
                -(0..1000)
                    .map(|v| w[v] / sum * (row[digits[v]] - log_z))
                    .sum::<f64>()
            }
            _ => -(row[*token as usize] - log_z),
        };
    }
    // "437" is one three-digit token ("25" of 0.25 has two digits).
    assert!(smoothed >= 1);
    let want = total / example.answer.len() as f64;
    assert!(
        (f64::from(loss) - want).abs() < 1e-3 * want.abs().max(1.0),
        "loss {loss} against {want}"
    );
}
