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
    let moved: f32 = (&before[name] - &after[name])
        .unwrap()
        .abs()
        .unwrap()
        .max_all()
        .unwrap()
        .to_scalar()
        .unwrap();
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
        Trainer::resume(&part_dir.path().join("last"), &candle_core::Device::Cpu).unwrap();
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
