//! What a model folder and its adapter hold, as the commands that take `--model` and
//! `--adapter` need it: the model opened for prediction ([`open`]); what kind of model a folder
//! holds and the control mode it was trained for are [`crate::ModelSource`]'s. Opening the
//! folder (its default adapter, the adapter's normalisation, the prompt settings) is the model
//! crate's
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
