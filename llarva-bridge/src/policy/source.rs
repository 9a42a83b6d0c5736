//! From the folders `llarva eval` is given to a policy: [`ModelSource::resolve`] reads the
//! model folder once (which folder, which adapter, what kind of model, the prompt it was trained
//! with) and [`ModelSource::load`] loads the weights into the policy for that kind, a
//! [`LoadedPolicy`].

use std::path::{Path, PathBuf};

use anyhow::Context;
use candle_core::Device;
use llarva_keyframe::KeyframeEnsemble;
use llarva_model::{AdapterChoice, DecodeThreads, ImageBc, PromptSpec, TaskAdapters};
use llarva_sim::{ControlMode, EnvConfig};

use super::{ImageBcPolicy, KeyframePolicy, LlarvaPolicy, LoadedPolicy, TaskModels};
use crate::control::phrase;

/// Which learned policy is asked for (`llarva eval --policy model` or `--policy image-bc`):
/// the folder alone does not tell an image-BC network from a broken LLaVA folder.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PolicyChoice {
    /// The model folder's own model: the LLaVA-style model with its adapter, or the keyframe
    /// model the folder or its adapter holds.
    Model,
    /// The image-only behaviour-cloning baseline (a folder from `llarva image-bc`).
    ImageBc,
}

/// What kind of model a [`ModelSource`] holds.
#[derive(Debug, Clone, PartialEq)]
pub enum ModelKind {
    /// The LLaVA-style [`llarva_model::Llarva`], its adapter (if any) applied, asked with the
    /// prompt it (or its adapter) was trained with.
    Llarva {
        /// The prompt settings found for the model and adapter ([`PromptSpec::find`]).
        spec: PromptSpec,
        /// One adapter per task ([`llarva_model::TaskAdapters`], `--adapter by-task`): each
        /// episode is driven by the adapter trained on its task words; [`ModelSource::adapter`]
        /// is then `None`.
        by_task: bool,
    },
    /// The image-only behaviour-cloning baseline ([`ImageBc`]).
    ImageBc,
    /// A keyframe model or an ensemble of them ([`KeyframeEnsemble`]), in
    /// [`ModelSource::weights_dir`].
    KeyframeEnsemble,
}

/// A model folder read once: where it is, the adapter applied to it, and what it holds.
#[derive(Debug, Clone, PartialEq)]
pub struct ModelSource {
    /// The model folder (the binary resolves its default, `$LLARVA_MODEL` or the checkout's
    /// `models/llarva-tiny`, before it asks).
    pub dir: PathBuf,
    /// The adapter folder: the LoRA adapter of a LLaVA model, or the keyframe model that is the
    /// folder's adapter; `None` for the bare base, an image-BC network or a folder that is a
    /// keyframe model itself.
    pub adapter: Option<PathBuf>,
    /// What the folder (or its adapter) holds.
    pub kind: ModelKind,
}

impl ModelSource {
    /// Reads the folder `model` names with the adapter `adapter` names (as given with
    /// `--model` and `--adapter`: a folder, the name of one under the model's `adapters/`,
    /// `none`, or by default the one its `default_adapter` file names). For
    /// [`PolicyChoice::Model`], a folder or adapter that holds a keyframe model is
    /// [`ModelKind::KeyframeEnsemble`] (a keyframe folder's own adapters are not looked at),
    /// anything else [`ModelKind::Llarva`]. No weights are read.
    ///
    /// # Errors
    /// No model folder given or found; an adapter that does not resolve; a missing model
    /// folder; a prompt-settings file that does not parse; for [`PolicyChoice::ImageBc`], no
    /// `model` or an `adapter`. Each names the folder or flag at fault.
    pub fn resolve(
        choice: PolicyChoice,
        model: Option<&Path>,
        adapter: Option<&Path>,
    ) -> anyhow::Result<ModelSource> {
        if choice == PolicyChoice::ImageBc {
            let Some(dir) = model else {
                anyhow::bail!(
                    "--policy image-bc needs --model DIR (a folder from `llarva image-bc`)"
                );
            };
            if adapter.is_some() {
                anyhow::bail!("--adapter is read only with --policy model");
            }
            return Ok(ModelSource {
                dir: dir.to_path_buf(),
                adapter: None,
                kind: ModelKind::ImageBc,
            });
        }
        let dir = crate::models::resolve(model)?;
        if KeyframeEnsemble::is_saved_in(&dir) {
            return Ok(ModelSource {
                dir,
                adapter: None,
                kind: ModelKind::KeyframeEnsemble,
            });
        }
        let choice = AdapterChoice::from_arg(adapter);
        let by_task = llarva_model::wants_by_task(&dir, &choice)?;
        let adapter = llarva_model::resolve_adapter(&dir, &choice)?;
        if adapter
            .as_deref()
            .is_some_and(KeyframeEnsemble::is_saved_in)
        {
            return Ok(ModelSource {
                dir,
                adapter,
                kind: ModelKind::KeyframeEnsemble,
            });
        }
        // Said here rather than at the load: a missing folder would otherwise pass for one with
        // the default prompt settings, and eval would pick its control mode from them.
        if !dir.is_dir() {
            return Err(llarva_model::ModelError::MissingFolder {
                what: "model",
                path: dir,
            }
            .into());
        }
        let spec = PromptSpec::find(&dir, adapter.as_deref())?;
        Ok(ModelSource {
            dir,
            adapter,
            kind: ModelKind::Llarva { spec, by_task },
        })
    }

