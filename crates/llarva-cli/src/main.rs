//! `llarva`: the LLARVA command line.
//!
//! A thin composition of the workspace's libraries: it parses arguments, calls them, and
//! reports. It holds no grammar, physics or model code of its own beyond the adapters between
//! the crates (simulated episodes to dataset records).

use std::process::ExitCode;

use clap::{Parser, Subcommand};

mod bench;
mod data;
mod dataset;
mod demos;
mod eval;
mod image_input;
mod output;
mod predict;
mod sim_args;

/// LLARVA: a vision-action instruction-tuned robot model, on a laptop.
#[derive(Debug, Parser)]
#[command(name = "llarva", version, about, long_about = None)]
struct Cli {
    /// More log output on stderr (-v info, -vv debug, -vvv trace); RUST_LOG overrides.
    #[arg(short, long, action = clap::ArgAction::Count, global = true)]
    verbose: u8,
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Work with annotation files (LLaVA conversation records).
    Data {
        #[command(subcommand)]
        command: data::DataCommand,
    },
    /// Predict the visual trace and the next actions for one camera image.
    Predict(predict::PredictArgs),
    /// Record scripted-expert demonstrations in the simulator and write a LLaVA dataset.
    Demos(demos::DemosArgs),
    /// Evaluate a policy in the simulator: success rate per task, mean ± std over seeds.
    Eval(eval::EvalArgs),
    /// Measure this machine on the default model: training, predict latency, decoding.
    Bench(bench::BenchArgs),
    /// Work with evaluation reports.
    Report {
        #[command(subcommand)]
        command: ReportCommand,
    },
}

#[derive(Debug, Subcommand)]
enum ReportCommand {
    /// Join the reports of `llarva eval --shard i/n` runs into one table.
    Merge(eval::MergeArgs),
}

fn init_logging(verbose: u8) {
    let level = match verbose {
        0 => "warn",
        1 => "info",
        2 => "debug",
        _ => "trace",
    };
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new(level));
    tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .with_target(false)
        .init();
}

/// Thread settings for candle 0.11 on small machines, before any other thread exists; a
/// variable the user set is kept.
/// - `RAYON_NUM_THREADS`: without it candle asks `num_cpus` for the physical cores at every
///   matmul, which reads `/proc/cpuinfo` each time (a third of a token's decoding time here).
///   Set to the same count, once.
/// - `CANDLE_NUM_THREADS=1` with two cores or fewer: candle runs elementwise ops on its own
///   spinning thread pool beside the matmuls' rayon threads; when other work shares the
///   machine the two fight for the CPUs (training measured up to 2x slower). On an idle
///   machine this setting costs training about 5%. Matmuls still use every core.
fn tune_threads() {
    if std::env::var_os("RAYON_NUM_THREADS").is_none() {
        let threads = candle_core::utils::get_num_threads();
        std::env::set_var("RAYON_NUM_THREADS", threads.to_string());
    }
    let few = std::thread::available_parallelism().map_or(true, |n| n.get() <= 2);
    if few && std::env::var_os("CANDLE_NUM_THREADS").is_none() {
        std::env::set_var("CANDLE_NUM_THREADS", "1");
    }
}

fn main() -> ExitCode {
    tune_threads();
    let cli = Cli::parse();
    init_logging(cli.verbose);
    let result = match cli.command {
        Command::Data { command } => data::run(command),
        Command::Predict(args) => predict::run(args).map(|()| ExitCode::SUCCESS),
        Command::Demos(args) => demos::run(args).map(|()| ExitCode::SUCCESS),
        Command::Eval(args) => eval::run(args).map(|()| ExitCode::SUCCESS),
        Command::Bench(args) => bench::run(args).map(|()| ExitCode::SUCCESS),
        Command::Report {
            command: ReportCommand::Merge(args),
        } => eval::merge(args).map(|()| ExitCode::SUCCESS),
    };
    match result {
        Ok(code) => code,
        Err(err) => {
            // One sentence per cause, no backtrace.
            eprintln!("error: {err}");
            for cause in err.chain().skip(1) {
                eprintln!("  caused by: {cause}");
            }
            ExitCode::from(2)
        }
    }
}
