//! `llarva`: the LLARVA command line.
//!
//! A thin composition of the workspace's libraries: it parses arguments, calls them, and
//! reports. Today it checks datasets; prediction, training and simulated evaluation join as
//! their crates land.

use std::process::ExitCode;

use clap::{Parser, Subcommand};

mod data;
mod image_input;
mod output;

/// LLARVA: a vision-action instruction-tuned robot model, on a laptop.
#[derive(Debug, Parser)]
#[command(name = "llarva", version, about, long_about = None)]
struct Cli {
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
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Data { command } => data::run(command),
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
