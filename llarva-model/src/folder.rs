//! The model folder format: what a folder holds beyond the base weights, and one call,
//! [`ModelFolder::open`], that opens it the way the `llarva` commands do.
//!
//! A model folder is a checkpoint ([`Llarva::load`]: `config.json`, `model.safetensors`,
//! `tokenizer.json`, optionally `normalization.json`) plus:
//! - `default_adapter` ([`DEFAULT_ADAPTER_FILE`]): one line naming a folder under
//!   `adapters/` that is applied unless the caller asks for another adapter or none;
//! - in each adapter folder (PEFT layout), the `normalization.json` the adapter was trained
//!   with (fine-tuning on a robot or control mode the base never saw adds statistics for it);
//! - `llarva_prompt.json` ([`PROMPT_SPEC_FILE`], [`PromptSpec`]) next to the weights or the
//!   adapter: the shape of the training data (h, n, trace on or off), so that a caller asks the
//!   questions the model was trained on. Folders without it get the release's RLBench setting
//!   (h = 5, n = 1, with trace).
//!
//! It does not decide where a model folder is (a command line flag, an environment
//! variable, the checkout's `models/`): callers pass the folder.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use candle_core::Device;
use llarva_prompt::{AnswerOrder, ControlPhrase, Instruction, Sample};
use serde::{Deserialize, Serialize};

use crate::error::{ModelError, Result};
use crate::stats::NormStats;
use crate::Llarva;
use llarva_nn::{
    inside_folder, read_text_capped, shown_name, write_atomic, MAX_JSON_BYTES, MAX_NAME_FILE_BYTES,
};

/// The file in a model folder that names its default adapter: one line, the name of a folder
/// under the model's `adapters/` (the shipped model's says `rlbench`).
pub const DEFAULT_ADAPTER_FILE: &str = "default_adapter";

/// The name that asks for no adapter where an adapter is named ([`AdapterChoice::from_arg`]).
pub const NO_ADAPTER: &str = "none";

/// The prompt-settings file, inside a checkpoint or adapter folder.
pub const PROMPT_SPEC_FILE: &str = "llarva_prompt.json";

/// The file of an adapter folder with the normalisation it was trained with.
pub const NORMALIZATION_FILE: &str = "normalization.json";

/// Which adapter [`ModelFolder::open`] applies on top of the base.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum AdapterChoice {
    /// The one the folder's [`DEFAULT_ADAPTER_FILE`] names, or none when it has no such file.
    Default,
    /// The bare base.
    None,
    /// A folder, or the name of one under the model's `adapters/`.
    Given(PathBuf),
    /// One adapter per task: every adapter under the model's `adapters/`, each instruction
    /// answered by the one trained on its task words ([`crate::TaskAdapters`]).
    ByTask,
}

impl AdapterChoice {
    /// The choice a command-line value makes: absent is [`AdapterChoice::Default`],
    /// [`NO_ADAPTER`] is [`AdapterChoice::None`], [`crate::BY_TASK`] is
    /// [`AdapterChoice::ByTask`], anything else [`AdapterChoice::Given`].
    pub fn from_arg(arg: Option<&Path>) -> AdapterChoice {
        match arg {
            None => AdapterChoice::Default,
            Some(given) if given.as_os_str() == NO_ADAPTER => AdapterChoice::None,
            Some(given) if given.as_os_str() == crate::BY_TASK => AdapterChoice::ByTask,
            Some(given) => AdapterChoice::Given(given.to_path_buf()),
        }
    }
}

