//! Any set of evaluation reports (a JSON array of them): reading and merging return a report
//! or an error, never panic; a merged report prints its table and merges again.
#![no_main]

use libfuzzer_sys::fuzz_target;
use llarva_sim::{merge_with, EvalReport, MergeOptions};

fuzz_target!(|data: &[u8]| {
    let Ok(reports) = serde_json::from_slice::<Vec<EvalReport>>(data) else {
        return;
    };
    for allow_partial in [false, true] {
        if let Ok(merged) = merge_with(reports.clone(), MergeOptions { allow_partial }) {
            let _ = merged.table();
            let text = serde_json::to_string(&merged).expect("a report serialises");
            let back: EvalReport = serde_json::from_str(&text).expect("it reads back");
            assert!(merge_with([back], MergeOptions { allow_partial }).is_ok());
        }
    }
});
