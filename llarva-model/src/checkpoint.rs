//! Checkpoints as Hugging Face folders: `config.json`, `model.safetensors` (or shards),
//! `tokenizer.json`, `normalization.json`, and LoRA adapters in PEFT's layout
//! (`adapter_config.json`, `adapter_model.safetensors`, keys
//! `base_model.model.<module path>.lora_A.weight`), so adapters move between this crate and
//! Python tools. Every file is written atomically: a temporary file, then a rename.
use std::collections::BTreeMap;
use std::path::Path;

use candle_core::{Device, Tensor};
use llarva_nn::{
    files_bytes, inside_folder, read_folder_text, read_weights, read_weights_in, safetensors_bytes,
    write_atomic, write_json, ParamStore, Precision, MAX_JSON_BYTES,
};
use serde::{Deserialize, Serialize};

use crate::config::LlarvaConfig;
use crate::error::{ModelError, Result};
use crate::model::{Adapter, Llarva, PROJECTOR};
use crate::stats::NormStats;
use crate::tokenizer::Tokenizer;
use llarva_nn::LoraConfig;

/// The prefix PEFT puts before every module path.
pub const PEFT_PREFIX: &str = "base_model.model.";
/// PEFT's `adapter_config.json`.
///
/// Every key that changes the arithmetic is read or refused: a key this crate does not
/// implement (DoRA, rsLoRA, per-module ranks, LoRA biases, ...) is accepted only at its
/// neutral value (`null`, `false`, `{}`, `[]`), otherwise [`AdapterConfig::check`] names it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct AdapterConfig {
    /// Always `LORA`.
    pub peft_type: String,
    /// Always `CAUSAL_LM`.
    #[serde(default)]
    pub task_type: Option<String>,
    /// The rank.
    pub r: usize,
    /// The scale numerator.
    pub lora_alpha: f64,
    /// Dropout on the adapter's input.
    #[serde(default)]
    pub lora_dropout: f32,
    /// The Linears that carry an adapter: a list of names or path suffixes, or a regular
    /// expression on module paths.
    pub target_modules: TargetModules,
    /// Modules trained fully and saved with the adapter (the projector).
    #[serde(default)]
    pub modules_to_save: Option<Vec<String>>,
    /// `none`.
    #[serde(default)]
    pub bias: Option<String>,
    /// The base model's folder or hub id.
    #[serde(default)]
    pub base_model_name_or_path: Option<String>,
    /// Every other key PEFT writes, kept so that [`AdapterConfig::check`] can refuse what
    /// changes the arithmetic.
    #[serde(flatten)]
    pub other: serde_json::Map<String, serde_json::Value>,
}

/// PEFT's `target_modules`: a list of module names (or path suffixes), or one regular
/// expression that a module's whole path must match.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(untagged)]
pub enum TargetModules {
    /// Module names or path suffixes (`q_proj`, `layers.0.self_attn.q_proj`).
    List(Vec<String>),
    /// A regular expression on module paths, as PEFT reads a string. This crate takes the
    /// modules it selected from the weights the adapter holds.
    Pattern(String),
}

/// The key layout of a written PEFT adapter: the module names of the transformers llava-hf
/// model that peft loads it onto.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum PeftLayout {
    /// transformers 4.x before 4.52: `language_model.model.layers.N.*`,
    /// `multi_modal_projector.*` (this crate's own names).
    Transformers4,
    /// transformers 4.52 and later, and 5.x: `model.language_model.layers.N.*`,
    /// `model.multi_modal_projector.*`, `lm_head`. The default: today's.
    #[default]
    Transformers5,
}

impl PeftLayout {
    /// A module or weight path in this layout, from this crate's name.
    ///
    /// ```
    /// use llarva_model::PeftLayout;
    /// let ours = "language_model.model.layers.0.self_attn.q_proj";
    /// assert_eq!(PeftLayout::Transformers4.name(ours), ours);
    /// assert_eq!(PeftLayout::Transformers5.name(ours), "model.language_model.layers.0.self_attn.q_proj");
    /// assert_eq!(PeftLayout::Transformers5.name("multi_modal_projector.linear_1.weight"), "model.multi_modal_projector.linear_1.weight");
    /// ```
    pub fn name(self, ours: &str) -> String {
        match self {
            PeftLayout::Transformers4 => ours.to_string(),
            PeftLayout::Transformers5 => {
                const MAP: [(&str, &str); 4] = [
                    ("language_model.model.", "model.language_model."),
                    ("language_model.lm_head", "lm_head"),
                    ("multi_modal_projector.", "model.multi_modal_projector."),
                    ("vision_tower.", "model.vision_tower."),
                ];
                MAP.iter()
                    .find_map(|(from, to)| {
                        ours.strip_prefix(from).map(|rest| format!("{to}{rest}"))
                    })
                    .unwrap_or_else(|| ours.to_string())
            }
        }
    }