/// The adapter folder that `choice` names for the model in `model_dir`, or `None` for the
/// bare base. One adapter per task ([`AdapterChoice::ByTask`], or a default-adapter file that
/// says [`crate::BY_TASK`]) is no single folder: `None` too, and [`wants_by_task`] tells it
/// apart.
///
/// # Errors
/// [`ModelError::MissingAdapter`] when the adapter named does not exist;
/// [`ModelError::DefaultAdapter`] when the default-adapter file names a missing folder;
/// [`ModelError::Nn`] when that file cannot be read, is not a regular file, holds more than
/// [`MAX_NAME_FILE_BYTES`], or names no folder under `adapters/` (an absolute name, a `..`
/// segment) or one that leads out of the model folder through a symlink (as does an adapter
/// named under `adapters/`): the model folder's names stay inside it
/// ([`llarva_nn::inside_folder`]).
pub fn resolve_adapter(model_dir: &Path, choice: &AdapterChoice) -> Result<Option<PathBuf>> {
    match choice {
        AdapterChoice::None | AdapterChoice::ByTask => Ok(None),
        AdapterChoice::Given(given) if given.is_dir() => Ok(Some(given.clone())),
        AdapterChoice::Given(given) => {
            let named = model_dir.join("adapters").join(given);
            if given.components().count() == 1 && named.is_dir() {
                // A folder of the model's own: it must not lead out of the model folder.
                let name = format!("adapters/{}", given.to_string_lossy());
                return Ok(Some(inside_folder(model_dir, &name)?));
            }
            Err(ModelError::MissingAdapter {
                given: given.clone(),
                named,
            })
        }
        AdapterChoice::Default => {
            let file = inside_folder(model_dir, DEFAULT_ADAPTER_FILE)?;
            match std::fs::symlink_metadata(&file) {
                Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
                _ => {}
            }
            // One line: read under a small cap, and only from a regular file.
            let text = read_text_capped(&file, MAX_NAME_FILE_BYTES)?;
            let name = text.trim();
            if name == crate::BY_TASK {
                return Ok(None);
            }
            let named = |e: llarva_nn::NnError| {
                ModelError::from(e).context(format!("the default adapter in {}", file.display()))
            };
            // The name is a folder under `adapters/`, and that folder lies inside the model's.
            let dir = inside_folder(&model_dir.join("adapters"), name)
                .and_then(|_| inside_folder(model_dir, &format!("adapters/{name}")))
                .map_err(named)?;
            if !dir.is_dir() {
                return Err(ModelError::DefaultAdapter {
                    file,
                    name: shown_name(name),
                    dir: model_dir.join("adapters").join(shown_name(name)),
                });
            }
            Ok(Some(dir))
        }
    }
}

/// Whether `choice` asks for one adapter per task for the model in `model_dir`:
/// [`AdapterChoice::ByTask`], or [`AdapterChoice::Default`] where the folder's
/// [`DEFAULT_ADAPTER_FILE`] says [`crate::BY_TASK`].
///
/// # Errors
/// As [`resolve_adapter`] for a default-adapter file that cannot be read.
pub fn wants_by_task(model_dir: &Path, choice: &AdapterChoice) -> Result<bool> {
    match choice {
        AdapterChoice::ByTask => Ok(true),
        AdapterChoice::Default => {
            let file = inside_folder(model_dir, DEFAULT_ADAPTER_FILE)?;
            if !file.is_file() {
                return Ok(false);
            }
            let text = read_text_capped(&file, MAX_NAME_FILE_BYTES)?;
            Ok(text.trim() == crate::BY_TASK)
        }
        _ => Ok(false),
    }
}

/// The model in `model_dir` with the adapter in `adapter_dir` applied, and the
/// normalisation statistics the adapter was trained with when it carries them.
///
/// # Errors
/// [`ModelError::MissingFolder`] for a missing folder; [`ModelError::Context`] naming the
/// folder that does not load or the adapter that does not fit the base.
pub fn load_with_adapter(
    model_dir: &Path,
    adapter_dir: Option<&Path>,
    device: &Device,
) -> Result<Llarva> {
    if !model_dir.is_dir() {
        return Err(ModelError::MissingFolder {
            what: "model",
            path: model_dir.to_path_buf(),
        });
    }
    let model = Llarva::load(model_dir, device)
        .map_err(|e| e.context(format!("cannot load the model in {}", model_dir.display())))?;
    match adapter_dir {
        Some(adapter) => apply_adapter(&model, model_dir, adapter),
        None => Ok(model),
    }
}

