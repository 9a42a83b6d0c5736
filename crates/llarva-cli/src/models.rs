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
