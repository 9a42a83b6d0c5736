//! The image-to-trace/action regressor: it learns where a marker is from the image alone, its
//! checkpoint resumes the same run, a saved model predicts as before, and its encoder starts a
//! LLARVA model's vision tower exactly.
#![allow(clippy::unwrap_used)]
mod common;

use llarva_model::{
    ImageBc, ImageBcConfig, ImageBcExample, LlarvaConfig, LrSchedule, NormStats, Tokenizer,
    TrainConfig, Trainable, Trainer,
};
use llarva_prompt::{Point, Response};

fn micro() -> LlarvaConfig {
    common::micro_config(&Tokenizer::grammar().unwrap())
}

/// A grey image with a white 8x8 square whose corner is at (x, y).
fn marker(x: u32, y: u32) -> image::RgbImage {
    let mut img = image::RgbImage::from_pixel(32, 32, image::Rgb([90, 90, 90]));
    for dy in 0..8 {
        for dx in 0..8 {
            img.put_pixel(x + dx, y + dy, image::Rgb([250, 250, 250]));
        }
    }
    img
}

/// Records whose trace runs from the image centre to the marker: only the image tells where.
fn marker_examples(model: &ImageBc) -> Vec<ImageBcExample> {
    let instruction = common::short_instruction([0.0, 0.0], true);
    let mut out = Vec::new();
    for x in [0u32, 8, 16, 24] {
        for y in [0u32, 12, 24] {
            let response = Response {
                trace: Some(vec![
                    Point { x: 16, y: 16 },
                    Point {
                        x: x as i32 + 4,
                        y: y as i32 + 4,
                    },
                ]),
                actions: vec![vec![0.0, 0.0]],
            };
            out.push(
                model
                    .example(marker(x, y), &instruction, &response)
                    .unwrap(),
            );
        }
    }
    out
}

fn train_config(steps: usize) -> TrainConfig {
    TrainConfig {
        schedule: LrSchedule {
            peak: 3e-3,
            warmup_steps: 5,
            total_steps: steps,
            min_ratio: 0.1,
        },
        batch_size: 6,
        augment: None,
        ..TrainConfig::default()
    }
}

#[test]
fn it_learns_where_the_marker_is_from_the_image_alone() {
    learns_the_marker(false);
}

#[test]
fn pooled_it_learns_where_the_marker_is_from_the_features_alone() {
    learns_the_marker(true);
}

fn learns_the_marker(pooled: bool) {
    let config = ImageBcConfig {
        pooled,
        ..ImageBcConfig::trace_only(&micro(), 2)
    };
    let model = ImageBc::random(config, 3, true).unwrap();
    let examples = marker_examples(&model);
    let first = model
        .loss_of(&examples)
        .unwrap()
        .to_scalar::<f32>()
        .unwrap();
    // Through the mean of the features, the encoder has to learn to write the place itself.
    let epochs = if pooled { 400 } else { 100 };
    let mut trainer = Trainer::new(&model, train_config(2 * epochs)).unwrap();
    trainer.fit(&model, &examples, epochs).unwrap();
    let last = model
        .loss_of(&examples)
        .unwrap()
        .to_scalar::<f32>()
        .unwrap();
    // The targets' variance is about 0.15 per number; a model blind to the image stays there.
    assert!(
        last < first / 10.0 && last < 0.02,
        "loss went from {first} to {last}"
    );
    let instruction = common::short_instruction([0.0, 0.0], true);
    let trace = model
        .predict(&marker(24, 0), &instruction)
        .unwrap()
        .trace
        .unwrap();
    assert_eq!(trace.len(), 2);
    assert!(
        (trace[1].x - 28).abs() <= 4 && (trace[1].y - 4).abs() <= 4,
        "{trace:?}"
    );
}

