//! Constrained generation: a randomly initialised model always writes an answer that parses,
//! with the requested shape.
#![allow(clippy::unwrap_used)]
mod common;

use llarva_model::{DecodeThreads, GenerationConfig, ModelError, NormStats, Sampling};
use llarva_prompt::{AnswerOrder, AnswerShape, Format, ImageSize, Response, ResponsePrefix};

#[test]
fn random_models_always_write_valid_answers() {
    let image = ImageSize {
        width: 32,
        height: 24,
    };
    for seed in 0..3u64 {
        let model = common::micro_model(seed, false);
        let pixels = model
            .preprocess(&common::colour_image(seed as usize % 2, 32))
            .unwrap();
        let instruction = common::short_instruction([0.1, -0.2], true);
        let prompt = model.prompt_ids(&instruction).unwrap();
        for (steps, dim, trace, order, sampling) in [
            (1, 2, true, AnswerOrder::TraceFirst, Sampling::Greedy),
            (
                2,
                3,
                true,
                AnswerOrder::ActionsFirst,
                Sampling::TopP {
                    temperature: 1.0,
                    top_p: 0.9,
                },
            ),
            (
                1,
                8,
                false,
                AnswerOrder::TraceFirst,
                Sampling::TopP {
                    temperature: 2.0,
                    top_p: 1.0,
                },
            ),
        ] {
            let format = Format { decimals: 2, order };
            let mut shape = AnswerShape::new(steps, dim).with_format(format);
            if trace {
                shape = shape.with_trace(4, image);
            }
            let generation = GenerationConfig {
                sampling,
                seed,
                max_new_tokens: 4096,
                ..GenerationConfig::default()
            };
            let out = model
                .generate(&pixels, &prompt, shape, &generation)
                .unwrap();
            assert!(
                ResponsePrefix::is_answer(shape, &out.text),
                "{:?}",
                out.text
            );
            let response = Response::parse(&out.text).unwrap();
            assert_eq!(response.actions.len(), steps);
            assert!(response.actions.iter().all(|a| a.len() == dim));
            assert_eq!(response.trace.is_some(), trace);
            if let Some(points) = &response.trace {
                assert!(!points.is_empty() && points.len() <= 4);
                assert!(points.iter().all(|p| image.contains(*p)));
            }
            assert_eq!(out.prompt_positions, prompt.len() - 1 + 4);
        }
    }
}

#[test]
fn sampling_with_a_seed_is_reproducible() {
    let model = common::micro_model(5, false);
    let pixels = model.preprocess(&common::colour_image(0, 32)).unwrap();
    let prompt = model
        .prompt_ids(&common::short_instruction([0.0, 0.0], false))
        .unwrap();
    let shape = AnswerShape::new(1, 4);
    let generation = GenerationConfig {
        sampling: Sampling::TopP {
            temperature: 1.5,
            top_p: 0.95,
        },
        seed: 9,
        max_new_tokens: 4096,
        ..GenerationConfig::default()
    };
    let a = model
        .generate(&pixels, &prompt, shape, &generation)
        .unwrap();
    let b = model
        .generate(&pixels, &prompt, shape, &generation)
        .unwrap();
    assert_eq!(a, b);
}

#[test]
fn predict_returns_the_instruction_shape_and_undoes_normalisation() {
    let mut model = common::micro_model(6, false);
    let instruction = common::short_instruction([0.0, 1.0], true);
    let answer = model
        .predict(&common::colour_image(1, 32), &instruction)
        .unwrap();
    assert_eq!(answer.actions.len(), 1);
    assert_eq!(answer.actions[0].len(), 8);
    assert!(answer.trace.is_some());

    // With statistics, actions come back in the robot's units (here: mean 100, tiny spread),
    // and an unknown robot is a clear error.
    let mut far = llarva_prompt::Response::example();
    far.actions = vec![vec![100.0, 100.0, 100.0]];
    let mut farther = far.clone();
    farther.actions[0].iter_mut().for_each(|v| *v += 0.002);
    model.set_stats(Some(NormStats::from_samples([
        (&instruction, &far),
        (&instruction, &farther),
    ])));
    let answer = model
        .predict(&common::colour_image(1, 32), &instruction)
        .unwrap();
    assert_eq!(answer.actions[0].len(), 3);
    assert!(
        answer.actions[0].iter().all(|v| (v - 100.0).abs() < 10.0),
        "{answer:?}"
    );

    let mut other = instruction.clone();
    other.robot = "Sawyer".into();
    let err = model
        .predict(&common::colour_image(1, 32), &other)
        .unwrap_err();
    assert!(matches!(err, ModelError::MissingStats { .. }), "{err}");
    assert!(err.to_string().contains("Sawyer"));
}