    /// The folder the weights are read from: the keyframe model's (the folder or its
    /// adapter), else the model folder (a LLaVA model's adapter is applied on top of it).
    pub fn weights_dir(&self) -> &Path {
        match (&self.kind, &self.adapter) {
            (ModelKind::KeyframeEnsemble, Some(adapter)) => adapter,
            _ => &self.dir,
        }
    }

    /// The control mode the model was trained for, when it was trained for exactly one the
    /// simulator runs (a LLaVA model's prompt settings; a keyframe model is always keyframe
    /// control); `None` for the image-BC baseline, whose folder does not say.
    pub fn trained_control(&self) -> Option<ControlMode> {
        match &self.kind {
            ModelKind::KeyframeEnsemble => Some(ControlMode::EndEffectorKeyframe),
            ModelKind::ImageBc => None,
            ModelKind::Llarva { spec, .. } => {
                let mut modes = spec.controls.keys().filter_map(|text| {
                    crate::control::mode(&llarva_prompt::ControlPhrase::from_text(text))
                });
                match (modes.next(), modes.next()) {
                    (Some(only), None) => Some(only),
                    _ => None,
                }
            }
        }
    }

    /// Loads the model into its policy for an evaluation in `config`, warning once when the
    /// evaluation's robot or control mode is not among the ones a LLaVA model was trained on.
    ///
    /// # Errors
    /// Weights that do not load (naming the folder); a keyframe model outside keyframe
    /// control; a LLaVA prompt spec that asks for no action; an image-BC network that regresses
    /// no action.
    pub fn load(&self, config: &EnvConfig) -> anyhow::Result<LoadedPolicy> {
        match &self.kind {
            ModelKind::ImageBc => self
                .load_image_bc()
                .map(|p| LoadedPolicy::ImageBc(Box::new(p))),
            ModelKind::KeyframeEnsemble => self
                .load_keyframe(config)
                .map(|p| LoadedPolicy::Keyframe(Box::new(p))),
            ModelKind::Llarva { spec, by_task } => self
                .load_llarva(spec, *by_task, config)
                .map(|p| LoadedPolicy::Llarva(Box::new(p))),
        }
    }

    fn load_image_bc(&self) -> anyhow::Result<ImageBcPolicy> {
        let dir = &self.dir;
        let model = ImageBc::load(dir, false)
            .with_context(|| format!("cannot load the image-BC model in {}", dir.display()))?;
        if model.config().action_dim == 0 {
            anyhow::bail!(
                "{} regresses no action (it was trained with --trace-only): it cannot act",
                dir.display()
            );
        }
        Ok(ImageBcPolicy::new(model))
    }

    fn load_keyframe(&self, config: &EnvConfig) -> anyhow::Result<KeyframePolicy> {
        let dir = self.weights_dir();
        if !config.control.is_keyframe() {
            anyhow::bail!(
                "{} is a keyframe model: it drives keyframe control, not {} (pass --control keyframe, or --adapter rlbench for the per-step model)",
                dir.display(),
                config.control
            );
        }
        let net = KeyframeEnsemble::load(dir, &Device::Cpu)
            .with_context(|| format!("cannot load the keyframe model in {}", dir.display()))?;
        tracing::info!(
            "keyframe model loaded from {} ({} member(s))",
            dir.display(),
            net.members().len()
        );
        Ok(KeyframePolicy::new(net))
    }

