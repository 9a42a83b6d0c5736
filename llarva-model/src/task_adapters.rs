//! Step 2 per downstream task: a base model and the LoRA adapters trained on it, one per task,
//! each instruction answered by the adapter whose training tasks match its task words.
//!
//! The paper fine-tunes one adapter for each downstream task. A folder laid out that way holds
//! its adapters under `adapters/<name>/`, each with the `llarva_prompt.json` that
//! `llarva fine-tune` writes ([`PromptSpec::tasks`]: the task phrases it was trained on).
//! [`TaskAdapters::open`] loads them all; [`TaskAdapters::choose`] picks the one for a task
//! phrase: the adapter trained on exactly that phrase, else the one whose phrases share the
//! largest part of their words with it, else none (the bare base answers).
//!
//! Asked for with the adapter name [`BY_TASK`] (`--adapter by-task`), or by a model folder
//! whose `default_adapter` file says `by-task`.

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};

use candle_core::Device;
use llarva_kernels::DecodeThreads;

use crate::error::{ModelError, Result};
use crate::folder::{apply_adapter, load_with_adapter, PromptSpec};
use crate::Llarva;

/// The adapter name that asks for one adapter per task ([`TaskAdapters`]), on the command line
/// (`--adapter by-task`) or in a model folder's `default_adapter` file.
pub const BY_TASK: &str = "by-task";

/// The least share of words a task phrase must have in common with an adapter's closest
/// training phrase (shared words over the words of both) for that adapter to answer it.
pub const MIN_WORD_OVERLAP: f64 = 0.5;

/// One adapter of a [`TaskAdapters`] set, loaded.
#[derive(Debug, Clone)]
pub struct TaskAdapter {
    /// Its folder name under the model's `adapters/`.
    pub name: String,
    /// Its folder.
    pub dir: PathBuf,
    /// The task phrases it was trained on.
    pub tasks: BTreeSet<String>,
    /// The words of each of them, for [`TaskAdapters::choose`].
    words: Vec<BTreeSet<String>>,
    /// The base with this adapter folded in ([`Llarva::merge_adapter`]), and the normalisation
    /// it was trained with.
    pub model: Llarva,
}

/// A base model and its per-task adapters: step 2 run once per downstream task, as the paper
/// does, each adapter under the model's `adapters/<name>/` with the `llarva_prompt.json` that
/// `llarva fine-tune` wrote (the task phrases it was trained on). Each instruction is answered
/// by [`TaskAdapters::choose`]'s adapter, else by the bare base. Asked for with the adapter
/// name [`BY_TASK`] (`--adapter by-task`), or by a folder whose `default_adapter` file says it.
#[derive(Debug, Clone)]
pub struct TaskAdapters {
    base: Llarva,
    spec: PromptSpec,
    adapters: Vec<TaskAdapter>,
}

fn words(phrase: &str) -> BTreeSet<String> {
    phrase
        .split(|c: char| !c.is_alphanumeric())
        .filter(|w| !w.is_empty())
        .map(str::to_lowercase)
        .collect()
}

/// Shared words over the words of both phrases (Jaccard), in [0, 1].
fn overlap(a: &BTreeSet<String>, b: &BTreeSet<String>) -> f64 {
    let union = a.union(b).count();
    if union == 0 {
        return 0.0;
    }
    a.intersection(b).count() as f64 / union as f64
}

