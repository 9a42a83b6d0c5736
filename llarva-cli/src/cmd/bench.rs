//! `llarva bench`: measures this machine on the default model and prints a table, or a JSON
//! report with `--json`. The measurements are llarva-model's `bench` module, built with this
//! crate's `bench` feature; without it the command says how to build it.
use std::path::PathBuf;

use clap::Args;

/// Arguments of `llarva bench`.
#[derive(Debug, Args)]
pub struct BenchArgs {
    /// Also write the report as JSON: to FILE, or to stdout when no file is given (the table
    /// then goes to stderr).
    #[arg(long, value_name = "FILE", num_args = 0..=1, default_missing_value = "-")]
    pub json: Option<PathBuf>,
    /// Few iterations: a quick check that everything runs; the figures are rough.
    #[arg(long)]
    pub quick: bool,
    /// Positions per training sequence.
    #[arg(long, default_value_t = 256)]
    pub positions: usize,
    /// Sequences per training step.
    #[arg(long, default_value_t = 8)]
    pub batch: usize,
}

/// How to build the binary with `llarva bench`.
#[cfg(not(feature = "bench"))]
const BUILD_WITH_BENCH: &str = "cargo run --release -p llarva-cli --features bench -- bench";

/// Says how to build a binary that benchmarks (this one was built without the `bench`
/// feature).
///
/// # Errors
/// Always.
#[cfg(not(feature = "bench"))]
pub fn run(_args: BenchArgs) -> anyhow::Result<()> {
    anyhow::bail!("this llarva was built without the bench feature; run `{BUILD_WITH_BENCH}`")
}

/// Runs the benchmark.
///
/// # Errors
/// When a measurement fails or the JSON report cannot be written.
#[cfg(feature = "bench")]
pub fn run(args: BenchArgs) -> anyhow::Result<()> {
    use anyhow::Context;
    use llarva_model::bench::{self, BenchConfig};

    let config = BenchConfig {
        quick: args.quick,
        train_positions: args.positions,
        train_batch: args.batch,
        ..BenchConfig::default()
    };
    let started = std::time::Instant::now();
    let report = bench::run(&config, &mut |what| {
        eprintln!("[{:>5.1} s] {what}", started.elapsed().as_secs_f64());
    })
    .context("the benchmark failed")?;
    let table = report.table();
    let json = serde_json::to_string_pretty(&report)?;
    match args.json.as_deref() {
        Some(path) if path.as_os_str() == "-" => {
            eprint!("{table}");
            println!("{json}");
        }
        Some(path) => {
            std::fs::write(path, json + "\n")
                .with_context(|| format!("cannot write {}", path.display()))?;
            print!("{table}");
        }
        None => print!("{table}"),
    }
    Ok(())
}