    fn load_llarva(
        &self,
        spec: &PromptSpec,
        by_task: bool,
        config: &EnvConfig,
    ) -> anyhow::Result<LlarvaPolicy> {
        let (model_dir, adapter) = (&self.dir, &self.adapter);
        let mut models = match by_task {
            true => TaskModels::ByTask(Box::new(TaskAdapters::open(model_dir, &Device::Cpu)?)),
            false => TaskModels::One(Box::new(llarva_model::load_with_adapter(
                model_dir,
                adapter.as_deref(),
                &Device::Cpu,
            )?)),
        };
        // Two decoding threads where the machine has a core to spare; the answers are the same.
        models.set_decode_threads(DecodeThreads::for_machine());
        if spec.steps == 0 {
            anyhow::bail!(
                "the prompt spec of {} asks for n = 0 actions per answer; it must be at least 1",
                adapter.as_deref().unwrap_or(model_dir).display()
            );
        }
        let control = phrase(config.control).to_string();
        if !spec.controls.is_empty() && !spec.controls.contains_key(&control) {
            let known: Vec<&str> = spec.controls.keys().map(String::as_str).collect();
            tracing::warn!(
                "the model was trained on {} control, not {control:?}: expect poor actions",
                known.join(", ")
            );
        }
        let robot = config.robot.name();
        if !spec.robots.is_empty() && !spec.robots.contains_key(robot) {
            let known: Vec<&str> = spec.robots.keys().map(String::as_str).collect();
            tracing::warn!(
                "the model was trained on the {} robot(s), not the {robot}: expect poor actions",
                known.join(", ")
            );
        }
        tracing::info!(
            history = spec.history,
            steps = spec.steps,
            trace = spec.trace,
            adapter = ?adapter,
            "model loaded from {}",
            model_dir.display()
        );
        Ok(LlarvaPolicy::with_models(models, spec.clone()))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::policy::ModelEpisodeStats;
    use llarva_sim::Policy;

    fn shipped() -> PathBuf {
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../models/llarva-tiny")
    }

    fn resolve(model: &Path, adapter: Option<&str>) -> ModelSource {
        ModelSource::resolve(PolicyChoice::Model, Some(model), adapter.map(Path::new))
            .unwrap_or_else(|e| panic!("{e:#}"))
    }

    fn config(control: ControlMode) -> EnvConfig {
        EnvConfig {
            control,
            render_images: false,
            ..EnvConfig::default()
        }
    }

    #[test]
    fn the_shipped_folder_gives_its_default_adapter_the_keyframe_ensemble() {
        let source = resolve(&shipped(), None);
        assert_eq!(source.kind, ModelKind::KeyframeEnsemble);
        assert_eq!(source.dir, shipped());
        let adapter = source.adapter.clone().unwrap_or_default();
        assert!(adapter.ends_with("adapters/keyframe"), "{adapter:?}");
        assert_eq!(source.weights_dir(), adapter);
        assert_eq!(
            source.trained_control(),
            Some(ControlMode::EndEffectorKeyframe)
        );
    }

    #[test]
    fn a_keyframe_folder_itself_is_the_keyframe_ensemble_with_no_adapter() {
        let dir = shipped().join("adapters/keyframe");
        // Its adapters are not looked at: a name that resolves to nothing is no error.
        let source = resolve(&dir, Some("no-such-adapter"));
        assert_eq!(source.kind, ModelKind::KeyframeEnsemble);
        assert_eq!(source.adapter, None);
        assert_eq!(source.weights_dir(), dir);
    }

    #[test]
    fn adapter_none_and_a_lora_adapter_give_the_llava_model() {
        let bare = resolve(&shipped(), Some(llarva_model::NO_ADAPTER));
        assert!(matches!(bare.kind, ModelKind::Llarva { .. }), "{bare:?}");
        assert_eq!(bare.adapter, None);
        assert_eq!(bare.weights_dir(), shipped());

        let rlbench = resolve(&shipped(), Some("rlbench"));
        let ModelKind::Llarva { spec, .. } = &rlbench.kind else {
            panic!("{rlbench:?}");
        };
        assert_eq!(
            spec,
            &PromptSpec::find(&shipped(), rlbench.adapter.as_deref())
                .unwrap_or_else(|e| panic!("{e}"))
        );
        assert!(rlbench
            .adapter
            .as_deref()
            .is_some_and(|a| a.ends_with("adapters/rlbench")));
        assert_eq!(rlbench.trained_control(), Some(ControlMode::JointVelocity));
    }

    #[test]
    fn a_missing_folder_or_adapter_is_an_error_naming_it() {
        let missing = std::env::temp_dir().join("llarva-no-such-model-folder");
        let err = ModelSource::resolve(PolicyChoice::Model, Some(&missing), None)
            .expect_err("a missing folder resolves to nothing");
        assert!(
            format!("{err:#}").contains("llarva-no-such-model-folder"),
            "{err:#}"
        );
        let err = ModelSource::resolve(
            PolicyChoice::Model,
            Some(&shipped()),
            Some(Path::new("no-such-adapter")),
        )
        .expect_err("a missing adapter resolves to nothing");
        assert!(format!("{err:#}").contains("no-such-adapter"), "{err:#}");
    }

    #[test]
    fn the_image_bc_baseline_needs_its_folder_and_no_adapter() {
        let err =
            ModelSource::resolve(PolicyChoice::ImageBc, None, None).expect_err("no folder given");
        assert!(format!("{err:#}").contains("--model"), "{err:#}");
        let err = ModelSource::resolve(
            PolicyChoice::ImageBc,
            Some(&shipped()),
            Some(Path::new("rlbench")),
        )
        .expect_err("an adapter given");
        assert!(format!("{err:#}").contains("--adapter"), "{err:#}");
        let source = ModelSource::resolve(PolicyChoice::ImageBc, Some(&shipped()), None)
            .unwrap_or_else(|e| panic!("{e:#}"));
        assert_eq!(source.kind, ModelKind::ImageBc);
        assert_eq!(source.trained_control(), None);
    }

    #[test]
    fn by_task_gives_the_llava_model_with_every_adapter_of_the_folder() {
        let root = tempfile::tempdir().unwrap_or_else(|e| panic!("{e}"));
        let model = root.path().join("model");
        let adapter = model.join("adapters/drawers");
        std::fs::create_dir_all(&adapter).unwrap_or_else(|e| panic!("{e}"));
        let copy = |from: &Path, to: &Path, files: &[&str]| {
            for file in files {
                std::fs::copy(from.join(file), to.join(file)).unwrap_or_else(|e| panic!("{e}"));
            }
        };
        let base = ["config.json", "model.safetensors", "tokenizer.json"];
        copy(&shipped(), &model, &base);
        copy(
            &shipped(),
            &model,
            &["normalization.json", "llarva_prompt.json"],
        );
        let rlbench = shipped().join("adapters/rlbench");
        let parts = ["adapter_config.json", "adapter_model.safetensors"];
        copy(&rlbench, &adapter, &parts);
        copy(
            &rlbench,
            &adapter,
            &["normalization.json", "llarva_prompt.json"],
        );
        let source = resolve(&model, Some(llarva_model::BY_TASK));
        assert!(
            matches!(source.kind, ModelKind::Llarva { by_task: true, .. }),
            "{source:?}"
        );
        assert_eq!(source.adapter, None);
        let policy = source
            .load(&config(ControlMode::JointVelocity))
            .unwrap_or_else(|e| panic!("{e:#}"));
        assert!(matches!(policy, LoadedPolicy::Llarva(_)), "{policy:?}");
        // Without adapters there is nothing to choose from: the error says how to train one.
        std::fs::remove_dir_all(&adapter).unwrap_or_else(|e| panic!("{e}"));
        let empty = resolve(&model, Some(llarva_model::BY_TASK));
        let err = empty
            .load(&config(ControlMode::JointVelocity))
            .expect_err("no adapter to choose");
        assert!(format!("{err:#}").contains("llarva fine-tune"), "{err:#}");
    }

    #[test]
    fn each_kind_loads_into_its_own_policy() {
        let keyframe = resolve(&shipped(), None);
        let err = keyframe
            .load(&config(ControlMode::JointVelocity))
            .expect_err("a keyframe model outside keyframe control");
        assert!(format!("{err:#}").contains("--control keyframe"), "{err:#}");
        let policy = keyframe
            .load(&config(ControlMode::EndEffectorKeyframe))
            .unwrap_or_else(|e| panic!("{e:#}"));
        assert!(matches!(policy, LoadedPolicy::Keyframe(_)), "{policy:?}");
        assert_eq!(policy.duplicate().name(), "model");

        let bare = resolve(&shipped(), Some(llarva_model::NO_ADAPTER));
        let mut policy = bare
            .load(&config(ControlMode::JointVelocity))
            .unwrap_or_else(|e| panic!("{e:#}"));
        policy.keep_traces(true);
        let LoadedPolicy::Llarva(llava) = &policy else {
            panic!("{policy:?}");
        };
        assert_eq!(
            llava.spec(),
            &PromptSpec::find(&shipped(), None).unwrap_or_default()
        );
        assert_eq!(policy.stats(), &ModelEpisodeStats::default());

        // The shipped folder is no image-BC network: the error names it.
        let image_bc = ModelSource::resolve(PolicyChoice::ImageBc, Some(&shipped()), None)
            .unwrap_or_else(|e| panic!("{e:#}"));
        let err = image_bc
            .load(&config(ControlMode::JointVelocity))
            .expect_err("not an image-BC folder");
        assert!(format!("{err:#}").contains("llarva-tiny"), "{err:#}");
    }
}
