//! How a model expects to be prompted: `llarva_prompt.json`, written next to a checkpoint or
//! adapter by `llarva pretrain` and `llarva fine-tune`, read by `llarva eval` and `llarva
//! predict` for their defaults.
//!
//! The file is the training data's shape (h, n, trace on or off), so that a policy built from
//! the model asks the questions the model was trained on. Older folders without it fall back
//! to the release's RLBench setting (h = 5, n = 1, with trace).

use std::collections::BTreeMap;
use std::path::Path;

use anyhow::Context;
use llarva_prompt::Sample;
use serde::{Deserialize, Serialize};

/// The file name, inside a checkpoint or adapter folder.
pub const SPEC_FILE: &str = "llarva_prompt.json";

/// The prompt a model was trained with.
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
        let mut spec = PromptSpec::default();
        let (mut histories, mut steps) = (BTreeMap::new(), BTreeMap::new());
        let mut with_trace = 0usize;
        for sample in samples {
            let i = &sample.instruction;
            *histories.entry(i.history.len()).or_insert(0) += 1;
            *steps.entry(i.horizon.unwrap_or(1)).or_insert(0) += 1;
            with_trace += usize::from(i.ask_trace);
            *spec.robots.entry(i.robot.clone()).or_insert(0) += 1;
            *spec.controls.entry(i.control.to_string()).or_insert(0) += 1;
            *spec.tasks.entry(i.task.clone()).or_insert(0) += 1;
        }
        spec.history = most_common(&histories, 5);
        spec.steps = most_common(&steps, 1);
        spec.trace = samples.is_empty() || 2 * with_trace >= samples.len();
        spec
    }

    /// Reads `dir/llarva_prompt.json`; `Ok(None)` when the folder has none.
    ///
    /// # Errors
    /// When the file exists but cannot be read or parsed.
    pub fn read(dir: &Path) -> anyhow::Result<Option<PromptSpec>> {
        let path = dir.join(SPEC_FILE);
        if !path.exists() {
            return Ok(None);
        }
        let text = std::fs::read_to_string(&path)
            .with_context(|| format!("cannot read {}", path.display()))?;
        let spec = serde_json::from_str(&text)
            .with_context(|| format!("{} is not a valid prompt spec", path.display()))?;
        Ok(Some(spec))
    }

    /// The spec of a model folder and optional adapter folder: the adapter's if it has one,
    /// else the model's, else the default.
    ///
    /// # Errors
    /// As [`PromptSpec::read`].
    pub fn find(model: &Path, adapter: Option<&Path>) -> anyhow::Result<PromptSpec> {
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
    /// When the folder is not writable.
    pub fn write(&self, dir: &Path) -> anyhow::Result<()> {
        let path = dir.join(SPEC_FILE);
        let text = serde_json::to_string_pretty(self)?;
        llarva_model::write_atomic(&path, text.as_bytes())
            .with_context(|| format!("cannot write {}", path.display()))
    }
}