#[test]
fn a_prompt_without_image_token_is_an_error() {
    let model = common::micro_model(7, false);
    let pixels = model.preprocess(&common::colour_image(0, 32)).unwrap();
    let ids = model.tokenizer().encode("no image here").unwrap();
    let err = model
        .generate(
            &pixels,
            &ids,
            AnswerShape::new(1, 1),
            &GenerationConfig::default(),
        )
        .unwrap_err();
    assert!(
        matches!(err, ModelError::ImageToken { found: 0, .. }),
        "{err}"
    );
}

#[test]
fn actions_first_answers_can_stop_after_the_actions() {
    let model = common::micro_model(8, false);
    let pixels = model.preprocess(&common::colour_image(1, 32)).unwrap();
    let prompt = model
        .prompt_ids(&common::short_instruction([0.3, 0.1], true))
        .unwrap();
    let format = Format {
        decimals: 2,
        order: AnswerOrder::ActionsFirst,
    };
    let shape = AnswerShape::new(2, 3)
        .with_trace(
            30,
            ImageSize {
                width: 32,
                height: 32,
            },
        )
        .with_format(format);
    let generation = GenerationConfig {
        stop_after_actions: true,
        ..GenerationConfig::default()
    };
    let short = model
        .generate(&pixels, &prompt, shape, &generation)
        .unwrap();
    let response = Response::parse(&short.text).unwrap();
    assert_eq!(response.trace, None, "{}", short.text);
    assert_eq!(response.actions.len(), 2);
    // The same tokens begin the full answer.
    let full = model
        .generate(&pixels, &prompt, shape, &GenerationConfig::default())
        .unwrap();
    assert!(full.tokens.starts_with(&short.tokens));
    assert!(full.text.contains("The trajectory: [["), "{}", full.text);
}

#[test]
fn the_model_can_be_shared_across_threads() {
    fn assert_send_sync<T: Send + Sync>(_: &T) {}
    let model = common::micro_model(9, false);
    assert_send_sync(&model);
    let instruction = common::short_instruction([0.0, 0.0], false);
    let answers: Vec<_> = std::thread::scope(|s| {
        let handles: Vec<_> = (0..2)
            .map(|i| {
                let (model, instruction) = (&model, &instruction);
                s.spawn(move || {
                    model
                        .predict(&common::colour_image(i, 32), instruction)
                        .unwrap()
                })
            })
            .collect();
        handles.into_iter().map(|h| h.join().unwrap()).collect()
    });
    assert!(answers.iter().all(|a| a.actions[0].len() == 8));
}

/// Decoding on two threads (the helper computing half the rows of each product: at
/// llarva-tiny's width every projection and the head are split) writes the answer that one
/// thread writes, token for token; clones share the helper, and each lets go of it alone.
#[test]
fn two_decoding_threads_write_the_answer_of_one() {
    let tokenizer = llarva_model::Tokenizer::grammar().unwrap();
    let config = llarva_model::LlarvaConfig::llarva_tiny(tokenizer.vocab_size());
    let mut model =
        llarva_model::Llarva::random(config, tokenizer, 7, false, &candle_core::Device::Cpu)
            .unwrap();
    assert_eq!(model.decode_threads(), DecodeThreads::One);
    let image = common::colour_image(0, 64);
    let mut instruction = llarva_prompt::Instruction::example();
    instruction.ask_trace = false;
    let pixels = model.preprocess(&image).unwrap();
    let prompt = model.prompt_ids(&instruction).unwrap();
    let size = ImageSize {
        width: 64,
        height: 64,
    };
    let shape = model.answer_shape(&instruction, size).unwrap();
    let generate = |model: &llarva_model::Llarva| {
        model
            .generate(&pixels, &prompt, shape, &GenerationConfig::default())
            .unwrap()
    };
    let one = generate(&model);
    model.set_decode_threads(DecodeThreads::Two);
    assert_eq!(model.decode_threads(), DecodeThreads::Two);
    let clone = model.clone();
    for _ in 0..3 {
        assert_eq!(generate(&clone), one);
    }
    model.set_decode_threads(DecodeThreads::One);
    assert_eq!(model.decode_threads(), DecodeThreads::One);
    assert_eq!(clone.decode_threads(), DecodeThreads::Two);
    assert_eq!(generate(&clone), one);
    assert_eq!(generate(&model), one);
}
