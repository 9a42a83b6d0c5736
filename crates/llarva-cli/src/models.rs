//! Loading a model folder and an optional adapter folder, as every command that predicts does.

use std::path::Path;

use anyhow::{bail, Context};
use llarva_model::{Llarva, NormStats};

/// Loads the model in `model_dir` and applies the adapter in `adapter_dir`, with the
/// normalisation statistics the adapter was trained with when it carries them (fine-tuning
/// on a robot or control mode the base never saw adds statistics for it).
///
/// # Errors
/// One sentence naming the folder at fault: missing, not a model, or an adapter of another
/// base.
pub fn load(model_dir: &Path, adapter_dir: Option<&Path>) -> anyhow::Result<Llarva> {
    if !model_dir.is_dir() {
        bail!("model folder {} does not exist", model_dir.display());
    }
    let device = candle_core::Device::Cpu;
    let mut model = Llarva::load(model_dir, &device)
        .with_context(|| format!("cannot load the model in {}", model_dir.display()))?;
    if let Some(adapter) = adapter_dir {
        if !adapter.is_dir() {
            bail!("adapter folder {} does not exist", adapter.display());
        }
        model = model.with_adapter_from(adapter).with_context(|| {
            format!(
                "cannot apply the adapter in {} to the model in {}",
                adapter.display(),
                model_dir.display()
            )
        })?;
        let stats = adapter.join("normalization.json");
        if stats.is_file() {
            let stats = NormStats::from_file(&stats)
                .with_context(|| format!("cannot read {}", stats.display()))?;
            model.set_stats(Some(stats));
        }
    }
    Ok(model)
}

/// The environment variable that names the default model folder.
pub const MODEL_ENV: &str = "LLARVA_MODEL";

/// Where the default model is looked for in a checkout of the repository.
pub fn checkout_model_dir() -> std::path::PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../models/llarva-tiny")
}

/// The model folder to use: `--model` when given, else `$LLARVA_MODEL`, else the repository's
/// `models/llarva-tiny`.
///
/// # Errors
/// When none of them names a model folder, saying where it looked.
pub fn resolve(model: Option<&Path>) -> anyhow::Result<std::path::PathBuf> {
    if let Some(dir) = model {
        return Ok(dir.to_path_buf());
    }
    if let Some(dir) = std::env::var_os(MODEL_ENV) {
        return Ok(dir.into());
    }
    let shipped = checkout_model_dir();
    if shipped.join("config.json").is_file() {
        return Ok(shipped);
    }
    bail!(
        "no model given and no default model found (${MODEL_ENV} is not set and {} holds none); pass --model DIR, a folder with config.json, model.safetensors and tokenizer.json",
        shipped.display()
    )
}
