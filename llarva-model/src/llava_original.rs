//! Folders of the original LLaVA code base (`LlavaLlamaForCausalLM`, `model_type`
//! `llava_llama`), the layout of LLARVA's released checkpoints.
//!
//! Such a folder's `config.json` is a flat `LlamaConfig` plus LLaVA's `mm_*` keys. Its weights
//! are `model.embed_tokens`, `model.layers.N.*`, `model.norm`, `lm_head` and the projector
//! `model.mm_projector.{0,2}`; the CLIP vision tower is usually a folder of its own, named by
//! `mm_vision_tower`. A LoRA run's folder holds no base weights: a PEFT adapter whose
//! `base_model_name_or_path` names the base decoder's folder, and `non_lora_trainables.bin`
//! with the projector. PyTorch `.bin` files are read by candle's pickle reader, which builds
//! tensors from the archive and executes nothing.
//!
//! A folder or hub id is looked for as a path (absolute, or relative to the folder that names
//! it), then in the Hugging Face cache (`$HF_HUB_CACHE`, `$HF_HOME/hub` or
//! `~/.cache/huggingface/hub`, `models--<org>--<name>/snapshots/<revision>`).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use candle_core::{Device, Tensor};
use serde_json::Value;

use crate::config::LlarvaConfig;
use crate::error::{ModelError, Result};
use crate::tokenizer::{Tokenizer, IMAGE_TOKEN};
use llarva_nn::{files_bytes, read_weights_in, Precision};

/// Whether a `config.json` is in the original LLaVA layout (flat, with `mm_*` keys) rather
/// than llava-hf's (`text_config`, `vision_config`).
pub(crate) fn is_original(config: &Value) -> bool {
    config.get("text_config").is_none()
        && (config.get("mm_vision_tower").is_some()
            || config.get("model_type").and_then(Value::as_str) == Some("llava_llama"))
}

/// What an original folder loads as: the crate's config and tokenizer, and the base weights
/// under the crate's names.
pub(crate) struct Original {
    pub config: LlarvaConfig,
    pub tokenizer: Tokenizer,
    pub tensors: BTreeMap<String, Tensor>,
}

/// A crate weight name for an original LLaVA one; `None` for weights the model does not use
/// (CLIP's text half and heads).
pub(crate) fn original_name(name: &str) -> Option<String> {
    const MAP: [(&str, &str); 5] = [
        ("model.mm_projector.0.", "multi_modal_projector.linear_1."),
        ("model.mm_projector.2.", "multi_modal_projector.linear_2."),
        ("model.vision_tower.vision_tower.", "vision_tower."),
        ("model.", "language_model.model."),
        ("lm_head.", "language_model.lm_head."),
    ];
    MAP.iter()
        .find_map(|(from, to)| name.strip_prefix(from).map(|rest| format!("{to}{rest}")))
        .or_else(|| Some(name.to_string()))
}

/// A CLIP folder's weight name under the crate's `vision_tower.vision_model.`; `None` for
/// the text tower and the projection heads.
fn clip_name(name: &str) -> Option<String> {
    let rest = name.strip_prefix("vision_model.").unwrap_or(name);
    let unused = [
        "text_model.",
        "logit_scale",
        "visual_projection",
        "text_projection",
    ];
    if unused.iter().any(|u| rest.starts_with(u)) {
        return None;
    }
    Some(format!("vision_tower.vision_model.{rest}"))
}

/// The keys of `non_lora_trainables.bin` as the release strips them: a leading
/// `base_model.`, then a leading `model.` when the key starts `model.model.`.
fn non_lora_name(name: &str) -> String {
    let name = name.strip_prefix("base_model.").unwrap_or(name);
    match name.strip_prefix("model.") {
        Some(rest) if rest.starts_with("model.") => rest.to_string(),
        _ => name.to_string(),
    }
}

/// The folder a config names (`mm_vision_tower`, an adapter's `base_model_name_or_path`): a
/// path, absolute or relative to `from`, or a hub id in the Hugging Face cache `cache`.
pub(crate) fn find_folder(name: &str, from: &Path, cache: Option<&Path>) -> Option<PathBuf> {
    let path = Path::new(name);
    let local = if path.is_absolute() {
        path.to_path_buf()
    } else {
        from.join(path)
    };
    if local.is_dir() {
        return Some(local);
    }
    let repo = cache?.join(format!("models--{}", name.replace('/', "--")));
    let snapshots = repo.join("snapshots");
    if let Ok(main) = std::fs::read_to_string(repo.join("refs").join("main")) {
        let snapshot = snapshots.join(main.trim());
        if snapshot.is_dir() {
            return Some(snapshot);
        }
    }
    let mut all: Vec<PathBuf> = std::fs::read_dir(&snapshots)
        .ok()?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.is_dir())
        .collect();
    all.sort();
    all.pop()
}