/// `base` (loaded from `model_dir`) with the adapter in `adapter` applied, and the
/// normalisation statistics the adapter was trained with when it carries them: the adapter
/// half of [`load_with_adapter`], for a caller that applies several adapters to one loaded base.
///
/// # Errors
/// As [`load_with_adapter`] for the adapter.
pub(crate) fn apply_adapter(base: &Llarva, model_dir: &Path, adapter: &Path) -> Result<Llarva> {
    if !adapter.is_dir() {
        return Err(ModelError::MissingFolder {
            what: "adapter",
            path: adapter.to_path_buf(),
        });
    }
    // The keyframe network's folder (llarva-keyframe's `KEYFRAME_CONFIG`), which this crate
    // does not load: say so rather than fail on a missing adapter_config.json.
    if adapter.join("keyframe_config.json").is_file() {
        return Err(ModelError::Config(format!(
            "{} is a keyframe model (KeyframeNet), not a LoRA adapter of the base: load it \
             with KeyframeNet::load, or choose a LoRA adapter (the shipped model's is \
             adapters/rlbench)",
            adapter.display()
        )));
    }
    let mut model = base.with_adapter_from(adapter).map_err(|e| {
        e.context(format!(
            "cannot apply the adapter in {} to the model in {}",
            adapter.display(),
            model_dir.display()
        ))
    })?;
    let stats = inside_folder(adapter, NORMALIZATION_FILE)?;
    if stats.exists() {
        model.set_stats(Some(NormStats::from_file(&stats)?));
    }
    Ok(model)
}

/// An opened model folder: the model with its adapter and normalisation applied, and what a
/// caller needs to ask it questions the way it was trained.
///
/// ```
/// use llarva_model::{AdapterChoice, ModelFolder};
/// use llarva_prompt::ControlPhrase;
///
/// let dir = concat!(env!("CARGO_MANIFEST_DIR"), "/../models/llarva-tiny");
/// // The shipped model's LoRA adapter (its default adapter is the keyframe model).
/// let folder = ModelFolder::open(dir, AdapterChoice::Given("rlbench".into()))?;
/// assert!(folder.adapter.as_deref().is_some_and(|a| a.ends_with("rlbench")));
/// let instruction = folder.spec.instruction(
///     "Franka",
///     ControlPhrase::JointVelocity,
///     "open the top drawer",
///     vec![vec![0.0; 7]; folder.spec.history],
/// );
/// let image = image::RgbImage::new(128, 128);
/// let answer = folder.model.predict(&image, &instruction)?;
/// assert_eq!(answer.actions.len(), folder.spec.steps);
/// # Ok::<(), llarva_model::ModelError>(())
/// ```
#[derive(Debug)]
pub struct ModelFolder {
    /// The model, its adapter applied.
    pub model: Llarva,
    /// The folder opened.
    pub dir: PathBuf,
    /// The adapter folder applied, if any.
    pub adapter: Option<PathBuf>,
    /// The prompt the model (or its adapter) was trained with.
    pub spec: PromptSpec,
    /// With [`AdapterChoice::ByTask`]: the per-task adapters, which answer in place of
    /// [`ModelFolder::model`] (the bare base) through [`ModelFolder::model_for`].
    pub by_task: Option<crate::TaskAdapters>,
}

impl ModelFolder {
    /// Opens the model folder `dir` on the CPU with the adapter `choice` names.
    ///
    /// # Errors
    /// As [`resolve_adapter`], [`load_with_adapter`] and [`PromptSpec::find`].
    pub fn open(dir: impl AsRef<Path>, choice: AdapterChoice) -> Result<ModelFolder> {
        ModelFolder::open_on(dir, choice, &Device::Cpu)
    }

