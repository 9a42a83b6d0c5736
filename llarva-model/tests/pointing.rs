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

/// A keyframe action that sits at its trace point ([`LlarvaConfig::actions_at_points`]): its
/// tokens take the pointed token's image embedding, the answer holds the gripper's point and
/// the action's, and the value the decoder writes follows the square it pointed at (each of
/// the four spots has its own height), which only the image says.
#[test]
fn an_action_at_a_point_writes_the_value_of_where_it_pointed() {
    let tokenizer = Tokenizer::grammar().unwrap();
    let mut model = pointing_micro(5);
    let mut config = model.config().clone();
    config.actions_at_points = true;
    config.validate().unwrap();
    model = Llarva::random(config, tokenizer, 5, true, &Device::Cpu).unwrap();
    let spots = [(0u32, 0u32), (24, 0), (0, 24), (24, 24)];
    let heights = [0.125, 0.375, 0.625, 0.875];
    let gripper = Point { x: 15, y: 15 };
    let mut cases = Vec::new();
    for (s, &red) in spots.iter().enumerate() {
        for &blue in spots.iter().filter(|b| **b != red) {
            let mut instruction = common::short_instruction([0.0, 0.0], true);
            instruction.control = llarva_prompt::ControlPhrase::EndEffectorKeyframe;
            instruction.task = "reach the red square".into();
            let at = Point {
                x: red.0 as i32 + 4,
                y: red.1 as i32 + 4,
            };
            let response = Response {
                trace: Some(vec![gripper, at]),
                actions: vec![vec![heights[s]; 8]],
            };
            cases.push((common::two_squares(red, blue), instruction, response));
        }
    }
    let examples: Vec<_> = cases
        .iter()
        .map(|(image, instruction, response)| {
            model
                .example_from_image(image.clone(), instruction, response)
                .unwrap()
        })
        .collect();
    // The action's tokens, from its first value to its last, take point 1's embedding.
    let example = &examples[0];
    assert_eq!(example.pointing.len(), 2);
    let fed = example.fed_actions[0].clone();
    assert_eq!(fed.point, 1);
    let text: String = example.answer[fed.tokens]
        .iter()
        .map(|t| model.tokenizer().surfaces()[*t as usize].clone())
        .collect();
    assert_eq!(text, ["0.125"; 8].join(", "));

    let train = TrainConfig {
        schedule: LrSchedule {
            peak: 3e-3,
            warmup_steps: 20,
            total_steps: 240,
            min_ratio: 0.1,
        },
        batch_size: 6,
        ..TrainConfig::default()
    };
    let mut trainer = Trainer::new(&model, train).unwrap();
    // 12 examples in batches of 6: 120 epochs are the schedule's 240 steps.
    trainer.fit(&model, &examples, 120).unwrap();
    llarva_model::Trainable::set_training(&model, 0, false);
    let mut worst: f64 = 0.0;
    for (image, instruction, response) in &cases {
        let answer = model
            .predict_with(image, instruction, &GenerationConfig::default())
            .unwrap();
        // The gripper's point and the action's: the trace cannot end before point 1.
        let trace = answer.trace.unwrap();
        assert!(trace.len() >= 2, "{trace:?}");
        worst = worst.max((answer.actions[0][2] - response.actions[0][2]).abs());
    }
    eprintln!("actions at points: worst height error {worst:.3}");
    // Neighbouring spots' heights are 0.25 apart.
    assert!(worst < 0.1, "worst height error {worst}");
}

/// Ordered number rows ([`LlarvaConfig::ordinal_number_scale`]): the random head's
/// three-digit rows are a parabola in their value, so a state made of the two directions
/// scores the value it encodes highest.
#[test]
fn ordered_number_rows_score_the_value_a_state_encodes() {
    let tokenizer = Tokenizer::grammar().unwrap();
    let mut config = LlarvaConfig::llarva_micro(tokenizer.vocab_size());
    config.ordinal_number_scale = 100.0;
    config.validate().unwrap();
    let model = Llarva::random(config, tokenizer, 9, true, &Device::Cpu).unwrap();
    let head = model.base_tensors().unwrap()["language_model.lm_head.weight"]
        .to_vec2::<f32>()
        .unwrap();
    let surfaces = model.tokenizer().surfaces();
    let row = |v: u32| -> Vec<f64> {
        let id = surfaces
            .iter()
            .position(|s| *s == format!("{v:03}"))
            .unwrap();
        head[id].iter().map(|w| f64::from(*w)).collect()
    };
    // Rows at u = -0.1 and u = 0.1 give the two directions back.
    let (low, high) = (row(400), row(600));
    let d0: Vec<f64> = low.iter().zip(&high).map(|(a, b)| (b - a) / 20.0).collect();
    let d1: Vec<f64> = low.iter().zip(&high).map(|(a, b)| -(a + b) / 2.0).collect();
    assert!(
        row(500).iter().all(|w| w.abs() < 1e-5),
        "u = 0 is the zero row"
    );
    for s in [-0.3, 0.0, 0.2] {
        let state: Vec<f64> = d0.iter().zip(&d1).map(|(a, b)| 2.0 * s * a + b).collect();
        let best = (0..1000u32)
            .max_by(|a, b| {
                let score = |v: u32| row(v).iter().zip(&state).map(|(w, h)| w * h).sum::<f64>();
                score(*a).total_cmp(&score(*b))
            })
            .unwrap();
        let want = ((s + 0.5) * 1000.0).round() as u32;
        assert!(best.abs_diff(want) <= 1, "s {s}: best {best}, want {want}");
    }
}

