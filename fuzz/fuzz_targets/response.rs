//! Any text: the answer parser and the prefix automaton return, never panic; whatever the
//! automaton accepts as complete parses.
#![no_main]

use libfuzzer_sys::fuzz_target;
use llarva_prompt::{AnswerShape, ImageSize, Response, ResponsePrefix};

fuzz_target!(|data: &[u8]| {
    let Ok(text) = std::str::from_utf8(data) else {
        return;
    };
    if let Ok(response) = Response::parse(text) {
        let printed = response.to_string();
        let again = Response::parse(&printed).expect("printed answers parse");
        assert_eq!(again.to_string(), printed);
    }
    let image = ImageSize { width: 128, height: 128 };
    for shape in [
        AnswerShape::new(1, 8).with_trace(59, image),
        AnswerShape::new(2, 2),
    ] {
        if ResponsePrefix::is_answer(shape, text) {
            let parsed = Response::parse(text).expect("accepted answers parse");
            assert_eq!(parsed.actions.len(), shape.steps);
        }
    }
});