    /// The layout a command-line value names: `transformers4` (or `4`), `transformers5` (or `5`).
    ///
    /// # Errors
    /// [`ModelError::Config`] naming the value.
    pub fn from_arg(arg: &str) -> Result<PeftLayout> {
        match arg {
            "transformers4" | "4" => Ok(PeftLayout::Transformers4),
            "transformers5" | "5" => Ok(PeftLayout::Transformers5),
            other => Err(ModelError::Config(format!(
                "PEFT layout {other:?}: expected transformers4 or transformers5"
            ))),
        }
    }
}

/// Keys of `adapter_config.json` that do not change what the adapter computes at inference.
const HARMLESS_ADAPTER_KEYS: [&str; 10] = [
    "auto_mapping",
    "revision",
    "inference_mode",
    "init_lora_weights",
    "peft_version",
    "megatron_core",
    "qalora_group_size",
    "loftq_config",
    "ensure_weight_tying",
    "runtime_config",
];

impl AdapterConfig {
    /// The PEFT file for a LoRA config, in [`PeftLayout::default`]'s names.
    pub fn from_lora(lora: &LoraConfig) -> AdapterConfig {
        AdapterConfig::for_layout(lora, PeftLayout::default())
    }

    /// The PEFT file for a LoRA config, for peft to load onto the llava-hf model of `layout`.
    /// `target_modules` is a regular expression on that model's module paths that selects the
    /// decoder's Linears alone: a plain list (`q_proj`, ...) would also match the CLIP tower's
    /// `q_proj`, `k_proj` and `v_proj` in peft.
    ///
    /// ```
    /// use llarva_model::{AdapterConfig, LoraConfig, PeftLayout, TargetModules};
    /// let config = AdapterConfig::for_layout(&LoraConfig::new(4, 8.0), PeftLayout::Transformers5);
    /// let TargetModules::Pattern(p) = &config.target_modules else { panic!() };
    /// assert!(p.starts_with(r"model\.language_model\.layers\.\d+\."), "{p}");
    /// ```
    pub fn for_layout(lora: &LoraConfig, layout: PeftLayout) -> AdapterConfig {
        let escape = |s: &str| s.replace('.', r"\.");
        let pattern = match &lora.modules {
            Some(modules) => modules
                .iter()
                .map(|m| escape(&layout.name(m)))
                .collect::<Vec<_>>()
                .join("|"),
            None => {
                let (layer_names, others): (Vec<&String>, Vec<&String>) = lora
                    .target_modules
                    .iter()
                    .partition(|t| LoraConfig::ALL_DECODER_LINEARS.contains(&t.as_str()));
                let root = escape(&layout.name("language_model.model.layers."));
                let mut alternatives = Vec::new();
                if !layer_names.is_empty() {
                    let names: Vec<&str> = layer_names.iter().map(|s| s.as_str()).collect();
                    alternatives.push(format!(
                        r"{root}\d+\.(self_attn|mlp)\.({})",
                        names.join("|")
                    ));
                }
                for other in others {
                    let ours = if other == "lm_head" {
                        "language_model.lm_head".to_string()
                    } else {
                        format!("language_model.model.{other}")
                    };
                    alternatives.push(escape(&layout.name(&ours)));
                }
                alternatives.join("|")
            }
        };
        AdapterConfig {
            peft_type: "LORA".into(),
            task_type: Some("CAUSAL_LM".into()),
            r: lora.r,
            lora_alpha: lora.lora_alpha,
            lora_dropout: lora.lora_dropout,
            target_modules: TargetModules::Pattern(pattern),
            modules_to_save: Some(vec![PROJECTOR.into()]),
            bias: Some("none".into()),
            base_model_name_or_path: None,
            other: serde_json::Map::new(),
        }
    }