/// The fed-value loss ([`LlarvaConfig::fed_value_weight`]): each fed action carries its
/// values, the loss grows by the weight times the squared error of what the fixed directions
/// read at its point ([`Llarva::fed_values_at`]), and without actions at points
/// the config is refused.
#[test]
fn the_fed_value_loss_joins_at_its_weight() {
    let tokenizer = Tokenizer::grammar().unwrap();
    let mut config = pointing_micro(6).config().clone();
    config.actions_at_points = true;
    let plain = Llarva::random(config.clone(), tokenizer.clone(), 6, false, &Device::Cpu).unwrap();
    let mut fed = config.clone();
    fed.fed_value_weight = 2.5;
    let model = Llarva::random(fed.clone(), tokenizer, 6, false, &Device::Cpu).unwrap();

    let mut instruction = common::short_instruction([0.0, 0.0], true);
    instruction.control = llarva_prompt::ControlPhrase::EndEffectorKeyframe;
    let values = [0.125, 0.375, 0.625, 0.875, 0.125, 0.375, 0.625, 0.875];
    let at = Point { x: 4, y: 28 };
    let response = Response {
        trace: Some(vec![Point { x: 15, y: 15 }, at]),
        actions: vec![values.to_vec()],
    };
    let image = common::two_squares((0, 24), (24, 0));
    let example = model
        .example_from_image(image.clone(), &instruction, &response)
        .unwrap();
    let want: Vec<f32> = values.iter().map(|v| *v as f32).collect();
    assert_eq!(example.fed_actions[0].values, want);
    let read = model.fed_values_at(&image, at).unwrap().unwrap();
    assert_eq!(plain.fed_values_at(&image, at).unwrap(), None);
    let squared = read
        .iter()
        .zip(&values)
        .map(|(r, v)| (f64::from(*r) - v).powi(2))
        .sum::<f64>();
    let batch = [example];
    let without = plain.loss(&batch).unwrap().to_scalar::<f32>().unwrap();
    let with = model.loss(&batch).unwrap().to_scalar::<f32>().unwrap();
    let added = f64::from(with - without);
    assert!(
        squared > 0.0 && (added - 2.5 * squared).abs() < 1e-4 * added.abs().max(1.0),
        "the loss grew by {added}, not {}",
        2.5 * squared
    );

    fed.actions_at_points = false;
    let refused = fed.validate().unwrap_err().to_string();
    assert!(refused.contains("fed_value_weight"), "{refused}");
}

/// Issue 39: a grounding question about an object whose 3-D position the file gives trains
/// the fed-value head at the object's token, on the position normalised as a keyframe
/// action's first three values: a dense height target for every object of every frame.
#[test]
fn a_grounding_object_with_a_position_is_a_fed_value_target() {
    use llarva_model::run::{GroundingItem, RunModel};
    let tokenizer = Tokenizer::grammar().unwrap();
    let mut config = pointing_micro(7).config().clone();
    config.actions_at_points = true;
    config.fed_value_weight = 1.5;
    let mut model = Llarva::random(config, tokenizer, 7, false, &Device::Cpu).unwrap();
    let mut instruction = common::short_instruction([0.0, 0.0], true);
    instruction.control = llarva_prompt::ControlPhrase::EndEffectorKeyframe;
    let answers = [[0.2, -0.4, 0.8], [0.6, 0.4, 1.2]].map(|a| Response {
        trace: Some(vec![Point { x: 1, y: 1 }, Point { x: 2, y: 2 }]),
        actions: vec![a.iter().copied().chain([0.0, 0.0, 0.0, 1.0]).collect()],
    });
    let stats = llarva_model::NormStats::from_samples_scaled(
        answers.iter().map(|a| (&instruction, a)),
        llarva_model::ActionScale::UnitRange,
    );
    model.set_stats(Some(stats.clone()));
    let image = common::two_squares((0, 24), (24, 0));
    let item = |position| GroundingItem {
        image: "frame.png".into(),
        episode: "e".into(),
        object: "red square".into(),
        at: Point { x: 4, y: 28 },
        position,
    };
    let example = model
        .example_of_grounding(&item(Some([0.4, 0.0, 1.0])), image.clone())
        .unwrap();
    let want = stats
        .normalize(
            &instruction,
            &Response {
                trace: None,
                actions: vec![vec![0.4, 0.0, 1.0]],
            },
        )
        .unwrap()
        .1
        .actions[0]
        .iter()
        .map(|v| *v as f32)
        .collect::<Vec<_>>();
    assert_eq!(example.fed_actions.len(), 1);
    assert_eq!(example.fed_actions[0].values, want);
    assert!(example.fed_actions[0].tokens.is_empty());
    // The loss grows by the weight times the squared error at the object's token.
    let read = model
        .fed_values_at(&image, Point { x: 4, y: 28 })
        .unwrap()
        .unwrap();
    let squared: f64 = read
        .iter()
        .zip(&want)
        .map(|(r, w)| f64::from(r - w).powi(2))
        .sum();
    let plain = model
        .example_of_grounding(&item(None), image.clone())
        .unwrap();
    assert!(plain.fed_actions.is_empty());
    let with = model.loss(&[example]).unwrap().to_scalar::<f32>().unwrap();
    let without = model.loss(&[plain]).unwrap().to_scalar::<f32>().unwrap();
    let added = f64::from(with - without);
    assert!(
        squared > 0.0 && (added - 1.5 * squared).abs() < 1e-4 * added.abs().max(1.0),
        "the loss grew by {added}, not {}",
        1.5 * squared
    );
}
