//! Validating a LLaVA dataset on disk, as `llarva data check` does: every record parsed by
//! the grammar of llarva-prompt and, where asked, its image decoded by llarva-model's reader
//! and its trace checked against the image's size. The check needs both crates, so it is here.

use std::path::{Path, PathBuf};

use llarva_prompt::{read_dataset, ImageSize, PromptError, Sample};
use serde::Serialize;

/// One failed record of a [`DatasetReport`].
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
pub struct RecordFailure {
    /// Position of the record in the file, from 0.
    pub index: usize,
    /// The record's id as written (`?` when it has none).
    pub id: String,
    /// Byte offset where the record starts in the file.
    pub file_offset: Option<usize>,
    /// Byte offset of the fault inside the failing text, for parse errors.
    pub offset: Option<usize>,
    /// Why it failed.
    pub reason: String,
}

/// What [`check_dataset`] found.
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
pub struct DatasetReport {
    /// The annotation file.
    pub file: PathBuf,
    /// Records in it.
    pub records: usize,
    /// Records that passed.
    pub ok: usize,
    /// Records that failed.
    pub failed: usize,
    /// The failures, in file order.
    pub failures: Vec<RecordFailure>,
}

/// Checks every record of the annotation file `file` (a JSON array or JSON Lines): that it
/// parses, and with `image_root` that its image exists under that folder, decodes in full,
/// and holds its trace.
///
/// # Errors
/// When the file cannot be read at all (a bad record is a [`RecordFailure`], not an error).
pub fn check_dataset(file: &Path, image_root: Option<&Path>) -> Result<DatasetReport, PromptError> {
    let samples = read_dataset(file)?;
    let mut failures = Vec::new();
    for (index, sample) in samples.iter().enumerate() {
        let result = match sample {
            Ok(sample) => match image_root {
                Some(root) => check_image(sample, root).map_err(|reason| RecordFailure {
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
    Ok(DatasetReport {
        file: file.to_path_buf(),
        records: samples.len(),
        ok: samples.len() - failures.len(),
        failed: failures.len(),
        failures,
    })
}

fn failure(index: usize, err: &PromptError) -> RecordFailure {
    match err {
        PromptError::Record {
            index,
            id,
            file_offset,
            source,
        } => RecordFailure {
            index: *index,
            id: id.clone(),
            file_offset: *file_offset,
            offset: source.offset(),
            reason: source.to_string(),
        },
        other => RecordFailure {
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
