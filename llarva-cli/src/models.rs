//! Loading a model folder and an optional adapter folder, as every command that predicts does.

use std::path::{Path, PathBuf};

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

/// The file in a model folder that names its default adapter: one line, the name of a folder
/// under the model's `adapters/` (the shipped model's says `rlbench`).
pub const DEFAULT_ADAPTER_FILE: &str = "default_adapter";

/// What `--adapter` says to use without an adapter.
pub const NO_ADAPTER: &str = "none";

/// The adapter folder to apply on top of `model_dir`: `--adapter` when given (a folder, the
/// name of one under `model_dir/adapters/`, or `none`), else the model's default adapter
/// when its folder names one in [`DEFAULT_ADAPTER_FILE`], else none.
///
/// # Errors
/// When the adapter named does not exist, or the default-adapter file names a missing folder.
pub fn resolve_adapter(
    model_dir: &Path,
    adapter: Option<&Path>,
) -> anyhow::Result<Option<PathBuf>> {
    match adapter {
        Some(given) if given.as_os_str() == NO_ADAPTER => Ok(None),
        Some(given) if given.is_dir() => Ok(Some(given.to_path_buf())),
        Some(given) => {
            let named = model_dir.join("adapters").join(given);
            if given.components().count() == 1 && named.is_dir() {
                return Ok(Some(named));
            }
            bail!(
                "adapter folder {} does not exist (nor does {})",
                given.display(),
                named.display()
            )
        }
        None => {
            let file = model_dir.join(DEFAULT_ADAPTER_FILE);
            if !file.is_file() {
                return Ok(None);
            }
            let text = std::fs::read_to_string(&file)
                .with_context(|| format!("cannot read {}", file.display()))?;
            let name = text.trim();
            let dir = model_dir.join("adapters").join(name);
            if name.is_empty() || !dir.is_dir() {
                bail!(
                    "{} names the default adapter {name:?}, but {} is not a folder (pass --adapter DIR, or --adapter none for the bare model)",
                    file.display(),
                    dir.display()
                );
            }
            Ok(Some(dir))
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn adapters_resolve_by_folder_name_default_and_none() {
        let dir = tempfile::tempdir().unwrap_or_else(|e| panic!("{e}"));
        let model = dir.path();
        let named = model.join("adapters/rlbench");
        std::fs::create_dir_all(&named).unwrap_or_else(|e| panic!("{e}"));
        let resolve = |a: Option<&str>| resolve_adapter(model, a.map(Path::new));
        // No default file: no adapter.
        assert_eq!(resolve(None).ok(), Some(None));
        std::fs::write(model.join(DEFAULT_ADAPTER_FILE), "rlbench\n")
            .unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(resolve(None).ok(), Some(Some(named.clone())));
        assert_eq!(resolve(Some("none")).ok(), Some(None));
        assert_eq!(resolve(Some("rlbench")).ok(), Some(Some(named.clone())));
        let full = named.display().to_string();
        assert_eq!(resolve(Some(&full)).ok(), Some(Some(named.clone())));
        let missing = resolve(Some("chunks")).err().map(|e| e.to_string());
        assert!(missing.is_some_and(|m| m.contains("chunks")));
        std::fs::write(model.join(DEFAULT_ADAPTER_FILE), "gone").unwrap_or_else(|e| panic!("{e}"));
        let broken = resolve(None).err().map(|e| e.to_string());
        assert!(broken.is_some_and(|m| m.contains("default_adapter") && m.contains("gone")));
    }
}