/// One image for every record; the trace ends where the task's colour says: only the task
/// tells which.
fn named_target_examples(model: &ImageBc) -> Vec<ImageBcExample> {
    let mut out = Vec::new();
    for (task, end) in [
        ("reach the red target", Point { x: 4, y: 4 }),
        ("reach the blue target", Point { x: 28, y: 28 }),
    ] {
        let mut instruction = common::short_instruction([0.0, 0.0], true);
        instruction.task = task.into();
        let response = Response {
            trace: Some(vec![Point { x: 16, y: 16 }, end]),
            actions: vec![vec![0.0, 0.0]],
        };
        for _ in 0..3 {
            out.push(
                model
                    .example(marker(12, 12), &instruction, &response)
                    .unwrap(),
            );
        }
    }
    out
}

#[test]
fn with_task_words_it_learns_which_object_the_task_names() {
    let words = ImageBcConfig::task_vocabulary(["reach the red target", "reach the blue target"]);
    assert_eq!(words, ["blue", "reach", "red", "target", "the"]);
    let mut losses = Vec::new();
    for task_words in [Vec::new(), words] {
        let config = ImageBcConfig {
            task_words,
            ..ImageBcConfig::trace_only(&micro(), 2)
        };
        let model = ImageBc::random(config, 3, true).unwrap();
        let examples = named_target_examples(&model);
        // The words enter after the state: 1 for each word the task names.
        if model.config().inputs() > 0 {
            assert_eq!(examples[0].state, [0.0, 1.0, 1.0, 1.0, 1.0]);
            assert_eq!(examples[3].state, [1.0, 1.0, 0.0, 1.0, 1.0]);
        } else {
            assert!(examples[0].state.is_empty());
        }
        let mut trainer = Trainer::new(&model, train_config(200)).unwrap();
        trainer.fit(&model, &examples, 100).unwrap();
        losses.push(
            model
                .loss_of(&examples)
                .unwrap()
                .to_scalar::<f32>()
                .unwrap(),
        );
    }
    // Blind to the task, the best is the mean of the two ends: an error of 0.75^2 / 2 per
    // number of the second point, about 0.14 over both points.
    assert!(losses[0] > 0.1, "image only: {losses:?}");
    assert!(losses[1] < 0.01, "with task words: {losses:?}");
}

#[test]
fn an_augmented_example_moves_its_trace_with_the_image() {
    let model = ImageBc::random(ImageBcConfig::trace_only(&micro(), 2), 1, true).unwrap();
    let example = &marker_examples(&model)[4]; // marker corner at (8, 12), trace end (12, 16)
    let shift = llarva_model::Augment {
        max_shift_px: 4,
        jitter: 0.0,
    };
    let mut moved = 0;
    for seed in 0..8 {
        let mut rng = llarva_model::SplitMix64::new(seed);
        let (_, (dx, dy)) = shift.apply_with_shift(example.source.as_ref().unwrap(), &mut rng);
        let mut rng = llarva_model::SplitMix64::new(seed);
        let out = model.augment(example, &shift, &mut rng).unwrap();
        // Same draw: the end point (pixel 12, 16 of 32) moved by the shift, in -1..1 units.
        let end = |e: &ImageBcExample| (e.target[2], e.target[3]);
        let (x, y) = end(&out);
        let (x0, y0) = end(example);
        assert!(
            (x - x0 - dx as f32 / 16.0).abs() < 1e-6,
            "seed {seed}: {x} vs {x0} + {dx}"
        );
        assert!(
            (y - y0 - dy as f32 / 16.0).abs() < 1e-6,
            "seed {seed}: {y} vs {y0} + {dy}"
        );
        // And the marker is where the moved trace says: its pixel (14, 18) is white.
        let image = shift.apply(
            example.source.as_ref().unwrap(),
            &mut llarva_model::SplitMix64::new(seed),
        );
        let at = image.get_pixel((14 + dx) as u32, (18 + dy) as u32).0;
        assert_eq!(at, [250, 250, 250], "seed {seed}");
        moved += usize::from(dx != 0 || dy != 0);
    }
    assert!(moved > 4, "the shifts should mostly move the image");
}

