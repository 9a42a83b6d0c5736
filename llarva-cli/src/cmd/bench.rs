//! `llarva bench`: measures this machine on the default model and prints a table, or a JSON
//! report with `--json`. The measurements are llarva-model's `bench` module, built with this
//! crate's `bench` feature; without it the command says how to build it. `--train` measures
//! the training step of every model the project trains instead, with each PyTorch peer beside
//! it under `--torch PYTHON` (llarva-bridge's `bench::train`, same feature). `--sim` measures
//! the simulator (`llarva_bridge::bench::sim_report`), in any build, with MuJoCo beside it
//! when `--mujoco SCRIPT` names the peer.
use std::path::PathBuf;

use clap::Args;
use llarva_bridge::bench::{progress_to_stderr, sim_report};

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
    /// Measure the training step of every model the project trains instead, at the shipped
    /// shapes (keyframe U-Net, llarva-tiny whole and decoder alone, llarva-tiny-conv):
    /// samples/s, FLOPs from the shapes, share of the matmul peak.
    #[arg(long, conflicts_with = "sim")]
    pub train: bool,
    /// With --train: run each model's PyTorch peer with this Python (one with torch) in the
    /// same run, and print the ratio ours / theirs in samples/s.
    #[arg(long, value_name = "PYTHON", requires = "train")]
    pub torch: Option<PathBuf>,
    /// With --torch: the folder of the peer scripts (default: ../shared/bench beside the
    /// repository, then the repository's scripts/bench).
    #[arg(long, value_name = "DIR", requires = "torch")]
    pub peers: Option<PathBuf>,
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
    let mujoco = args.mujoco.as_deref().map(|s| (args.python.as_path(), s));
    let report = sim_report(args.quick, mujoco, &mut progress_to_stderr())?;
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

/// `llarva bench --train`: the report, then an error if a peer asked for did not run.
#[cfg(feature = "bench")]
fn run_train(args: &BenchArgs) -> anyhow::Result<()> {
    use llarva_bridge::bench::train::{self, TorchPeers, TrainBenchSettings};
    let torch =
        (args.torch.clone()).map(|python| TorchPeers::new(python, args.peers.clone(), args.quick));
    let settings = TrainBenchSettings::shipped(args.quick, torch)?;
    let report = train::run(&settings, &mut progress_to_stderr())?;
    let json = serde_json::to_string_pretty(&report)?;
    write_report(args, &report.table(), &json)?;
    report.check_peers()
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
    if args.train {
        return run_train(&args).context("the training benchmark failed");
    }
    let config = BenchConfig {
        quick: args.quick,
        train_positions: args.positions,
        train_batch: args.batch,
        ..BenchConfig::default()
    };
    let report = bench::run(&config, &mut progress_to_stderr()).context("the benchmark failed")?;
    write_report(
        &args,
        &report.table(),
        &serde_json::to_string_pretty(&report)?,
    )
}