/// The Hugging Face cache of this environment, if one is set or the default exists.
pub(crate) fn hub_cache() -> Option<PathBuf> {
    if let Some(dir) = std::env::var_os("HF_HUB_CACHE") {
        return Some(PathBuf::from(dir));
    }
    if let Some(home) = std::env::var_os("HF_HOME") {
        return Some(PathBuf::from(home).join("hub"));
    }
    std::env::var_os("HOME").map(|h| PathBuf::from(h).join(".cache/huggingface/hub"))
}

fn config_error(path: &Path, message: String) -> ModelError {
    ModelError::Config(format!("{}: {message}", path.display()))
}

fn read_json(path: &Path) -> Result<Value> {
    let text = llarva_nn::read_text_capped(path, llarva_nn::MAX_JSON_BYTES)?;
    serde_json::from_str(&text).map_err(|source| ModelError::Json {
        path: path.to_path_buf(),
        source,
    })
}

/// Refuses the original layout's settings that this crate does not implement, naming them.
fn check_settings(path: &Path, json: &Value) -> Result<()> {
    let text = |key: &str| json.get(key).and_then(Value::as_str);
    let flag = |key: &str| json.get(key).and_then(Value::as_bool).unwrap_or(false);
    match text("mm_projector_type").unwrap_or("linear") {
        "mlp2x_gelu" => {}
        other => {
            return Err(config_error(
                path,
                format!(
                    "mm_projector_type {other:?}: only \"mlp2x_gelu\" (LLaVA-1.5's, LLARVA's) \
                     is implemented"
                ),
            ))
        }
    }
    match text("mm_vision_select_feature").unwrap_or("patch") {
        "patch" => {}
        other => {
            return Err(config_error(
                path,
                format!("mm_vision_select_feature {other:?}: only \"patch\" is implemented"),
            ))
        }
    }
    for key in ["mm_use_im_start_end", "mm_use_im_patch_token"] {
        if flag(key) {
            return Err(config_error(
                path,
                format!("{key} true: only a single <image> token is implemented"),
            ));
        }
    }
    match text("image_aspect_ratio") {
        None | Some("pad") => {}
        Some(other) => {
            return Err(config_error(
                path,
                format!(
                    "image_aspect_ratio {other:?}: only \"pad\" (pad to a square with the \
                     mean colour, then resize) is implemented"
                ),
            ))
        }
    }
    Ok(())
}

