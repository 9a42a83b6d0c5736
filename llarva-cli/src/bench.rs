//! `llarva bench`: measures this machine on the default model and prints a table, or a JSON
//! report with `--json`.
use std::path::PathBuf;

use anyhow::Context;
use clap::Args;
use llarva_model::bench::{self, BenchConfig};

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

/// Runs the benchmark.
pub fn run(args: BenchArgs) -> anyhow::Result<()> {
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
