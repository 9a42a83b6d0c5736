//! The grammar tokenizer round-trips every canonical instruction and answer; other
//! `tokenizer.json` files load as they are.
#![allow(clippy::unwrap_used)]

use llarva_model::Tokenizer;
use llarva_prompt::{AnswerOrder, ControlPhrase, Format, Instruction, Point, Response};
use proptest::prelude::*;

fn value() -> impl Strategy<Value = f64> {
    (-3000i32..3000).prop_map(|v| f64::from(v) / 1000.0)
}

fn instruction() -> impl Strategy<Value = Instruction> {
    let control = prop_oneof![
        Just(ControlPhrase::JointVelocity),
        Just(ControlPhrase::DeltaJointPosition),
        Just(ControlPhrase::AbsoluteEndEffector),
        Just(ControlPhrase::EndEffectorKeyframe),
        "[a-z]{1,8}( [a-z]{1,8})?".prop_map(|t: String| ControlPhrase::from_text(&t)),
    ];
    (
        "[A-Z][a-zA-Z0-9]{0,6}",
        control,
        "[a-z]{1,8}( [a-z]{1,8}){0,4}",
        proptest::collection::vec(proptest::collection::vec(value(), 3), 0..5),
        proptest::option::of(1usize..20),
        any::<bool>(),
    )
        .prop_map(
            |(robot, control, task, history, horizon, ask_trace)| Instruction {
                robot,
                control,
                task,
                history,
                horizon,
                ask_trace,
            },
        )
}

fn response() -> impl Strategy<Value = Response> {
    (
        proptest::option::of(proptest::collection::vec(
            (0i32..1000, 0i32..1000).prop_map(|(x, y)| Point { x, y }),
            1..20,
        )),
        proptest::collection::vec(proptest::collection::vec(value(), 8), 1..4),
    )
        .prop_map(|(trace, actions)| Response { trace, actions })
}

fn format() -> impl Strategy<Value = Format> {
    (
        0u8..=4,
        prop_oneof![
            Just(AnswerOrder::TraceFirst),
            Just(AnswerOrder::ActionsFirst)
        ],
    )
        .prop_map(|(decimals, order)| Format { decimals, order })
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(64))]

    #[test]
    fn instructions_round_trip(instruction in instruction(), format in format()) {
        let tok = Tokenizer::grammar().unwrap();
        let text = format!("<image>\n{}\n", instruction.to_text(&format));
        let ids = tok.encode(&text).unwrap();
        prop_assert_eq!(tok.decode(&ids).unwrap(), text);
        prop_assert_eq!(ids.iter().filter(|&&i| i == llarva_model::IMAGE_ID).count(), 1);
        prop_assert!(!ids.contains(&llarva_model::UNK_ID));
    }

    #[test]
    fn answers_round_trip(response in response(), format in format()) {
        let tok = Tokenizer::grammar().unwrap();
        let text = response.to_text(&format);
        let ids = tok.encode(&text).unwrap();
        prop_assert_eq!(tok.decode(&ids).unwrap(), text);
        prop_assert!(!ids.contains(&llarva_model::UNK_ID));
    }
}

#[test]
fn numbers_on_the_grid_are_one_or_two_tokens() {
    let tok = Tokenizer::grammar().unwrap();
    for pixel in ["0", "7", "64", "127", "999"] {
        assert_eq!(tok.encode(pixel).unwrap().len(), 1, "{pixel}");
    }
    for value in ["0.0", "-0.785", "1.5", "-9.999", "0.065"] {
        assert_eq!(tok.encode(value).unwrap().len(), 2, "{value}");
    }
    // Four decimals (the release's grid) take three.
    assert_eq!(tok.encode("-0.7854").unwrap().len(), 3);
    let answer = "The trajectory: [[64, 90], [66, 88]]. The next action step: [0.01, -0.02]";
    let ids = tok.encode(answer).unwrap();
    assert!(ids.len() <= 24, "{} tokens", ids.len());
}