/// Loads an original LLaVA folder: its config (`config_path`'s JSON, already read), the
/// vision tower it names, the base weights (its own, or the adapter's base folder's), and
/// the projector from `non_lora_trainables.bin` when the folder has one; matrices in f16
/// when `precision` says so for the decoder's weight files.
pub(crate) fn load(
    dir: &Path,
    json: &Value,
    device: &Device,
    precision: Precision,
) -> Result<Original> {
    let config_path = dir.join("config.json");
    check_settings(&config_path, json)?;
    let cache = hub_cache();
    // The decoder's weights: the folder's own, or those of the base an adapter names.
    let mut tensors = BTreeMap::new();
    let own = llarva_nn::weight_files(dir);
    let weights_dir = match own {
        Ok(_) => dir.to_path_buf(),
        Err(missing) => {
            let adapter = llarva_nn::inside_folder(dir, "adapter_config.json")?;
            let base = if adapter.exists() {
                read_json(&adapter)?
                    .get("base_model_name_or_path")
                    .and_then(Value::as_str)
                    .map(str::to_string)
            } else {
                None
            };
            match base {
                Some(base) => find_folder(&base, dir, cache.as_deref()).ok_or_else(|| {
                    config_error(
                        &adapter,
                        format!(
                            "base_model_name_or_path {base:?} is neither a folder (absolute or \
                             relative to {}) nor in the Hugging Face cache{}",
                            dir.display(),
                            cache
                                .as_ref()
                                .map(|c| format!(" {}", c.display()))
                                .unwrap_or_default()
                        ),
                    )
                })?,
                None => return Err(missing.into()),
            }
        }
    };
    let files = llarva_nn::weight_files(&weights_dir)?;
    let half = precision.half_for(files_bytes(&files)?, false);
    for path in files {
        for (name, t) in read_weights_in(&path, device, half)? {
            if let Some(name) = original_name(&name) {
                tensors.insert(name, t);
            }
        }
    }
    let non_lora = llarva_nn::inside_folder(dir, "non_lora_trainables.bin")?;
    if non_lora.exists() {
        for (name, t) in read_weights_in(&non_lora, device, half)? {
            if let Some(name) = original_name(&non_lora_name(&name)) {
                tensors.insert(name, t);
            }
        }
    }
    // The vision tower: in the checkpoint, or the CLIP folder `mm_vision_tower` names.
    let vision_config = if tensors.keys().any(|k| k.starts_with("vision_tower.")) {
        json.get("vision_config").cloned().unwrap_or(Value::Null)
    } else {
        let named = json
            .get("mm_vision_tower")
            .or_else(|| json.get("vision_tower"))
            .and_then(Value::as_str)
            .ok_or_else(|| {
                config_error(
                    &config_path,
                    "the checkpoint has no vision tower and mm_vision_tower names none".into(),
                )
            })?;
        let tower = find_folder(named, dir, cache.as_deref()).ok_or_else(|| {
            config_error(
                &config_path,
                format!(
                    "mm_vision_tower {named:?} is neither a folder (absolute or relative to {}) \
                     nor in the Hugging Face cache{}: download it (for LLaVA-1.5 and LLARVA, \
                     openai/clip-vit-large-patch14-336) or point mm_vision_tower at it",
                    dir.display(),
                    cache
                        .as_ref()
                        .map(|c| format!(" {}", c.display()))
                        .unwrap_or_default()
                ),
            )
        })?;
        for path in llarva_nn::weight_files(&tower)? {
            for (name, t) in read_weights_in(&path, device, half)? {
                if let Some(name) = clip_name(&name) {
                    tensors.insert(name, t);
                }
            }
        }
        let clip = read_json(&llarva_nn::inside_folder(&tower, "config.json")?)?;
        clip.get("vision_config").cloned().unwrap_or(clip)
    };
    let tokenizer_path = llarva_nn::inside_folder(dir, "tokenizer.json")?;
    if !tokenizer_path.exists() {
        return Err(config_error(
            &tokenizer_path,
            "missing: LLaVA folders ship the sentencepiece tokenizer.model; write tokenizer.json \
             once with transformers (AutoTokenizer.from_pretrained(DIR).save_pretrained(DIR))"
                .into(),
        ));
    }
    let (tokenizer, image_token) =
        Tokenizer::from_file(&tokenizer_path)?.with_special_token(IMAGE_TOKEN)?;
    let hf = serde_json::json!({
        "text_config": json,
        "vision_config": vision_config,
        "image_token_index": image_token,
        "projector_hidden_act": "gelu",
        "vision_feature_layer": json.get("mm_vision_select_layer").cloned().unwrap_or(Value::from(-1)),
    });
    let config: LlarvaConfig = serde_json::from_value(hf).map_err(|source| ModelError::Json {
        path: config_path.clone(),
        source,
    })?;
    Ok(Original {
        config,
        tokenizer,
        tensors,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn original_names_map_to_the_crates() {
        let map = |n: &str| original_name(n).unwrap_or_default();
        assert_eq!(
            map("model.layers.3.self_attn.q_proj.weight"),
            "language_model.model.layers.3.self_attn.q_proj.weight"
        );
        assert_eq!(map("lm_head.weight"), "language_model.lm_head.weight");
        assert_eq!(
            map("model.mm_projector.2.bias"),
            "multi_modal_projector.linear_2.bias"
        );
        assert_eq!(
            map("model.vision_tower.vision_tower.vision_model.pre_layrnorm.weight"),
            "vision_tower.vision_model.pre_layrnorm.weight"
        );
        assert_eq!(
            non_lora_name("base_model.model.model.mm_projector.0.weight"),
            "model.mm_projector.0.weight"
        );
        assert_eq!(
            clip_name("vision_model.embeddings.class_embedding").as_deref(),
            Some("vision_tower.vision_model.embeddings.class_embedding")
        );
        assert_eq!(
            clip_name("text_model.embeddings.token_embedding.weight"),
            None
        );
    }

    #[test]
    fn a_hub_id_is_found_in_the_cache_at_its_main_revision() {
        let cache = tempfile::tempdir().unwrap_or_else(|e| panic!("{e}"));
        let repo = cache
            .path()
            .join("models--openai--clip-vit-large-patch14-336");
        for rev in ["aaa", "bbb"] {
            std::fs::create_dir_all(repo.join("snapshots").join(rev))
                .unwrap_or_else(|e| panic!("{e}"));
        }
        std::fs::create_dir_all(repo.join("refs")).unwrap_or_else(|e| panic!("{e}"));
        std::fs::write(repo.join("refs/main"), "aaa\n").unwrap_or_else(|e| panic!("{e}"));
        let here = cache.path().join("elsewhere");
        let found = find_folder(
            "openai/clip-vit-large-patch14-336",
            &here,
            Some(cache.path()),
        );
        assert_eq!(found, Some(repo.join("snapshots/aaa")));
        assert_eq!(find_folder("openai/other", &here, Some(cache.path())), None);
        // A relative path wins over the cache.
        std::fs::create_dir_all(here.join("clip")).unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(
            find_folder("clip", &here, Some(cache.path())),
            Some(here.join("clip"))
        );
    }
}
