//! Which model folder a command uses: `--model`, else `$LLARVA_MODEL`, else the checkout's
//! `models/llarva-tiny`. Opening the folder (its default adapter, the adapter's
//! normalisation, the prompt settings) is the model crate's [`llarva_model::ModelFolder`];
//! the functions here keep the names the commands call.

use std::path::{Path, PathBuf};

use anyhow::bail;
use llarva_model::{AdapterChoice, Llarva, ModelFolder};

/// Loads the model in `model_dir` and applies the adapter in `adapter_dir`, with the
/// normalisation statistics the adapter was trained with ([`llarva_model::load_with_adapter`]).
///
/// # Errors
/// One sentence naming the folder at fault: missing, not a model, or an adapter of another
/// base.
pub fn load(model_dir: &Path, adapter_dir: Option<&Path>) -> anyhow::Result<Llarva> {
    Ok(llarva_model::load_with_adapter(
        model_dir,
        adapter_dir,
        &candle_core::Device::Cpu,
    )?)
}

/// Opens the model folder `--model` names (see [`resolve`]) with the adapter `--adapter`
/// names (a folder, the name of one under the model's `adapters/`, `none`, or by default the
/// one its `default_adapter` file names).
///
/// # Errors
/// As [`resolve`] and [`ModelFolder::open`].
pub fn open(model: Option<&Path>, adapter: Option<&Path>) -> anyhow::Result<ModelFolder> {
    let dir = resolve(model)?;
    Ok(ModelFolder::open(dir, AdapterChoice::from_arg(adapter))?)
}

/// The environment variable that names the default model folder.
pub const MODEL_ENV: &str = "LLARVA_MODEL";

/// Where the default model is looked for in a checkout of the repository.
pub fn checkout_model_dir() -> PathBuf {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../models/llarva-tiny");
    // `/repo/models/llarva-tiny` rather than `/repo/llarva-cli/../models/...` in
    // messages and reports, where the folder exists.
    std::fs::canonicalize(&dir).unwrap_or(dir)
}

/// The model folder to use: `--model` when given, else `$LLARVA_MODEL`, else the repository's
/// `models/llarva-tiny`.
///
/// # Errors
/// When none of them names a model folder, saying where it looked.
pub fn resolve(model: Option<&Path>) -> anyhow::Result<PathBuf> {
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

/// The adapter folder to apply on top of `model_dir`: `--adapter` when given (a folder, the
/// name of one under `model_dir/adapters/`, or `none`), else the model's default adapter
/// when its folder names one in [`llarva_model::DEFAULT_ADAPTER_FILE`], else none
/// ([`llarva_model::resolve_adapter`]).
///
/// # Errors
/// When the adapter named does not exist, or the default-adapter file names a missing folder.
pub fn resolve_adapter(
    model_dir: &Path,
    adapter: Option<&Path>,
) -> anyhow::Result<Option<PathBuf>> {
    Ok(llarva_model::resolve_adapter(
        model_dir,
        &AdapterChoice::from_arg(adapter),
    )?)
}
