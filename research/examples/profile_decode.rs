//! Runs the trace-first predict case of the bench repeatedly, for a profiler.
#![allow(missing_docs, clippy::unwrap_used)]

fn main() {
    let config = llarva_model::bench::BenchConfig::default();
    for _ in 0..3 {
        let f = llarva_model::bench::predict(
            &config,
            "trace_first",
            1,
            true,
            llarva_prompt::AnswerOrder::TraceFirst,
        )
        .unwrap();
        eprintln!("p50 {:.1} ms", f.p50_ms);
    }
}