#[test]
fn a_checkpoint_resumes_the_same_run_and_a_saved_model_predicts_the_same() {
    let dir = tempfile::tempdir().unwrap();
    let instruction = common::short_instruction([0.5, -0.5], true);
    let mut config = ImageBcConfig::baseline(&micro(), 2, 2, 2);
    config.hidden = 32;
    let build = || {
        let mut model = ImageBc::random(config.clone(), 9, true).unwrap();
        let response = Response {
            trace: None,
            actions: vec![vec![1.0, -1.0]],
        };
        let other = Response {
            trace: None,
            actions: vec![vec![-1.0, 2.0]],
        };
        model.set_stats(Some(NormStats::from_samples([
            (&instruction, &response),
            (&instruction, &other),
        ])));
        model
    };
    let model = build();
    let mut examples = marker_examples(&model);
    examples.truncate(6);
    let mut whole = Trainer::new(&model, train_config(6)).unwrap();
    let a: Vec<f32> = (0..6)
        .map(|_| whole.step(&model, &examples).unwrap().loss)
        .collect();

    let model = build();
    let mut first = Trainer::new(&model, train_config(6)).unwrap();
    for _ in 0..3 {
        first.step(&model, &examples).unwrap();
    }
    let ckpt = dir.path().join("last");
    first.save_checkpoint(&model, &ckpt).unwrap();
    let resumed = ImageBc::load(&ckpt, true).unwrap();
    let mut second = Trainer::resume_for(&resumed, &ckpt, &candle_core::Device::Cpu).unwrap();
    assert_eq!(second.steps(), 3);
    let b: Vec<f32> = (0..3)
        .map(|_| second.step(&resumed, &examples).unwrap().loss)
        .collect();
    for (x, y) in a[3..].iter().zip(&b) {
        assert!((x - y).abs() < 1e-5, "{a:?} vs {b:?}");
    }

    let image = marker(8, 12);
    let before = resumed.predict(&image, &instruction).unwrap();
    let saved = dir.path().join("saved");
    resumed.save_to(&saved).unwrap();
    let loaded = ImageBc::load(&saved, false).unwrap();
    assert_eq!(loaded.predict(&image, &instruction).unwrap(), before);
    assert_eq!(before.actions.len(), 1);
    assert_eq!(before.actions[0].len(), 2);
}

#[test]
fn its_encoder_starts_a_llarva_vision_tower_exactly() {
    let bc = ImageBc::random(ImageBcConfig::trace_only(&micro(), 2), 5, true).unwrap();
    let tensors = bc.tensors().unwrap();
    let model = common::micro_model(6, true);
    let copied = model.init_vision_tower(&tensors).unwrap();
    let after = model.base_tensors().unwrap();
    let vision: Vec<_> = after
        .keys()
        .filter(|k| k.starts_with("vision_tower."))
        .collect();
    assert_eq!(copied, vision.len());
    for name in vision {
        let (a, b) = (&after[name], &tensors[name]);
        let diff = (a - b).unwrap().abs().unwrap().max_all().unwrap();
        assert_eq!(diff.to_scalar::<f32>().unwrap(), 0.0, "{name}");
    }
    // The other weights are the model's own.
    assert!(!tensors.contains_key("multi_modal_projector.linear_1.weight"));

    // A frozen model, and weights of another encoder, are refused with the reason.
    let frozen = common::micro_model(6, false);
    let err = frozen.init_vision_tower(&tensors).unwrap_err().to_string();
    assert!(err.contains("frozen"), "{err}");
    let mut wide = micro();
    wide.vision_config.hidden_size = 64;
    let other = ImageBc::random(ImageBcConfig::trace_only(&wide, 2), 5, true).unwrap();
    let err = model
        .init_vision_tower(&other.tensors().unwrap())
        .unwrap_err()
        .to_string();
    assert!(err.contains("vision_config"), "{err}");
}

