//! `llarva data`: validate annotation files.

use std::path::{Path, PathBuf};
use std::process::ExitCode;

use anyhow::Context;
use clap::Subcommand;
use llarva_prompt::{read_dataset, ImageSize, PromptError, Sample};
use serde::Serialize;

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

/// One failed record in the report.
#[derive(Debug, Serialize)]
struct Failure {
    /// Position of the record in the file, from 0.
    index: usize,
    /// The record's id as written (`?` when it has none).
    id: String,
    /// Byte offset where the record starts in the file.
    file_offset: Option<usize>,
    /// Byte offset of the fault inside the failing text, for parse errors.
    offset: Option<usize>,
    /// Why it failed.
    reason: String,
}

#[derive(Debug, Serialize)]
struct Report {
    file: PathBuf,
    records: usize,
    ok: usize,
    failed: usize,
    failures: Vec<Failure>,
}

fn check(file: &Path, json: bool, image_root: Option<&Path>) -> anyhow::Result<ExitCode> {
    let samples = read_dataset(file)?;
    let mut failures = Vec::new();
    for (index, sample) in samples.iter().enumerate() {
        let result = match sample {
            Ok(sample) => match image_root {
                Some(root) => check_image(sample, root).map_err(|reason| Failure {
                    index,
                    id: sample.id.to_string(),
                    file_offset: None,
                    offset: None,
                    reason,
                }),
                None => Ok(()),
            },
            Err(err) => Err(failure(index, err)),
        };
        if let Err(failure) = result {
            failures.push(failure);
        }
    }
    let report = Report {
        file: file.to_path_buf(),
        records: samples.len(),
        ok: samples.len() - failures.len(),
        failed: failures.len(),
        failures,
    };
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

fn failure(index: usize, err: &PromptError) -> Failure {
    match err {
        PromptError::Record {
            index,
            id,
            file_offset,
            source,
        } => Failure {
            index: *index,
            id: id.clone(),
            file_offset: *file_offset,
            offset: source.offset(),
            reason: source.to_string(),
        },
        other => Failure {
            index,
            id: "?".into(),
            file_offset: None,
            offset: other.offset(),
            reason: other.to_string(),
        },
    }
}

/// Checks that the sample's image exists under `root` and that its trace lies inside it.
fn check_image(sample: &Sample, root: &Path) -> Result<(), String> {
    let Some(relative) = &sample.image else {
        return Ok(());
    };
    // Confined to the root (a leading `/` is the root), as every reader of a dataset does.
    let path = llarva_prompt::resolve_image(root, relative).map_err(|e| e.to_string())?;
    // Decode in full: a dataset with a truncated frame should fail here, not mid-training.
    let image = llarva_model::read_rgb(&path).map_err(|e| e.to_string())?;
    let size = ImageSize {
        width: image.width(),
        height: image.height(),
    };
    match &sample.response {
        Some(response) => response
            .check(&sample.instruction, Some(size))
            .map_err(|e| format!("{e} ({})", path.display())),
        None => Ok(()),
    }
}