    /// [`ModelFolder::open`] on `device`.
    ///
    /// # Errors
    /// As [`ModelFolder::open`].
    pub fn open_on(
        dir: impl AsRef<Path>,
        choice: AdapterChoice,
        device: &Device,
    ) -> Result<ModelFolder> {
        let dir = dir.as_ref();
        if !dir.is_dir() {
            return Err(ModelError::MissingFolder {
                what: "model",
                path: dir.to_path_buf(),
            });
        }
        if wants_by_task(dir, &choice)? {
            let by_task = crate::TaskAdapters::open(dir, device)?;
            return Ok(ModelFolder {
                model: by_task.base().clone(),
                dir: dir.to_path_buf(),
                adapter: None,
                spec: by_task.spec().clone(),
                by_task: Some(by_task),
            });
        }
        let adapter = resolve_adapter(dir, &choice)?;
        let spec = PromptSpec::find(dir, adapter.as_deref())?;
        let model = load_with_adapter(dir, adapter.as_deref(), device)?;
        Ok(ModelFolder {
            model,
            dir: dir.to_path_buf(),
            adapter,
            spec,
            by_task: None,
        })
    }

    /// The model that answers an instruction of task phrase `task`: with per-task adapters,
    /// the adapter [`crate::TaskAdapters::choose`] picks (the base where none does); else
    /// [`ModelFolder::model`].
    pub fn model_for(&self, task: &str) -> &Llarva {
        match &self.by_task {
            Some(by_task) => by_task.model_for(task),
            None => &self.model,
        }
    }

    /// Decodes on `threads` in every model the folder answers with
    /// ([`Llarva::set_decode_threads`]).
    pub fn set_decode_threads(&mut self, threads: llarva_kernels::DecodeThreads) {
        self.model.set_decode_threads(threads);
        if let Some(by_task) = &mut self.by_task {
            by_task.set_decode_threads(threads);
        }
    }

    /// The count of previous states (h) the model was trained on, when its adapter or its
    /// folder records its prompt (`llarva_prompt.json`); `None` for a folder that does not,
    /// whose [`ModelFolder::spec`] is the default.
    pub fn trained_history(&self) -> Option<usize> {
        let mut folders = self.adapter.iter().chain(std::iter::once(&self.dir));
        let recorded = folders.any(|d| d.join(PROMPT_SPEC_FILE).is_file());
        recorded.then_some(self.spec.history)
    }

    /// Which part of the answer the model writes first (its config's answer format).
    pub fn answer_order(&self) -> AnswerOrder {
        self.model.config().answer_format.order
    }
}

/// The prompt a model was trained with (`llarva_prompt.json`, written next to a checkpoint or
/// adapter by training).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PromptSpec {
    /// Previous joint states in each instruction (h), the most common in the training data.
    pub history: usize,
    /// Actions per answer (n), the most common in the training data.
    pub steps: usize,
    /// Whether the answers held the visual trace (the majority of the training data).
    pub trace: bool,
    /// Training records per robot name.
    #[serde(default)]
    pub robots: BTreeMap<String, usize>,
    /// Training records per control-mode phrase.
    #[serde(default)]
    pub controls: BTreeMap<String, usize>,
    /// Training records per task phrase.
    #[serde(default)]
    pub tasks: BTreeMap<String, usize>,
}

impl Default for PromptSpec {
    fn default() -> Self {
        PromptSpec {
            history: 5,
            steps: 1,
            trace: true,
            robots: BTreeMap::new(),
            controls: BTreeMap::new(),
            tasks: BTreeMap::new(),
        }
    }
}

fn most_common(counts: &BTreeMap<usize, usize>, fallback: usize) -> usize {
    counts
        .iter()
        .max_by_key(|(value, count)| (**count, std::cmp::Reverse(**value)))
        .map_or(fallback, |(value, _)| *value)
}

impl PromptSpec {
    /// The spec of a training set: the most common h and n, the majority's trace setting, and
    /// the counts of robots, control modes and tasks.
    pub fn from_samples(samples: &[Sample]) -> PromptSpec {
        PromptSpec::from_instructions(samples.iter().map(|s| &s.instruction))
    }

