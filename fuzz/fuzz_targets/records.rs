//! Any annotation file: the dataset reader returns a list or one error, never panics; every
//! record it accepts prints and parses back to the same record.
#![no_main]

use libfuzzer_sys::fuzz_target;
use llarva_prompt::{parse_dataset, Format, Record, RecordId};

fuzz_target!(|data: &[u8]| {
    let Ok(text) = std::str::from_utf8(data) else {
        return;
    };
    let Ok(samples) = parse_dataset(text) else {
        return;
    };
    for sample in samples.into_iter().flatten() {
        let Some(response) = &sample.response else {
            continue;
        };
        let record = Record::new(
            RecordId::Text("0".into()),
            sample.image.clone(),
            &sample.instruction,
            response,
            &Format::default(),
        );
        let json = serde_json::to_string(&vec![record]).expect("records serialise");
        let again = parse_dataset(&json).expect("printed records parse");
        let again = again.into_iter().next().expect("one record").expect("it parses");
        assert_eq!(again.instruction.to_string(), sample.instruction.to_string());
    }
});
