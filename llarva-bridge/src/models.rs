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

/// The control mode the model `--model` and `--adapter` name was trained for, when it was
/// trained for exactly one the simulator runs (read from its `llarva_prompt.json`; a keyframe
/// model is always keyframe control). `llarva eval` plays that mode unless `--control` says
/// otherwise.
///
/// # Errors
/// As [`resolve`], and an adapter that does not resolve.
pub fn trained_control(
    model: Option<&Path>,
    adapter: Option<&Path>,
) -> anyhow::Result<Option<llarva_sim::ControlMode>> {
    if keyframe_folder(model, adapter)?.is_some() {
        return Ok(Some(llarva_sim::ControlMode::EndEffectorKeyframe));
    }
    let dir = resolve(model)?;
    let adapter_dir = llarva_model::resolve_adapter(&dir, &AdapterChoice::from_arg(adapter))?;
    let spec = llarva_model::PromptSpec::find(&dir, adapter_dir.as_deref())?;
    let mut modes = spec
        .controls
        .keys()
        .filter_map(|text| crate::control::mode(&llarva_prompt::ControlPhrase::from_text(text)));
    Ok(match (modes.next(), modes.next()) {
        (Some(only), None) => Some(only),
        _ => None,
    })
}

/// The folder of the keyframe model ([`llarva_keyframe::KeyframeNet`]) that `--model` and
/// `--adapter` name, if they name one: the model folder itself, or its adapter (the default
/// adapter of the shipped model is one).
///
/// # Errors
/// As [`resolve`], and an adapter that does not resolve.
pub fn keyframe_folder(
    model: Option<&Path>,
    adapter: Option<&Path>,
) -> anyhow::Result<Option<PathBuf>> {
    let dir = resolve(model)?;
    if llarva_keyframe::KeyframeEnsemble::is_saved_in(&dir) {
        return Ok(Some(dir));
    }
    Ok(
        llarva_model::resolve_adapter(&dir, &AdapterChoice::from_arg(adapter))?
            .filter(|a| llarva_keyframe::KeyframeEnsemble::is_saved_in(a)),
    )
}
