//! Training: the loss falls by a large factor on a few dozen records; a frozen base stays
//! bit-identical under LoRA training; a seed makes a run reproducible.
#![allow(clippy::unwrap_used)]
mod common;

use llarva_model::{LoraConfig, LrSchedule, NormStats, TrainConfig, Trainer};

fn config(steps: usize, peak: f64) -> TrainConfig {
    TrainConfig {
        schedule: LrSchedule {
            peak,
            warmup_steps: 5,
            total_steps: steps,
            min_ratio: 0.1,
        },
        batch_size: 8,
        grad_accum: 2,
        max_grad_norm: Some(1.0),
        ..TrainConfig::default()
    }
}

#[test]
fn full_training_lowers_the_loss_by_a_large_factor() {
    let model = common::micro_model(40, true);
    let examples = common::synthetic_examples(&model, 32);
    let first = model.loss(&examples).unwrap().to_scalar::<f32>().unwrap();
    let before = model.base_tensors().unwrap();
    let dir = tempfile::tempdir().unwrap();
    let log = dir.path().join("metrics.jsonl");
    let mut train = config(120, 3e-3);
    eprintln!("full training: initial loss {first}");
    train.log = Some(log.clone());
    let mut trainer = Trainer::new(&model, train).unwrap();
    trainer.fit(&model, &examples, 30).unwrap();
    let last = model.loss(&examples).unwrap().to_scalar::<f32>().unwrap();
    assert!(last < first / 10.0, "loss went from {first} to {last}");
    // The snapshot taken before training is a copy: variables are updated in place.
    let name = "language_model.model.layers.0.self_attn.q_proj.weight";
    let after = model.base_tensors().unwrap();
    let moved = common::max_diff(&before[name], &after[name]);
    assert!(moved > 0.0);
    let lines = std::fs::read_to_string(&log).unwrap();
    assert_eq!(lines.lines().count(), trainer.steps());
    let first_line: serde_json::Value =
        serde_json::from_str(lines.lines().next().unwrap()).unwrap();
    assert!(first_line["loss"].as_f64().unwrap() > 0.0);
}

#[test]
fn lora_training_leaves_the_frozen_base_bit_identical() {
    let base = common::micro_model(41, false);
    let before = base.base_tensors().unwrap();
    // A random base has a weak head (RMSNorm caps the hidden state), so the adapter also
    // targets lm_head: "every Linear".
    let mut lora = LoraConfig::new(8, 16.0);
    lora.target_modules.push("lm_head".into());
    let model = base.with_new_adapter(lora, 42).unwrap();
    let examples = common::synthetic_examples(&model, 16);
    let first = model.loss(&examples).unwrap().to_scalar::<f32>().unwrap();
    let mut trainer = Trainer::new(&model, config(20, 1e-2)).unwrap();
    trainer.fit(&model, &examples, 10).unwrap();
    let last = model.loss(&examples).unwrap().to_scalar::<f32>().unwrap();
    assert!(last < first * 0.5, "LoRA loss went from {first} to {last}");
    let after = model.base_tensors().unwrap();
    assert_eq!(before.len(), after.len());
    for (name, t) in &before {
        let a: Vec<f32> = t.flatten_all().unwrap().to_vec1().unwrap();
        let b: Vec<f32> = after[name].flatten_all().unwrap().to_vec1().unwrap();
        // The projector is trained inside the adapter; its base copy stays as it was too.
        assert!(
            a.iter().zip(&b).all(|(x, y)| x.to_bits() == y.to_bits()),
            "{name} changed"
        );
    }
}

#[test]
fn a_seed_makes_training_reproducible() {
    let run = || {
        let model = common::micro_model(43, true);
        let examples = common::synthetic_examples(&model, 8);
        let mut trainer = Trainer::new(
            &model,
            TrainConfig {
                batch_size: 4,
                seed: 7,
                ..config(4, 1e-3)
            },
        )
        .unwrap();
        trainer.fit(&model, &examples, 2).unwrap()
    };
    let (a, b) = (run(), run());
    assert_eq!(a.len(), 4);
    assert_eq!(a, b);
}