#[test]
fn attention_readouts_find_the_square_the_task_names_and_every_weight_learns() {
    let words = ImageBcConfig::task_vocabulary(["the red square", "the blue square"]);
    let config = ImageBcConfig {
        task_words: words,
        attention_heads: 2,
        ..ImageBcConfig::trace_only(&micro(), 1)
    };
    let model = ImageBc::random(config, 4, true).unwrap();
    let spots = [(0u32, 0u32), (24, 0), (0, 24), (24, 24), (12, 12), (12, 0)];
    let mut examples = Vec::new();
    for (i, &red) in spots.iter().enumerate() {
        for &blue in spots.iter().skip(i + 1) {
            for (task, (x, y)) in [("the red square", red), ("the blue square", blue)] {
                let mut instruction = common::short_instruction([0.0, 0.0], true);
                instruction.task = task.into();
                let response = Response {
                    trace: Some(vec![Point {
                        x: x as i32 + 4,
                        y: y as i32 + 4,
                    }]),
                    actions: Vec::new(),
                };
                let image = common::two_squares(red, blue);
                examples.push(model.example(image, &instruction, &response).unwrap());
            }
        }
    }
    // Every weight, the readouts' and the encoder's, gets a gradient.
    common::assert_every_var_learns(
        &model.named_trainable_vars(),
        &model.loss_of(&examples).unwrap(),
    );
    let before = model
        .loss_of(&examples)
        .unwrap()
        .to_scalar::<f32>()
        .unwrap();
    let mut trainer = Trainer::new(&model, train_config(300)).unwrap();
    trainer.fit(&model, &examples, 60).unwrap();
    let after = model
        .loss_of(&examples)
        .unwrap()
        .to_scalar::<f32>()
        .unwrap();
    // The squares' centres spread over -0.75..0.75: a blind answer scores about 0.2.
    assert!(after < 0.02 && after < before / 10.0, "{before} -> {after}");
}

#[test]
fn attention_readout_and_pointing_gradients_match_finite_differences() {
    let words = ImageBcConfig::task_vocabulary(["the red square", "the blue square"]);
    let config = ImageBcConfig {
        task_words: words,
        attention_heads: 2,
        pointing_weight: 1.0,
        ..ImageBcConfig::trace_only(&micro(), 1)
    };
    let model = ImageBc::random(config, 4, true).unwrap();
    let mut examples = Vec::new();
    for (task, (x, y), red, blue) in [
        ("the red square", (4, 4), (0, 0), (24, 24)),
        ("the blue square", (28, 4), (12, 12), (24, 0)),
    ] {
        let mut instruction = common::short_instruction([0.0, 0.0], true);
        instruction.task = task.into();
        let response = Response {
            trace: Some(vec![Point { x, y }]),
            actions: Vec::new(),
        };
        let image = common::two_squares(red, blue);
        examples.push(model.example(image, &instruction, &response).unwrap());
    }
    let loss = |m: &ImageBc| f64::from(m.loss_of(&examples).unwrap().to_scalar::<f32>().unwrap());
    let grads = model.loss_of(&examples).unwrap().backward().unwrap();
    let mut checked = 0;
    for (name, var) in model.named_trainable_vars() {
        if !name.starts_with("head.") {
            continue;
        }
        let g: Vec<f32> = grads
            .get(var.as_tensor())
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        let values: Vec<f32> = var.as_tensor().flatten_all().unwrap().to_vec1().unwrap();
        // The component with the largest gradient, nudged both ways.
        let i = (0..g.len())
            .max_by(|a, b| g[*a].abs().total_cmp(&g[*b].abs()))
            .unwrap();
        if g[i].abs() < 1e-3 {
            continue;
        }
        let set = |v: f32| {
            let mut w = values.clone();
            w[i] = v;
            let t = candle_core::Tensor::from_vec(
                w,
                var.as_tensor().shape(),
                &candle_core::Device::Cpu,
            );
            var.set(&t.unwrap()).unwrap();
        };
        let eps = 1e-2f32;
        set(values[i] + eps);
        let up = loss(&model);
        set(values[i] - eps);
        let down = loss(&model);
        set(values[i]);
        let fd = (up - down) / (2.0 * f64::from(eps));
        let rel = (fd - f64::from(g[i])).abs() / fd.abs().max(1e-3);
        assert!(rel < 1e-2, "{name}[{i}]: autograd {} against {fd}", g[i]);
        checked += 1;
    }
    // The keys, values, both query parts, the FiLM and the MLP.
    assert!(checked >= 10, "{checked} weights checked");
}
