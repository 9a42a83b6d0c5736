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
    folder.set_decode_threads(DecodeThreads::for_machine());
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

/// The largest magnitude of a state value [`read_history`] accepts: joint angles, gripper
/// positions and their velocities are within a few units, and a value of 1e308 gave answers
/// far outside anything the model was trained on.
pub const MAX_STATE_MAGNITUDE: f64 = 1e6;

/// Reads the previous joint states `llarva predict` is given, as `--history` text or from a
/// `--history-file` (a regular file of at most [`llarva_nn::MAX_JSON_BYTES`], checked before
/// it is read), and checks them before anything is tokenized: with `h`, exactly `h` states
/// (the model was trained on the last `h`); every value finite and at most
/// [`MAX_STATE_MAGNITUDE`] in magnitude. `None` when neither is given.
///
/// ```
/// use llarva_bridge::models::read_history;
/// let two = read_history(Some("[[0.1, 0.2], [0.1, 0.3]]"), None, Some(2))?;
/// assert_eq!(two.map(|h| h.len()), Some(2));
/// assert!(read_history(Some("[[0.1, 0.2]]"), None, Some(5)).is_err());
/// assert!(read_history(Some("[[1e308, 0.2]]"), None, None).is_err());
/// assert!(read_history(None, None, Some(5))?.is_none());
/// # Ok::<(), anyhow::Error>(())
/// ```
///
/// # Errors
/// Naming `--history` or the file: a file that cannot be read, is not a regular file or is
/// larger than the cap; text that is not a JSON list of lists of numbers; another count of
/// states than `h`; a value out of range.
pub fn read_history(
    text: Option<&str>,
    file: Option<&Path>,
    h: Option<usize>,
) -> anyhow::Result<Option<Vec<Vec<f64>>>> {
    use anyhow::Context;
    let (text, source) = match (text, file) {
        (Some(text), _) => (text.to_string(), "--history".to_string()),
        (None, Some(path)) => (
            llarva_nn::read_text_capped(path, llarva_nn::MAX_JSON_BYTES)
                .with_context(|| format!("cannot read --history-file {}", path.display()))?,
            format!("--history-file {}", path.display()),
        ),
        (None, None) => return Ok(None),
    };
    let history: Vec<Vec<f64>> = serde_json::from_str(&text).with_context(|| {
        format!("{source} must be a JSON list of lists of numbers, like [[0.1, 0.2], [0.1, 0.3]]")
    })?;
    check_history(&history, h, &source)?;
    Ok(Some(history))
}

/// Checks previous states as [`read_history`] does, `source` naming where they came from in
/// the error: with `h`, exactly `h` states; every value finite and at most
/// [`MAX_STATE_MAGNITUDE`] in magnitude.
///
/// ```
/// use llarva_bridge::models::check_history;
/// assert!(check_history(&[vec![0.1, 0.2]], Some(1), "history").is_ok());
/// assert!(check_history(&[vec![f64::NAN]], None, "history").is_err());
/// ```
///
/// # Errors
/// Another count of states than `h`; a value out of range; each naming `source`.
pub fn check_history(history: &[Vec<f64>], h: Option<usize>, source: &str) -> anyhow::Result<()> {
    if let Some(h) = h.filter(|h| *h != history.len()) {
        bail!(
            "{source} holds {} states; the model was trained on the previous h = {h} (pad the \
             start of an episode with zero states, as the training data does)",
            history.len()
        );
    }
    for (index, state) in history.iter().enumerate() {
        if let Some(v) = state
            .iter()
            .find(|v| !(v.is_finite() && v.abs() <= MAX_STATE_MAGNITUDE))
        {
            bail!(
                "{source}: state {index} holds {v}, outside the +-{MAX_STATE_MAGNITUDE} a joint \
                 state can take"
            );
        }
    }
    Ok(())
}