    /// [`PromptSpec::from_samples`] from the instructions alone.
    pub fn from_instructions<'a>(
        instructions: impl IntoIterator<Item = &'a Instruction>,
    ) -> PromptSpec {
        let mut spec = PromptSpec::default();
        let (mut histories, mut steps) = (BTreeMap::new(), BTreeMap::new());
        let (mut with_trace, mut count) = (0usize, 0usize);
        for i in instructions {
            count += 1;
            *histories.entry(i.history.len()).or_insert(0) += 1;
            *steps.entry(i.horizon.unwrap_or(1)).or_insert(0) += 1;
            with_trace += usize::from(i.ask_trace);
            *spec.robots.entry(i.robot.clone()).or_insert(0) += 1;
            *spec.controls.entry(i.control.to_string()).or_insert(0) += 1;
            *spec.tasks.entry(i.task.clone()).or_insert(0) += 1;
        }
        spec.history = most_common(&histories, 5);
        spec.steps = most_common(&steps, 1);
        spec.trace = count == 0 || 2 * with_trace >= count;
        spec
    }

    /// Reads `dir/llarva_prompt.json`; `Ok(None)` when the folder has none.
    ///
    /// # Errors
    /// [`ModelError::Io`] or [`ModelError::Json`] when the file exists but cannot be read or
    /// parsed.
    pub fn read(dir: &Path) -> Result<Option<PromptSpec>> {
        let path = inside_folder(dir, PROMPT_SPEC_FILE)?;
        if !path.exists() {
            return Ok(None);
        }
        let text = read_text_capped(&path, MAX_JSON_BYTES)?;
        let spec = serde_json::from_str(&text).map_err(|source| ModelError::Json {
            path: path.clone(),
            source,
        })?;
        Ok(Some(spec))
    }

    /// The spec of a model folder and optional adapter folder: the adapter's if it has one,
    /// else the model's, else the default.
    ///
    /// # Errors
    /// As [`PromptSpec::read`].
    pub fn find(model: &Path, adapter: Option<&Path>) -> Result<PromptSpec> {
        if let Some(adapter) = adapter {
            if let Some(spec) = PromptSpec::read(adapter)? {
                return Ok(spec);
            }
        }
        Ok(PromptSpec::read(model)?.unwrap_or_default())
    }

    /// Writes `dir/llarva_prompt.json` atomically.
    ///
    /// # Errors
    /// [`ModelError::Io`] when the folder is not writable.
    pub fn write(&self, dir: &Path) -> Result<()> {
        let path = dir.join(PROMPT_SPEC_FILE);
        let text = serde_json::to_string_pretty(self).map_err(|source| ModelError::Json {
            path: path.clone(),
            source,
        })?;
        Ok(write_atomic(&path, text.as_bytes())?)
    }

    /// The instruction this spec asks for: `history` as given (h states, oldest first), n
    /// actions, and the trace when the model was trained with it.
    pub fn instruction(
        &self,
        robot: &str,
        control: ControlPhrase,
        task: &str,
        history: Vec<Vec<f64>>,
    ) -> Instruction {
        Instruction {
            robot: robot.to_string(),
            control,
            task: task.to_string(),
            history,
            horizon: Some(self.steps),
            ask_trace: self.trace,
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
        let resolve =
            |a: Option<&str>| resolve_adapter(model, &AdapterChoice::from_arg(a.map(Path::new)));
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

    #[test]
    fn a_missing_folder_is_named() {
        let err = ModelFolder::open("/no/such/model", AdapterChoice::Default)
            .err()
            .map(|e| e.to_string());
        assert_eq!(
            err.as_deref(),
            Some("model folder /no/such/model does not exist")
        );
    }

    #[test]
    fn the_spec_follows_the_majority_of_the_instructions() {
        let mut short = Instruction::example();
        short.history.truncate(2);
        short.ask_trace = false;
        let long = Instruction::example();
        let spec = PromptSpec::from_instructions([&short, &short, &long]);
        assert_eq!(spec.history, 2);
        assert!(!spec.trace);
        assert_eq!(spec.robots.values().sum::<usize>(), 3);
        assert_eq!(PromptSpec::from_instructions([]), PromptSpec::default());
    }
}
