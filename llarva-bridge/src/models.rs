//! Which model folder a command uses: `--model`, else `$LLARVA_MODEL`, else the checkout's
//! `models/llarva-tiny`. Opening the folder (its default adapter, the adapter's
//! normalisation, the prompt settings) is the model crate's [`llarva_model::ModelFolder`].

use std::path::{Path, PathBuf};

use anyhow::bail;
use llarva_model::{AdapterChoice, DecodeThreads, ModelFolder};

/// Opens the model folder `--model` names (see [`resolve`]) with the adapter `--adapter`
/// names (a folder, the name of one under the model's `adapters/`, `none`, or by default the
/// one its `default_adapter` file names).
///
/// Decoding runs on two threads where the machine has a core to spare
/// ([`DecodeThreads::for_machine`]; the answers are the same).
///
/// # Errors
/// As [`resolve`] and [`ModelFolder::open`].
pub fn open(model: Option<&Path>, adapter: Option<&Path>) -> anyhow::Result<ModelFolder> {
    let dir = resolve(model)?;
    let mut folder = ModelFolder::open(dir, AdapterChoice::from_arg(adapter))?;
    folder
        .model
        .set_decode_threads(DecodeThreads::for_machine());
    Ok(folder)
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
