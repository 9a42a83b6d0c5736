//! `llarva data`: validate annotation files ([`llarva_bridge::dataset::check_dataset`]) and
//! print the report.

use std::path::{Path, PathBuf};
use std::process::ExitCode;

use anyhow::Context;
use clap::Subcommand;

/// The `data` subcommands.
#[derive(Debug, Subcommand)]
pub enum DataCommand {
    /// Validate every record of an annotation file (JSON array or JSON Lines).
    ///
    /// Prints `N ok, M failed`, then one line per failed record: index, id, byte offset in the
    /// failing text, and the reason. Exits with 1 when any record fails, 2 when the file cannot
    /// be read at all.
    Check {
        /// The annotation file.
        file: PathBuf,
        /// Print a machine-readable JSON report instead.
        #[arg(long)]
        json: bool,
        /// Also decode each record's image under this folder and check that the trace lies
        /// inside it.
        #[arg(long, value_name = "DIR")]
        image_root: Option<PathBuf>,
    },
}

/// Runs a `data` subcommand.
pub fn run(command: DataCommand) -> anyhow::Result<ExitCode> {
    match command {
        DataCommand::Check {
            file,
            json,
            image_root,
        } => check(&file, json, image_root.as_deref()),
    }
}

fn check(file: &Path, json: bool, image_root: Option<&Path>) -> anyhow::Result<ExitCode> {
    let report = llarva_bridge::dataset::check_dataset(file, image_root)?;
    crate::cmd::output::print(|out| {
        if json {
            serde_json::to_writer_pretty(&mut *out, &report).map_err(std::io::Error::from)?;
            writeln!(out)
        } else {
            writeln!(out, "{} ok, {} failed", report.ok, report.failed)?;
            for f in &report.failures {
                // The reason of a parse error names the byte inside the failing text already.
                let at = f
                    .file_offset
                    .map_or_else(String::new, |o| format!(" (file byte {o})"));
                writeln!(out, "#{} id {}{at}: {}", f.index, f.id, f.reason)?;
            }
            Ok(())
        }
    })
    .context("writing the report")?;
    Ok(if report.failed == 0 {
        ExitCode::SUCCESS
    } else {
        ExitCode::from(1)
    })
}