    /// The LoRA config it describes; `modules` are the exact modules, for a pattern.
    pub fn lora(&self, modules: Option<std::collections::BTreeSet<String>>) -> LoraConfig {
        LoraConfig {
            r: self.r,
            lora_alpha: self.lora_alpha,
            lora_dropout: self.lora_dropout,
            target_modules: match &self.target_modules {
                TargetModules::List(list) => list.clone(),
                TargetModules::Pattern(_) => Vec::new(),
            },
            modules,
        }
    }

    /// Refuses what this crate would compute differently from PEFT: another `peft_type`, a
    /// `bias` other than `none`, and any key outside the ones it reads at a value other than
    /// its neutral one (`use_dora: true`, a `rank_pattern`, `layers_to_transform`, ...).
    ///
    /// # Errors
    /// [`ModelError::Config`] naming the key and its value.
    pub fn check(&self) -> Result<()> {
        if self.peft_type != "LORA" {
            return Err(ModelError::Config(format!(
                "peft_type {:?} is not LORA",
                self.peft_type
            )));
        }
        if self.bias.as_deref().is_some_and(|b| b != "none") {
            return Err(ModelError::Config(format!(
                "bias {:?}: only \"none\" is implemented",
                self.bias
            )));
        }
        // The rank, the scale and the dropout in their domains (issue 42).
        self.lora(None).check().map_err(ModelError::Config)?;
        for (key, value) in &self.other {
            let neutral = match value {
                serde_json::Value::Null | serde_json::Value::Bool(false) => true,
                serde_json::Value::Object(map) => map.is_empty(),
                serde_json::Value::Array(list) => list.is_empty(),
                _ => false,
            };
            if !neutral && !HARMLESS_ADAPTER_KEYS.contains(&key.as_str()) {
                return Err(ModelError::Config(format!(
                    "{key} = {value} changes what the adapter computes, and llarva does not \
                     implement it (only plain LoRA: {key} must be null, false or empty)"
                )));
            }
        }
        Ok(())
    }
}

impl Llarva {
    /// Saves the model to `dir`: `config.json`, `model.safetensors` (the base weights, current
    /// values), `tokenizer.json`, `normalization.json` when it has statistics, and the adapter
    /// in PEFT's layout when it has one.
    ///
    /// # Errors
    /// [`ModelError::Io`] naming the file.
    pub fn save(&self, dir: impl AsRef<Path>) -> Result<()> {
        let dir = dir.as_ref();
        std::fs::create_dir_all(dir).map_err(|e| ModelError::io(dir, e))?;
        write_json(&dir.join("config.json"), self.config())?;
        let path = dir.join("model.safetensors");
        write_atomic(&path, &safetensors_bytes(&self.base_tensors()?, &path)?)?;
        write_atomic(
            &dir.join("tokenizer.json"),
            self.tokenizer().to_json()?.as_bytes(),
        )?;
        let stats_path = dir.join("normalization.json");
        match self.stats() {
            Some(stats) => write_json(&stats_path, stats)?,
            None if stats_path.exists() => {
                std::fs::remove_file(&stats_path).map_err(|e| ModelError::io(&stats_path, e))?
            }
            None => {}
        }
        if self.adapter().is_some() {
            self.save_adapter(dir)?;
        }
        Ok(())
    }

    /// Saves the adapter to `dir` in PEFT's layout: `adapter_config.json` and
    /// `adapter_model.safetensors` with keys `base_model.model.<module path>.lora_A.weight`
    /// (and the projector's weights as `modules_to_save`), module paths as transformers 5.x
    /// names them ([`PeftLayout::default`]; [`Llarva::save_adapter_as`] picks another).
    ///
    /// # Errors
    /// [`ModelError::Config`] when the model has no adapter, [`ModelError::Io`].
    pub fn save_adapter(&self, dir: impl AsRef<Path>) -> Result<()> {
        self.save_adapter_as(dir, PeftLayout::default())
    }

    /// [`Llarva::save_adapter`] in the key layout that peft loads onto the llava-hf model of
    /// the transformers version `layout` names. Either layout loads back here.
    ///
    /// # Errors
    /// As [`Llarva::save_adapter`].
    pub fn save_adapter_as(&self, dir: impl AsRef<Path>, layout: PeftLayout) -> Result<()> {
        let dir = dir.as_ref();
        let adapter = self
            .adapter()
            .ok_or_else(|| ModelError::Config("the model has no adapter to save".into()))?;
        std::fs::create_dir_all(dir).map_err(|e| ModelError::io(dir, e))?;
        write_json(
            &dir.join("adapter_config.json"),
            &AdapterConfig::for_layout(&adapter.config, layout),
        )?;
        let tensors: BTreeMap<String, Tensor> = adapter
            .store
            .tensors()?
            .into_iter()
            .map(|(k, v)| (format!("{PEFT_PREFIX}{}", layout.name(&k)), v))
            .collect();
        let path = dir.join("adapter_model.safetensors");
        Ok(write_atomic(&path, &safetensors_bytes(&tensors, &path)?)?)
    }