impl TaskAdapters {
    /// Loads the model in `model_dir` and every LoRA adapter under its `adapters/` that records
    /// the tasks it was trained on (a folder with `adapter_config.json` and
    /// `llarva_prompt.json`), in the order of their names.
    ///
    /// # Errors
    /// [`ModelError::MissingFolder`] for a missing model folder; [`ModelError::Config`] when
    /// the folder has no such adapter, or one that asks another history or action count than
    /// the base (one prompt serves them all); as [`load_with_adapter`] and
    /// [`PromptSpec::find`] for a folder that does not load, naming it.
    pub fn open(model_dir: &Path, device: &Device) -> Result<TaskAdapters> {
        let base = load_with_adapter(model_dir, None, device)?;
        let spec = PromptSpec::find(model_dir, None)?;
        let root = model_dir.join("adapters");
        let mut names: Vec<String> = match std::fs::read_dir(&root) {
            Ok(entries) => entries
                .filter_map(|e| e.ok())
                .filter(|e| {
                    let dir = e.path();
                    dir.join("adapter_config.json").is_file()
                        && dir.join(crate::PROMPT_SPEC_FILE).is_file()
                })
                .map(|e| e.file_name().to_string_lossy().into_owned())
                .collect(),
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => Vec::new(),
            Err(source) => {
                return Err(ModelError::Io {
                    path: root.clone(),
                    source,
                })
            }
        };
        names.sort();
        if names.is_empty() {
            return Err(ModelError::Config(format!(
                "--adapter {BY_TASK}: {} holds no LoRA adapter with its llarva_prompt.json \
                 (train one per task with `llarva fine-tune --base {} --out {}/<task>`)",
                root.display(),
                model_dir.display(),
                root.display()
            )));
        }
        let mut adapters = Vec::with_capacity(names.len());
        for name in names {
            // The folder's own, resolved inside the model folder as every adapter name is.
            let dir = llarva_nn::inside_folder(model_dir, &format!("adapters/{name}"))?;
            let own = PromptSpec::find(model_dir, Some(&dir))?;
            if (own.history, own.steps) != (spec.history, spec.steps) {
                return Err(ModelError::Config(format!(
                    "the adapter in {} was trained with h = {} and n = {}, the base in {} with \
                     h = {} and n = {}: one prompt must serve every adapter of --adapter {BY_TASK}",
                    dir.display(),
                    own.history,
                    own.steps,
                    model_dir.display(),
                    spec.history,
                    spec.steps
                )));
            }
            // Folded into the base's weights: the whole-layer kernels decode it, as the base.
            let model = apply_adapter(&base, model_dir, &dir)?.merge_adapter()?;
            adapters.push(TaskAdapter {
                name,
                dir,
                tasks: own.tasks.keys().cloned().collect(),
                words: own.tasks.keys().map(|t| words(t)).collect(),
                model,
            });
        }
        Ok(TaskAdapters {
            base,
            spec,
            adapters,
        })
    }

    /// The base's prompt settings, which every adapter shares.
    pub fn spec(&self) -> &PromptSpec {
        &self.spec
    }

    /// The adapters, in the order of their names.
    pub fn adapters(&self) -> &[TaskAdapter] {
        &self.adapters
    }

    /// The adapter that answers `task`: one trained on exactly that phrase, else the one whose
    /// closest training phrase shares the most of its words with it (at least
    /// [`MIN_WORD_OVERLAP`]), the first by name on a tie; `None` when no adapter comes close.
    pub fn choose(&self, task: &str) -> Option<&TaskAdapter> {
        let task = task.trim();
        if let Some(exact) = self.adapters.iter().find(|a| a.tasks.contains(task)) {
            return Some(exact);
        }
        let asked = words(task);
        let mut best: Option<(&TaskAdapter, f64)> = None;
        for adapter in &self.adapters {
            let score = adapter
                .words
                .iter()
                .map(|t| overlap(&asked, t))
                .fold(0.0, f64::max);
            if score >= MIN_WORD_OVERLAP && best.is_none_or(|(_, b)| score > b) {
                best = Some((adapter, score));
            }
        }
        best.map(|(adapter, _)| adapter)
    }

    /// The model that answers `task`: its adapter's ([`TaskAdapters::choose`]), else the bare
    /// base.
    pub fn model_for(&self, task: &str) -> &Llarva {
        self.choose(task).map_or(&self.base, |a| &a.model)
    }

    /// The bare base.
    pub fn base(&self) -> &Llarva {
        &self.base
    }

    /// Decodes on `threads` in the base and every adapter ([`Llarva::set_decode_threads`]).
    pub fn set_decode_threads(&mut self, threads: DecodeThreads) {
        self.base.set_decode_threads(threads);
        for adapter in &mut self.adapters {
            adapter.model.set_decode_threads(threads);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn word_overlap_prefers_the_template_over_the_colour() {
        let reach = words("reach the azure target");
        let slide = words("slide the block to the olive target");
        let asked = words("reach the olive target");
        assert!(overlap(&asked, &reach) > overlap(&asked, &slide));
        assert!(overlap(&asked, &reach) >= MIN_WORD_OVERLAP);
        assert_eq!(overlap(&words(""), &words("")), 0.0);
        assert_eq!(overlap(&asked, &asked), 1.0);
    }
}
