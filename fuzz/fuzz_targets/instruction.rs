//! Any text: the instruction parser returns, never panics; what parses prints and re-parses to
//! the same value.
#![no_main]

use libfuzzer_sys::fuzz_target;
use llarva_prompt::Instruction;

fuzz_target!(|data: &[u8]| {
    let Ok(text) = std::str::from_utf8(data) else {
        return;
    };
    if let Ok(instruction) = Instruction::parse(text) {
        let printed = instruction.to_string();
        let again = Instruction::parse(&printed).expect("printed instructions parse");
        // Printing rounds to 4 decimals, so compare the printed forms.
        assert_eq!(again.to_string(), printed);
    }
});