    /// Loads a folder written by [`Llarva::save`], or a llava-hf folder (`config.json` with
    /// llava-hf keys, `model.safetensors` or `model-*.safetensors` shards, `tokenizer.json`).
    /// An adapter in the folder (`adapter_config.json`) is loaded too. The base is frozen;
    /// use [`Llarva::load_trainable`] to train every weight.
    ///
    /// # Errors
    /// [`ModelError::Io`], [`ModelError::Json`] or [`ModelError::Config`] naming the file;
    /// [`ModelError::Candle`] naming a missing weight.
    ///
    /// The weight matrices are held in f16 when the weight files take more than
    /// [`Precision::AUTO_HALF_BYTES`] (a 7B model), else in f32; [`Llarva::load_in`] chooses.
    pub fn load(dir: impl AsRef<Path>, device: &Device) -> Result<Llarva> {
        Llarva::load_with(dir.as_ref(), device, false, Precision::Auto)
    }

    /// [`Llarva::load`] with the weight matrices held in `precision`.
    ///
    /// ```
    /// use candle_core::Device;
    /// use llarva_model::{Llarva, Precision};
    /// let dir = concat!(env!("CARGO_MANIFEST_DIR"), "/../models/llarva-tiny");
    /// let half = Llarva::load_in(dir, &Device::Cpu, Precision::F16)?;
    /// let full = Llarva::load(dir, &Device::Cpu)?;
    /// assert!(half.weight_bytes() * 10 < full.weight_bytes() * 6);
    /// # Ok::<(), llarva_model::ModelError>(())
    /// ```
    ///
    /// # Errors
    /// As [`Llarva::load`].
    pub fn load_in(dir: impl AsRef<Path>, device: &Device, precision: Precision) -> Result<Llarva> {
        Llarva::load_with(dir.as_ref(), device, false, precision)
    }

    /// [`Llarva::load`] with every base weight a trainable variable.
    ///
    /// # Errors
    /// As [`Llarva::load`].
    pub fn load_trainable(dir: impl AsRef<Path>, device: &Device) -> Result<Llarva> {
        Llarva::load_with(dir.as_ref(), device, true, Precision::F32)
    }

    fn load_with(
        dir: &Path,
        device: &Device,
        trainable: bool,
        precision: Precision,
    ) -> Result<Llarva> {
        let precision = if trainable { Precision::F32 } else { precision };
        // The folder's files stay inside it, and are regular files read under a cap
        // (`llarva_nn::inside_folder`, issue 42).
        let config_path = dir.join("config.json");
        let text = read_folder_text(dir, "config.json", MAX_JSON_BYTES)?;
        let json: serde_json::Value =
            serde_json::from_str(&text).map_err(|source| ModelError::Json {
                path: config_path.clone(),
                source,
            })?;
        let layout = if crate::llava_original::is_original(&json) {
            Layout::Original
        } else {
            Layout::LlavaHf
        };
        let (config, tokenizer, tensors) = match layout {
            Layout::Original => {
                let original = crate::llava_original::load(dir, &json, device, precision)?;
                (original.config, original.tokenizer, original.tensors)
            }
            Layout::LlavaHf => {
                let config = LlarvaConfig::from_json(&text, &config_path)?;
                let tokenizer = Tokenizer::from_file(inside_folder(dir, "tokenizer.json")?)?;
                let mut tensors = BTreeMap::new();
                let files = llarva_nn::weight_files(dir)?;
                let half = precision.half_for(files_bytes(&files)?, false);
                for path in files {
                    tensors.extend(read_weights_in(&path, device, half)?);
                }
                (config, tokenizer, llava_hf_names(tensors))
            }
        };
        let stats_path = inside_folder(dir, "normalization.json")?;
        let stats = if stats_path.exists() {
            Some(NormStats::from_file(&stats_path)?)
        } else {
            None
        };
        let adapter = if dir.join("adapter_config.json").exists() {
            Some(with_projector(
                read_adapter(dir, device, layout)?,
                &tensors,
            )?)
        } else {
            None
        };
        Llarva::from_parts(
            config,
            tokenizer,
            ParamStore::from_tensors(tensors, trainable && adapter.is_none()),
            adapter,
            stats,
            device,
        )
    }