#[test]
fn saved_tokenizer_json_loads_back_identically() {
    let tok = Tokenizer::grammar().unwrap();
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("tokenizer.json");
    std::fs::write(&path, tok.to_json().unwrap()).unwrap();
    let back = Tokenizer::from_file(&path).unwrap();
    let text = Instruction::example().to_string();
    assert_eq!(back.encode(&text).unwrap(), tok.encode(&text).unwrap());
    assert_eq!(back.vocab_size(), tok.vocab_size());
}

/// A Llama-style (SentencePiece BPE, byte fallback, Metaspace) tokenizer.json, as LLaVA and
/// Vicuna ship it, cut down to a handful of tokens.
const LLAMA_STYLE: &str = r#"{
  "version": "1.0", "truncation": null, "padding": null,
  "added_tokens": [
    {"id": 0, "content": "<unk>", "single_word": false, "lstrip": false, "rstrip": false, "normalized": false, "special": true},
    {"id": 1, "content": "<s>", "single_word": false, "lstrip": false, "rstrip": false, "normalized": false, "special": true},
    {"id": 2, "content": "</s>", "single_word": false, "lstrip": false, "rstrip": false, "normalized": false, "special": true},
    {"id": 12, "content": "<image>", "single_word": false, "lstrip": false, "rstrip": false, "normalized": false, "special": true}
  ],
  "normalizer": {"type": "Sequence", "normalizers": [
    {"type": "Prepend", "prepend": "\u2581"},
    {"type": "Replace", "pattern": {"String": " "}, "content": "\u2581"}]},
  "pre_tokenizer": null,
  "post_processor": null,
  "decoder": {"type": "Sequence", "decoders": [
    {"type": "Replace", "pattern": {"String": "\u2581"}, "content": " "},
    {"type": "ByteFallback"}, {"type": "Fuse"}, {"type": "Strip", "content": " ", "start": 1, "stop": 0}]},
  "model": {"type": "BPE", "dropout": null, "unk_token": "<unk>", "continuing_subword_prefix": null,
    "end_of_word_suffix": null, "fuse_unk": true, "byte_fallback": true,
    "vocab": {"<unk>": 0, "<s>": 1, "</s>": 2, "<0x0A>": 3, "\u2581": 4, "h": 5, "i": 6, "\u2581h": 7, "\u2581hi": 8, "t": 9, "\u2581t": 10, "\u2581hit": 11},
    "merges": ["\u2581 h", "\u2581h i", "\u2581hi t"]}
}"#;

#[test]
fn llama_style_tokenizer_json_loads_as_is() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("tokenizer.json");
    std::fs::write(&path, LLAMA_STYLE).unwrap();
    let tok = Tokenizer::from_file(&path).unwrap();
    let ids = tok.encode("hi hit").unwrap();
    assert_eq!(ids, vec![8, 11]);
    assert_eq!(tok.decode(&ids).unwrap(), "hi hit");
    // Constrained decoding sees the space that SentencePiece's marker stands for.
    assert_eq!(tok.surfaces()[11], " hit");
    assert_eq!(tok.surfaces()[3], "\n");
    assert_eq!(tok.encode("<image>").unwrap().last(), Some(&12));
}

#[test]
fn a_broken_tokenizer_file_names_itself() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("tokenizer.json");
    std::fs::write(&path, "{not json").unwrap();
    let err = Tokenizer::from_file(&path).unwrap_err().to_string();
    assert!(err.contains("tokenizer.json"), "{err}");
}

#[test]
fn colour_and_task_words_are_single_tokens() {
    // The model must tie a named colour to a place in the image: each colour is one token
    // (one embedding), with or without its leading space, not a run of letters.
    let tok = Tokenizer::grammar().unwrap();
    for word in [
        "red", "maroon", "lime", "navy", "yellow", "cyan", "magenta", "silver", "gray", "orange",
        "olive", "purple", "teal", "azure", "violet", "rose", "black", "white", "sphere",
        "platform", "handle",
    ] {
        assert_eq!(tok.encode(word).unwrap().len(), 1, "{word}");
        assert_eq!(tok.encode(&format!(" {word}")).unwrap().len(), 1, " {word}");
    }
    let task = "touch the magenta ball with the gripper";
    let ids = tok.encode(task).unwrap();
    assert_eq!(tok.decode(&ids).unwrap(), task);
    assert_eq!(ids.len(), 7, "{ids:?}");
}
