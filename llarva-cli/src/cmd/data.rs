//! `llarva data`: validate annotation files and LeRobot datasets
//! ([`llarva_bridge::dataset::check_path`]) and import LeRobot datasets as records
//! ([`llarva_lerobot::import::import`]); this module parses the flags, shows progress and
//! prints the libraries' reports.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Context;
use clap::Subcommand;
use llarva_lerobot::import::{ImportEvent, ImportOptions};

/// The `data` subcommands.
#[derive(Debug, Subcommand)]
pub enum DataCommand {
    /// Validate every record of an annotation file (JSON array or JSON Lines), or of a LeRobot
    /// dataset folder (its frames mapped to records as `import` maps them).
    ///
    /// Prints `N ok, M failed`, then one line per failed record: index, id, byte offset in the
    /// failing text, and the reason. Exits with 1 when any record fails, 2 when the file cannot
    /// be read at all.
    Check {
        /// The annotation file, or a LeRobot dataset: a folder with meta/info.json, or
        /// `lerobot:DIR[#camera=KEY,steps=N]` as --data takes it.
        file: PathBuf,
        /// Print a machine-readable JSON report instead.
        #[arg(long)]
        json: bool,
        /// Also decode each record's image under this folder and check that the trace lies
        /// inside it.
        #[arg(long, value_name = "DIR")]
        image_root: Option<PathBuf>,
    },
    /// Write LLARVA records (OUT/annotations.json and the frames) from a LeRobot dataset,
    /// v3.0 or v2.1 in image mode, atomically (docs/datasets.md gives the mapping).
    Import {
        /// The dataset's format.
        #[arg(value_parser = ["lerobot"])]
        format: String,
        /// The dataset folder.
        dir: PathBuf,
        /// The output folder, new or empty.
        #[arg(long)]
        out: PathBuf,
        /// The camera's feature key (default: the first image feature of meta/info.json).
        #[arg(long, value_name = "KEY")]
        camera: Option<String>,
        /// The robot the instructions name (default: the dataset's robot_type).
        #[arg(long)]
        robot: Option<String>,
        /// The control mode the instructions name (default: "absolute joint position").
        #[arg(long)]
        control: Option<String>,
        /// States in each instruction's history (h).
        #[arg(long, default_value_t = 5)]
        history: usize,
        /// Actions in each answer (n).
        #[arg(long, default_value_t = 1)]
        steps: usize,
        /// Print a JSON summary instead of text.
        #[arg(long)]
        json: bool,
    },
}

/// Runs a `data` subcommand.
pub fn run(command: DataCommand) -> anyhow::Result<ExitCode> {
    match command {
        DataCommand::Check {
            file,
            json,
            image_root,
        } => {
            let report = llarva_bridge::dataset::check_path(&file, image_root.as_deref())?;
            crate::cmd::output::print(|out| report.write(out, json))
                .context("writing the report")?;
            Ok(ExitCode::from(u8::from(report.failed > 0)))
        }
        DataCommand::Import {
            dir,
            out,
            camera,
            robot,
            control,
            history,
            steps,
            json,
            ..
        } => {
            let options = ImportOptions {
                camera,
                robot,
                control,
                history,
                steps,
            };
            let bar = crate::cmd::sim_args::progress(0, "import", json);
            let summary =
                llarva_bridge::dataset::import_lerobot(&dir, &out, &options, |ev| match ev {
                    ImportEvent::Started { frames, .. } => bar.set_length(frames as u64),
                    ImportEvent::Episode { frames, .. } => bar.inc(frames as u64),
                });
            bar.finish_and_clear();
            let summary = summary?;
            crate::cmd::output::print(|o| summary.write(o, json)).context("writing the summary")?;
            Ok(ExitCode::SUCCESS)
        }
    }
}
