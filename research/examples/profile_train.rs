//! Training steps of `llarva bench` (default kernels, 256 positions, batch 8) and nothing
//! else, for a profiler: `RAYON_NUM_THREADS=2 CANDLE_NUM_THREADS=1 perf record
//! target/release/examples/profile_train [decoder]` (`decoder`: the decoder alone).
#![allow(missing_docs)]

fn main() -> llarva_model::Result<()> {
    let config = llarva_model::bench::BenchConfig::default();
    let kernels = [llarva_model::Kernels::default()];
    let figures = if std::env::args().nth(1).as_deref() == Some("decoder") {
        llarva_model::bench::decoder_training(&config, &kernels, 1.0)?
    } else {
        llarva_model::bench::training(&config, &kernels, 1.0)?
    };
    for f in figures {
        eprintln!(
            "{:?}: {:.1} ms/step, {:.2} samples/s",
            f.kernels, f.step_ms, f.samples_per_s
        );
    }
    Ok(())
}
