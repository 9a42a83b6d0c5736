//! `llarva bench`: measures this machine on the default model and prints a table, or a JSON
//! report with `--json`. The measurements are llarva-model's `bench` module, built with this
//! crate's `bench` feature; without it the command says how to build it. `llarva bench --sim`
//! measures the simulator instead (`llarva_sim::bench`), in any build, with MuJoCo beside it
//! when `--mujoco SCRIPT` names the peer.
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
    /// Measure the simulator instead of the model (needs no feature): physics steps/s per task
    /// scene, renders/s with and without shadows, control steps/s with and without rendering.
    #[arg(long)]
    pub sim: bool,
    /// With --sim: a Python script that prints MuJoCo's physics rate on a comparable scene as
    /// "N physics steps/s" (the project's peer is `../shared/bench/mujoco_panda_speed.py`,
    /// after `pip install mujoco`); it is run in the same session and the ratio printed.
    #[arg(long, value_name = "SCRIPT", requires = "sim")]
    pub mujoco: Option<PathBuf>,
    /// The Python that runs --mujoco's script (a virtual environment's, say).
    #[arg(
        long,
        value_name = "PYTHON",
        default_value = "python3",
        requires = "mujoco"
    )]
    pub python: PathBuf,
}

/// `llarva bench --sim`.
fn run_sim(args: &BenchArgs) -> anyhow::Result<()> {
    use anyhow::Context;
    let settings = if args.quick {
        llarva_sim::bench::BenchSettings::quick()
    } else {
        llarva_sim::bench::BenchSettings::default()
    };
    let started = std::time::Instant::now();
    let sim = llarva_sim::bench::run_bench(&settings, |what| {
        eprintln!("[{:>5.1} s] {what}", started.elapsed().as_secs_f64());
    })
    .context("the simulator benchmark failed")?;
    let mujoco = match &args.mujoco {
        Some(script) => {
            eprintln!(
                "[{:>5.1} s] MuJoCo: {} {}",
                started.elapsed().as_secs_f64(),
                args.python.display(),
                script.display()
            );
            Some(llarva_sim::bench::MujocoFigure::measure(
                &args.python,
                script,
                &sim,
            )?)
        }
        None => None,
    };
    let report = llarva_sim::bench::SimBenchReport { sim, mujoco };
    write_report(
        args,
        &report.table(),
        &serde_json::to_string_pretty(&report)?,
    )
}

/// Prints the table, and the JSON where `--json` asks.
fn write_report(args: &BenchArgs, table: &str, json: &str) -> anyhow::Result<()> {
    use anyhow::Context;
    match args.json.as_deref() {
        Some(path) if path.as_os_str() == "-" => {
            eprint!("{table}");
            println!("{json}");
        }
        Some(path) => {
            llarva_nn::write_atomic(path, format!("{json}\n").as_bytes())
                .with_context(|| format!("cannot write {}", path.display()))?;
            print!("{table}");
        }
        None => print!("{table}"),
    }
    Ok(())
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
pub fn run(args: BenchArgs) -> anyhow::Result<()> {
    if args.sim {
        return run_sim(&args);
    }
    anyhow::bail!(
        "this llarva was built without the bench feature; run `{BUILD_WITH_BENCH}` (or `llarva bench --sim` for the simulator)"
    )
}

/// Runs the benchmark.
///
/// # Errors
/// When a measurement fails or the JSON report cannot be written.
#[cfg(feature = "bench")]
pub fn run(args: BenchArgs) -> anyhow::Result<()> {
    use anyhow::Context;
    use llarva_model::bench::{self, BenchConfig};

    if args.sim {
        return run_sim(&args);
    }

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
    write_report(
        &args,
        &report.table(),
        &serde_json::to_string_pretty(&report)?,
    )
}
