//! The release's annotation files load in full; a file with planted faults reports exactly them.

use llarva_prompt::{read_dataset, ControlPhrase, PromptError};

fn data(name: &str) -> std::path::PathBuf {
    std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/data")
        .join(name)
}

#[test]
fn every_release_format_loads() {
    for name in [
        "rlbench_finetune.json",
        "rlbench_eval_questions.json",
        "oxe_with_trace.json",
        "paper_template.json",
    ] {
        let samples = read_dataset(data(name)).unwrap();
        assert_eq!(samples.len(), 2, "{name}");
        for sample in &samples {
            let sample = sample.as_ref().unwrap_or_else(|e| panic!("{name}: {e}"));
            assert_eq!(sample.instruction.history.len(), 5, "{name}");
        }
    }
}

#[test]
fn release_files_parse_to_the_expected_values() {
    let finetune = read_dataset(data("rlbench_finetune.json")).unwrap();
    let first = finetune[0].as_ref().unwrap();
    assert_eq!(first.image.as_deref(), Some("episode0/front_rgb/95.png"));
    assert_eq!(
        first.instruction.control,
        ControlPhrase::Other("joint".into())
    );
    assert_eq!(first.instruction.history[0], vec![0.0; 7]);
    let response = first.response.as_ref().unwrap();
    assert_eq!(response.trace, None);
    assert_eq!(response.actions[0].len(), 8);
    assert!(response.actions[0][2].is_sign_negative());

    let oxe = read_dataset(data("oxe_with_trace.json")).unwrap();
    let first = oxe[0].as_ref().unwrap();
    assert_eq!(first.instruction.robot, "WidowX");
    assert_eq!(first.instruction.control, ControlPhrase::DeltaEndEffector);
    assert_eq!(first.instruction.horizon, None);
    let response = first.response.as_ref().unwrap();
    assert_eq!(response.actions.len(), 8);
    assert_eq!(response.trace.as_ref().unwrap().len(), 55);

    let questions = read_dataset(data("rlbench_eval_questions.json")).unwrap();
    assert!(questions[0].as_ref().unwrap().response.is_none());
}

#[test]
fn planted_faults_are_reported_exactly() {
    let samples = read_dataset(data("broken.json")).unwrap();
    let failed: Vec<(usize, String)> = samples
        .iter()
        .filter_map(|s| match s {
            Err(PromptError::Record { index, id, .. }) => Some((*index, id.clone())),
            Err(other) => panic!("unexpected error {other}"),
            Ok(_) => None,
        })
        .collect();
    let expected = [
        (1, "garbage-1"),
        (3, "count-3"),
        (4, "shape-4"),
        (5, "history-5"),
        (7, "nan-7"),
    ];
    let expected: Vec<(usize, String)> =
        expected.iter().map(|(i, s)| (*i, s.to_string())).collect();
    assert_eq!(failed, expected);
    let root = |i: usize| samples[i].as_ref().unwrap_err().root().clone();
    assert!(matches!(root(1), PromptError::Parse { offset: 0, .. }));
    assert!(matches!(
        root(3),
        PromptError::ActionCount {
            expected: 2,
            found: 1
        }
    ));
    assert!(matches!(root(4), PromptError::MalformedRecord(_)));
    assert!(matches!(
        root(5),
        PromptError::HistoryLength {
            stated: 5,
            listed: 4
        }
    ));
    assert!(matches!(root(7), PromptError::NonFinite { .. }));
}