#[test]
fn statistics_are_applied_to_training_text_and_saved() {
    let mut model = common::micro_model(44, true);
    let instruction = common::short_instruction([10.0, 20.0], false);
    let mut a = llarva_prompt::Response::example();
    a.trace = None;
    a.actions = vec![vec![5.0, 7.0]];
    let mut b = a.clone();
    b.actions = vec![vec![7.0, 7.0]];
    model.set_stats(Some(NormStats::from_samples([
        (&instruction, &a),
        (&instruction, &b),
    ])));
    let pixels = model.preprocess(&common::colour_image(0, 32)).unwrap();
    let example = model.example(pixels, &instruction, &b).unwrap();
    let text = model.tokenizer().decode(&example.answer).unwrap();
    // (7 - 6) / 1 = 1.0 and the constant dimension becomes 0.0; then end-of-sequence.
    assert_eq!(text, "The next action step: [1.0, 0.0]</s>");
    let dir = tempfile::tempdir().unwrap();
    model.save(dir.path()).unwrap();
    let back = llarva_model::Llarva::load(dir.path(), &candle_core::Device::Cpu).unwrap();
    assert_eq!(back.stats(), model.stats());
}

#[test]
fn resume_continues_the_same_loss_curve() {
    let examples_of = |model: &llarva_model::Llarva| -> Vec<llarva_model::TrainExample> {
        (0..8)
            .map(|i| {
                let instruction = common::short_instruction([i as f64 * 0.1, 0.0], false);
                let mut response = llarva_prompt::Response::example();
                response.trace = None;
                response.actions = vec![vec![0.25 * (i % 2) as f64, -0.5]];
                // Kept camera images: the default config augments them.
                model
                    .example_from_image(common::colour_image(i % 2, 40), &instruction, &response)
                    .unwrap()
            })
            .collect()
    };
    let train = |dir: &std::path::Path| TrainConfig {
        batch_size: 4,
        seed: 3,
        checkpoint_every: Some(2),
        checkpoint_dir: Some(dir.to_path_buf()),
        ..config(6, 2e-3)
    };
    assert!(train(std::path::Path::new("x")).augment.is_some());

    let full_dir = tempfile::tempdir().unwrap();
    let model = common::micro_model(50, true);
    let examples = examples_of(&model);
    let mut trainer = Trainer::new(&model, train(full_dir.path())).unwrap();
    let full = trainer.fit(&model, &examples, 3).unwrap();
    assert_eq!(full.len(), 6);

    let part_dir = tempfile::tempdir().unwrap();
    let model = common::micro_model(50, true);
    let mut trainer = Trainer::new(&model, train(part_dir.path())).unwrap();
    let first = trainer.fit(&model, &examples, 1).unwrap();
    assert_eq!(first, full[..2].to_vec());
    let (resumed, mut trainer) =
        llarva_model::resume_training(&part_dir.path().join("last"), &candle_core::Device::Cpu)
            .unwrap();
    assert_eq!(trainer.steps(), 2);
    let rest = trainer.fit(&resumed, &examples_of(&resumed), 3).unwrap();
    assert_eq!(rest, full[2..].to_vec());
}

#[test]
fn frozen_prefixes_keep_the_vision_tower_as_it_was() {
    let model = common::micro_model(43, true);
    let examples = common::synthetic_examples(&model, 8);
    let before = model.base_tensors().unwrap();
    let all = Trainer::new(&model, config(4, 3e-3))
        .unwrap()
        .parameter_count();
    let mut train = config(4, 3e-3);
    train.frozen = vec![llarva_model::VISION_TOWER.to_string()];
    let mut trainer = Trainer::new(&model, train).unwrap();
    let vision: usize = before
        .iter()
        .filter(|(name, _)| name.starts_with(llarva_model::VISION_TOWER))
        .map(|(_, t)| t.elem_count())
        .sum();
    assert!(vision > 0);
    assert_eq!(trainer.parameter_count(), all - vision);
    trainer.fit(&model, &examples, 4).unwrap();
    let after = model.base_tensors().unwrap();
    let mut moved = 0;
    for (name, t) in &before {
        let a: Vec<f32> = t.flatten_all().unwrap().to_vec1().unwrap();
        let b: Vec<f32> = after[name].flatten_all().unwrap().to_vec1().unwrap();
        let same = a.iter().zip(&b).all(|(x, y)| x.to_bits() == y.to_bits());
        if name.starts_with(llarva_model::VISION_TOWER) {
            assert!(same, "{name} changed although frozen");
        } else if !same {
            moved += 1;
        }
    }
    assert!(moved > 10, "only {moved} unfrozen tensors changed");

    // The trainer told the model: the backward pass stops before the tower, so its weights
    // get no gradient at all (nothing computed for them), while the projector's still do.
    let has_grad = |model: &llarva_model::Llarva, prefix: &str| {
        let grads = model.loss(&examples[..2]).unwrap().backward().unwrap();
        model
            .named_trainable_vars()
            .iter()
            .filter(|(name, _)| name.starts_with(prefix))
            .any(|(_, v)| grads.get(v.as_tensor()).is_some())
    };
    assert!(!has_grad(&model, llarva_model::VISION_TOWER));
    assert!(has_grad(&model, "multi_modal_projector."));
    model.set_vision_frozen(false);
    assert!(has_grad(&model, llarva_model::VISION_TOWER));

    // A prefix that names nothing is a typo, not a no-op; freezing everything leaves nothing.
    let mut typo = config(4, 3e-3);
    typo.frozen = vec!["vision_towr.".into()];
    let err = Trainer::new(&model, typo).unwrap_err().to_string();
    assert!(err.contains("vision_towr."), "{err}");
    let mut everything = config(4, 3e-3);
    everything.frozen = vec![String::new()];
    let err = Trainer::new(&model, everything).unwrap_err().to_string();
    assert!(err.contains("nothing to train"), "{err}");
}