    /// The same model with the PEFT adapter in `dir` (replacing any it had), base frozen; it
    /// decodes on the threads this one does ([`Llarva::decode_threads`]).
    ///
    /// # Errors
    /// As [`Llarva::load`].
    pub fn with_adapter_from(&self, dir: impl AsRef<Path>) -> Result<Llarva> {
        let base = self.base_tensors()?;
        let adapter = with_projector(
            read_adapter(dir.as_ref(), self.device(), Layout::LlavaHf)?,
            &base,
        )?;
        let mut model = Llarva::from_parts(
            self.config().clone(),
            self.tokenizer().clone(),
            ParamStore::from_tensors(base, false),
            Some(adapter),
            self.stats().cloned(),
            self.device(),
        )?;
        model.share_decode_threads(self);
        Ok(model)
    }
}

/// The weight names a llava-hf folder uses, from any layout transformers writes:
///
/// - 4.x before 4.52: `vision_tower.vision_model.*`, `multi_modal_projector.*`,
///   `language_model.model.*`, `language_model.lm_head.*` (kept as they are);
/// - the composite layout of 4.52 and later (`model.vision_tower.*`,
///   `model.multi_modal_projector.*`, `model.language_model.*`, `lm_head.*`);
/// - a vision tower without its `vision_model.` level (`vision_tower.embeddings.*`, as 5.x
///   writes it); the convolutional tower's `vision_tower.conv.*` keep their names.
///
/// Other names pass through unchanged (a missing weight is then named when it is read).
pub(crate) fn llava_hf_names<T>(tensors: BTreeMap<String, T>) -> BTreeMap<String, T> {
    const COMPOSITE: [(&str, &str); 4] = [
        ("model.language_model.", "language_model.model."),
        ("lm_head.", "language_model.lm_head."),
        ("model.vision_tower.", "vision_tower."),
        ("model.multi_modal_projector.", "multi_modal_projector."),
    ];
    tensors
        .into_iter()
        .map(|(name, t)| {
            let name = COMPOSITE
                .iter()
                .find_map(|(from, to)| name.strip_prefix(from).map(|rest| format!("{to}{rest}")))
                .unwrap_or(name);
            let name = match name.strip_prefix("vision_tower.") {
                // The convolutional tower's weights (`vision_tower.conv.*`) are llarva-rs's own.
                Some(rest) if !rest.starts_with("vision_model.") && !rest.starts_with("conv.") => {
                    format!("vision_tower.vision_model.{rest}")
                }
                _ => name,
            };
            (name, t)
        })
        .collect()
}

/// The files of `dir` whose names start with `prefix` and end with `suffix`.
/// The vision encoder's Linears, which an adapter read from a file may adapt.
const VISION_LINEARS: [&str; 6] = ["q_proj", "k_proj", "v_proj", "out_proj", "fc1", "fc2"];

/// Which code base's weight names a folder uses.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Layout {
    /// transformers' llava-hf (every version's, [`llava_hf_names`]).
    LlavaHf,
    /// The original LLaVA code base's ([`crate::llava_original`]).
    Original,
}

