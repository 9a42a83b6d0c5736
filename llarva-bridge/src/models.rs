//! What a model folder and its adapter hold, as the commands that take `--model` and
//! `--adapter` need it: the model opened for prediction, the control mode it was trained
//! for, whether it is a keyframe model. Opening the folder (its default adapter, the
//! adapter's normalisation, the prompt settings) is the model crate's
//! [`llarva_model::ModelFolder`]; which folder is the default is the `llarva` binary's choice
//! (`--model`, else `$LLARVA_MODEL`, else its checkout's `models/llarva-tiny`), made before it
//! calls here.

use std::path::{Path, PathBuf};

use anyhow::bail;
use llarva_model::{AdapterChoice, DecodeThreads, ModelFolder};

/// Opens the model folder `model` (see [`resolve`]) with the adapter `adapter`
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

/// The model folder `model` names.
///
/// The library has no default model: where the default lives (an environment variable, a
/// checkout's `models/`) is the binary's to say, and it passes the folder it chose. The
/// functions of this module take an `Option` so that their callers can forward a missing
/// `--model` and get this error.
///
/// # Errors
/// When `model` is `None`.
pub fn resolve(model: Option<&Path>) -> anyhow::Result<PathBuf> {
    match model {
        Some(dir) => Ok(dir.to_path_buf()),
        None => bail!(
            "no model folder given: pass a folder with config.json, model.safetensors and tokenizer.json"
        ),
    }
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