/// Mean L1 pixel error of `model.point_at` over `cases`.
fn pointing_error(
    model: &llarva_model::Llarva,
    cases: &[(
        image::RgbImage,
        llarva_prompt::Grounding,
        llarva_prompt::Point,
    )],
) -> f64 {
    cases
        .iter()
        .map(|(image, q, at)| {
            let p = model.point_at(image, q).unwrap();
            f64::from((p.x - at.x).abs() + (p.y - at.y).abs())
        })
        .sum::<f64>()
        / cases.len() as f64
}

#[test]
fn with_the_pointing_loss_grounding_questions_teach_the_decoder_to_find_the_named_square() {
    use llarva_prompt::{Grounding, Point};
    let tokenizer = llarva_model::Tokenizer::grammar().unwrap();
    let mut model_config = llarva_model::LlarvaConfig::llarva_micro(tokenizer.vocab_size());
    model_config.pointing_weight = 1.0;
    let model =
        llarva_model::Llarva::random(model_config, tokenizer, 8, true, &candle_core::Device::Cpu)
            .unwrap();
    let spots = [(0u32, 0u32), (24, 0), (0, 24), (24, 24)];
    let mut cases = Vec::new();
    for &red in &spots {
        for &blue in spots.iter().filter(|s| **s != red) {
            for (name, (x, y)) in [("red square", red), ("blue square", blue)] {
                let at = Point {
                    x: x as i32 + 4,
                    y: y as i32 + 4,
                };
                cases.push((common::two_squares(red, blue), Grounding::new(name), at));
            }
        }
    }
    let examples: Vec<_> = cases
        .iter()
        .map(|(image, q, at)| model.grounding_example(image.clone(), q, *at).unwrap())
        .collect();
    // The answer is the point, one token per coordinate; the state after `[` points at the
    // square's patch (2x2 patches of 16 px).
    let answer = model.tokenizer().decode(&examples[0].answer).unwrap();
    assert_eq!(answer, format!("[{}, {}]</s>", cases[0].2.x, cases[0].2.y));
    let pointing = examples[0].pointing[0];
    assert_eq!((examples[0].pointing.len(), pointing.answer_token), (1, 1));
    let (x, y) = (cases[0].2.x as usize / 16, cases[0].2.y as usize / 16);
    assert_eq!(pointing.token(2), y * 2 + x);
    // A training-only target: the decoder writes the digits.
    assert_eq!(pointing.writes, 0);

    let before = pointing_error(&model, &cases);
    // Without the pointing loss this stays at chance for thousands of steps
    // (`examples/binding_probe`); with it, a few hundred suffice.
    let train = TrainConfig {
        schedule: LrSchedule {
            peak: 3e-3,
            warmup_steps: 20,
            total_steps: 600,
            min_ratio: 0.1,
        },
        batch_size: 8,
        ..TrainConfig::default()
    };
    let mut trainer = Trainer::new(&model, train).unwrap();
    let losses = trainer.fit(&model, &examples, 200).unwrap();
    let after = pointing_error(&model, &cases);
    eprintln!(
        "grounding with the pointing loss: mean L1 error {before:.1} px before, {after:.1} px after; loss {:.3} -> {:.3}",
        losses[0],
        losses[losses.len() - 1]
    );
    // Both squares are in every image: only the name says which one is meant (chance between
    // the two is 24 px).
    assert!(after < 2.0, "{before} -> {after}");
}