fn read_adapter(dir: &Path, device: &Device, layout: Layout) -> Result<Adapter> {
    let config_path = dir.join("adapter_config.json");
    let text = read_folder_text(dir, "adapter_config.json", MAX_JSON_BYTES)?;
    let config: AdapterConfig = serde_json::from_str(&text).map_err(|source| ModelError::Json {
        path: config_path.clone(),
        source,
    })?;
    let named = |e: ModelError| ModelError::Config(format!("{}: {e}", config_path.display()));
    config.check().map_err(named)?;
    let safetensors = inside_folder(dir, "adapter_model.safetensors")?;
    let path = if safetensors.exists() || !dir.join("adapter_model.bin").exists() {
        safetensors
    } else {
        inside_folder(dir, "adapter_model.bin")?
    };
    let stripped: BTreeMap<String, Tensor> = read_weights(&path, device)?
        .into_iter()
        .map(|(k, v)| {
            // PEFT may insert the adapter name: `.lora_A.default.weight`.
            let k = k
                .strip_prefix(PEFT_PREFIX)
                .unwrap_or(&k)
                .replace(".default.", ".");
            (k, v)
        })
        .collect();
    let tensors = match layout {
        Layout::LlavaHf => llava_hf_names(stripped),
        Layout::Original => stripped
            .into_iter()
            .filter_map(|(k, v)| crate::llava_original::original_name(&k).map(|k| (k, v)))
            .collect(),
    };
    // The modules the file adapts, and whether the crate applies an adapter to each.
    let mut modules = std::collections::BTreeSet::new();
    for name in tensors.keys() {
        if let Some(module) = name
            .strip_suffix(".lora_A.weight")
            .or_else(|| name.strip_suffix(".lora_B.weight"))
        {
            modules.insert(module.to_string());
        } else if !name.starts_with(PROJECTOR) {
            return Err(ModelError::Config(format!(
                "{}: weight `{name}` is neither a LoRA matrix nor the projector; llarva would \
                 ignore it",
                path.display()
            )));
        }
    }
    // The adapter applies where its file has weights: a list matches the CLIP tower's
    // `q_proj` too in peft, and a pattern is whatever peft selected with it.
    let lora = config.lora(Some(modules.clone()));
    for module in &modules {
        let decoder_linear = module.starts_with("language_model.model.layers.")
            && LoraConfig::ALL_DECODER_LINEARS
                .iter()
                .any(|l| module.ends_with(&format!(".{l}")));
        let vision_linear = module.starts_with("vision_tower.vision_model.encoder.layers.")
            && VISION_LINEARS
                .iter()
                .any(|l| module.ends_with(&format!(".{l}")));
        if !decoder_linear && !vision_linear {
            return Err(ModelError::Config(format!(
                "{}: the adapter has LoRA weights for `{module}`; llarva adapts only the \
                 decoder's Linears ({}) and the vision encoder's ({}), so it would ignore them",
                path.display(),
                LoraConfig::ALL_DECODER_LINEARS.join(", "),
                VISION_LINEARS.join(", ")
            )));
        }
        let listed = match &config.target_modules {
            TargetModules::List(_) => config.lora(None).targets_path(module),
            TargetModules::Pattern(_) => true,
        };
        if !listed {
            return Err(ModelError::Config(format!(
                "{}: the adapter has LoRA weights for `{module}`, which target_modules in {} \
                 does not name",
                path.display(),
                config_path.display()
            )));
        }
    }
    Ok(Adapter {
        config: lora,
        store: ParamStore::from_tensors(tensors, true),
    })
}

/// `adapter` with the base's projector when its file holds none (PEFT adapters that train
/// only the LoRA matrices).
fn with_projector(adapter: Adapter, base: &BTreeMap<String, Tensor>) -> Result<Adapter> {
    let mut tensors = adapter.store.tensors()?;
    if tensors.keys().any(|k| k.starts_with(PROJECTOR)) {
        return Ok(adapter);
    }
    tensors.extend(
        base.iter()
            .filter(|(k, _)| k.starts_with(PROJECTOR))
            .map(|(k, v)| (k.clone(), v.clone())),
    );
    Ok(Adapter {
        config: adapter.config,
        store: ParamStore::from_tensors(tensors, true),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_transformers_layout_reads_as_llava_hf_names() {
        let names = |keys: &[&str]| -> Vec<String> {
            llava_hf_names(keys.iter().map(|k| (k.to_string(), ())).collect())
                .into_keys()
                .collect()
        };
        let want = [
            "language_model.lm_head.weight",
            "language_model.model.layers.0.self_attn.q_proj.weight",
            "multi_modal_projector.linear_1.weight",
            "vision_tower.vision_model.embeddings.patch_embedding.weight",
        ];
        // transformers 4.x before 4.52: unchanged.
        assert_eq!(names(&want), want);
        // The composite layout (4.52 and later).
        assert_eq!(
            names(&[
                "lm_head.weight",
                "model.language_model.layers.0.self_attn.q_proj.weight",
                "model.multi_modal_projector.linear_1.weight",
                "model.vision_tower.vision_model.embeddings.patch_embedding.weight",
            ]),
            want
        );
        // A vision tower without its vision_model level (5.x), in either layout.
        for tower in [
            "vision_tower.embeddings.patch_embedding.weight",
            "model.vision_tower.embeddings.patch_embedding.weight",
        ] {
            assert_eq!(names(&[tower]), [want[3]]);
        }
    }
}
