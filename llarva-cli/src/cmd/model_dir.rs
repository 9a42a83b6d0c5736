//! The binary's default model folder: `--model`, else `$LLARVA_MODEL`, else the checkout's
//! `models/llarva-tiny`. The libraries take the folder they are given; this default depends on
//! where this binary was built, so it lives here.

use std::path::{Path, PathBuf};

use anyhow::bail;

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
