//! `llarva`: the LLARVA command line.
//!
//! A thin composition of the workspace's libraries: it parses arguments, calls them, shows
//! progress and prints. The bridges between the libraries (a model as a policy, episodes as
//! records) are the crate `llarva_bridge`; the commands are in `cmd/`.

use std::process::ExitCode;

use clap::{Parser, Subcommand};

mod cmd;

/// mimalloc keeps freed tensor buffers for reuse where glibc's malloc unmaps and remaps them
/// every training step (see the manifest's note).
#[global_allocator]
static ALLOCATOR: mimalloc::MiMalloc = mimalloc::MiMalloc;

use cmd::{bench, data, demos, eval, image_bc, keyframe, predict, train};

#[cfg(test)]
mod tests {
    #[test]
    fn backtraces_are_cut_from_messages() {
        let text =
            "sequence too long\n   0: candle_core::error::Error::bt\n             at x.rs:1\n";
        assert_eq!(super::without_backtrace(text), "sequence too long");
        assert_eq!(super::without_backtrace("a: b\nc"), "a: b\nc");
    }
}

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
    /// Check datasets (LLaVA records, LeRobot folders) and import LeRobot datasets as records.
    Data {
        #[command(subcommand)]
        command: data::DataCommand,
    },
    /// Predict the visual trace and the next actions for one camera image.
    Predict(predict::PredictArgs),
    /// Record scripted-expert demonstrations in the simulator and write a LLaVA dataset.
    Demos(demos::DemosArgs),
    /// Step 1: pre-train every weight of a new model on a mix of robots, control modes and tasks.
    Pretrain(train::PretrainArgs),
    /// Step 2: fine-tune a LoRA adapter on a pre-trained base for the downstream task(s).
    FineTune(train::FineTuneArgs),
    /// Train a vision encoder with a regression head: vision pre-training (`--trace-only`, for
    /// `pretrain --vision-init`) or the image-only behaviour-cloning baseline.
    ImageBc(image_bc::ImageBcArgs),
    /// Train the keyframe model (next-best-pose control) on the scripted expert's keyframes,
    /// rendered in the simulator.
    TrainKeyframes(keyframe::TrainKeyframesArgs),
    /// Evaluate a policy in the simulator: success rate per task, mean ± std over seeds.
    Eval(eval::EvalArgs),
    /// Measure this machine: the default model, or every model's training step (--train),
    /// both with `--features bench`; or the simulator (--sim).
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

/// `text` up to the first line of a backtrace (`   0: ...`).
fn without_backtrace(text: &str) -> String {
    let mut kept = Vec::new();
    for line in text.lines() {
        let trimmed = line.trim_start();
        let frame = trimmed
            .split_once(": ")
            .is_some_and(|(n, _)| !n.is_empty() && n.chars().all(|c| c.is_ascii_digit()));
        if frame && line.starts_with(' ') {
            break;
        }
        kept.push(line);
    }
    kept.join("\n").trim_end().to_string()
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
    llarva_nn::ignore_file_size_signal();
    let cli = Cli::parse();
    init_logging(cli.verbose);
    let result = match cli.command {
        Command::Data { command } => data::run(command),
        Command::Predict(args) => predict::run(args).map(|()| ExitCode::SUCCESS),
        Command::Demos(args) => demos::run(args).map(|()| ExitCode::SUCCESS),
        Command::Pretrain(args) => train::pretrain(args).map(|()| ExitCode::SUCCESS),
        Command::FineTune(args) => train::fine_tune(args).map(|()| ExitCode::SUCCESS),
        Command::ImageBc(args) => image_bc::run(args).map(|()| ExitCode::SUCCESS),
        Command::TrainKeyframes(args) => keyframe::run(args).map(|()| ExitCode::SUCCESS),
        Command::Eval(args) => eval::run(args).map(|()| ExitCode::SUCCESS),
        Command::Bench(args) => bench::run(args).map(|()| ExitCode::SUCCESS),
        Command::Report {
            command: ReportCommand::Merge(args),
        } => eval::merge(args).map(|()| ExitCode::SUCCESS),
    };
    match result {
        Ok(code) => code,
        Err(err) => {
            // One line per cause that says something new (errors that quote their source
            // are not repeated by it), no backtrace (candle appends one to its errors when
            // RUST_BACKTRACE is set), no newline inside a line.
            let line = |e: &dyn std::error::Error| {
                without_backtrace(&e.to_string())
                    .split_whitespace()
                    .collect::<Vec<_>>()
                    .join(" ")
            };
            let mut said = line(err.as_ref());
            eprintln!("error: {said}");
            for cause in err.chain().skip(1) {
                let text = line(cause);
                if !said.contains(&text) {
                    eprintln!("  caused by: {text}");
                    said.push_str(&text);
                }
            }
            ExitCode::from(2)
        }
    }
}
