//! Checkpoints: save/load gives identical logits; PEFT adapters round-trip; merging an adapter
//! keeps the logits; a llava-hf folder written here loads and predicts.
#![allow(clippy::unwrap_used)]
mod common;

use common::max_diff;

use candle_core::{Device, Tensor};
use llarva_model::{Llarva, LoraConfig, TrainConfig, Trainer};

fn logits(model: &Llarva) -> Tensor {
    let example = &common::synthetic_examples(model, 1)[0];
    let ids: Vec<u32> = example
        .prompt
        .iter()
        .chain(&example.answer)
        .copied()
        .collect();
    model.logits(&example.image, &ids).unwrap()
}

fn lora_trained() -> Llarva {
    let model = common::micro_model(21, false)
        .with_new_adapter(LoraConfig::new(4, 8.0), 22)
        .unwrap();
    let examples = common::synthetic_examples(&model, 4);
    let config = TrainConfig {
        batch_size: 4,
        ..TrainConfig::default()
    };
    let mut trainer = Trainer::new(&model, config).unwrap();
    for _ in 0..3 {
        trainer.step(&model, &examples).unwrap();
    }
    model
}

#[test]
fn save_and_load_give_identical_logits() {
    let model = common::micro_model(20, true);
    let dir = tempfile::tempdir().unwrap();
    model.save(dir.path()).unwrap();
    for file in ["config.json", "model.safetensors", "tokenizer.json"] {
        assert!(dir.path().join(file).exists(), "{file}");
    }
    let back = Llarva::load(dir.path(), &Device::Cpu).unwrap();
    assert_eq!(max_diff(&logits(&model), &logits(&back)), 0.0);
    assert_eq!(back.config(), model.config());
    assert!(back.trainable_vars().is_empty());
    // No temporary files are left behind.
    let leftovers: Vec<_> = std::fs::read_dir(dir.path())
        .unwrap()
        .filter_map(|e| e.ok())
        .filter(|e| e.file_name().to_string_lossy().contains(".tmp"))
        .collect();
    assert!(leftovers.is_empty());
}

#[test]
fn peft_adapter_round_trips_and_merges() {
    let model = lora_trained();
    let dir = tempfile::tempdir().unwrap();
    model.save(dir.path()).unwrap();
    let config: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(dir.path().join("adapter_config.json")).unwrap(),
    )
    .unwrap();
    assert_eq!(config["peft_type"], "LORA");
    assert_eq!(config["r"], 4);
    let tensors =
        llarva_model::read_safetensors(&dir.path().join("adapter_model.safetensors"), &Device::Cpu)
            .unwrap();
    // transformers 5.x's names, the default.
    assert!(tensors.contains_key(
        "base_model.model.model.language_model.layers.0.self_attn.q_proj.lora_A.weight"
    ));
    assert!(tensors.contains_key("base_model.model.model.multi_modal_projector.linear_1.weight"));

    let back = Llarva::load(dir.path(), &Device::Cpu).unwrap();
    let (a, b) = (logits(&model), logits(&back));
    assert_eq!(max_diff(&a, &b), 0.0);

    // The adapter moved the logits, and merging keeps them within 1e-4.
    let base = Llarva::new(
        model.config().clone(),
        model.tokenizer().clone(),
        llarva_model::ParamStore::from_tensors(model.base_tensors().unwrap(), false),
        None,
        &Device::Cpu,
    )
    .unwrap();
    assert!(max_diff(&a, &logits(&base)) > 1e-4);
    let merged = model.merge_adapter().unwrap();
    assert!(merged.adapter().is_none());
    let diff = max_diff(&a, &logits(&merged));
    assert!(diff < 1e-4, "merged logits differ by {diff}");

    // The adapter alone applies to a base loaded separately.
    let adapter_dir = tempfile::tempdir().unwrap();
    model.save_adapter(adapter_dir.path()).unwrap();
    let applied = base.with_adapter_from(adapter_dir.path()).unwrap();
    assert_eq!(max_diff(&a, &logits(&applied)), 0.0);

    // So does one written in transformers 4.x's names.
    let old_dir = tempfile::tempdir().unwrap();
    model
        .save_adapter_as(old_dir.path(), llarva_model::PeftLayout::Transformers4)
        .unwrap();
    let tensors = llarva_model::read_safetensors(
        &old_dir.path().join("adapter_model.safetensors"),
        &Device::Cpu,
    )
    .unwrap();
    assert!(tensors.contains_key(
        "base_model.model.language_model.model.layers.0.self_attn.q_proj.lora_A.weight"
    ));
    let applied = base.with_adapter_from(old_dir.path()).unwrap();
    assert_eq!(max_diff(&a, &logits(&applied)), 0.0);
}

#[test]
fn llava_hf_folder_loads_and_predicts() {
    // A config.json with llava-hf keys (and llava-hf's extras), safetensors with llava-hf tensor
    // names (those this crate uses), and a tokenizer.json.
    let source = common::micro_model(30, false);
    let dir = tempfile::tempdir().unwrap();
    let c = source.config();
    let hf_config = serde_json::json!({
        "architectures": ["LlavaForConditionalGeneration"],
        "model_type": "llava",
        "ignore_index": -100,
        "image_token_index": c.image_token_index,
        "projector_hidden_act": "gelu",
        "vision_feature_layer": -1,
        "vision_feature_select_strategy": "default",
        "text_config": {
            "model_type": "llama",
            "vocab_size": c.text_config.vocab_size,
            "hidden_size": 32, "intermediate_size": 64, "num_hidden_layers": 2,
            "num_attention_heads": 4, "num_key_value_heads": 2,
            "max_position_embeddings": 2048, "rms_norm_eps": 1e-5,
            "bos_token_id": 1, "eos_token_id": 2, "torch_dtype": "float16"
        },
        "vision_config": {
            "model_type": "clip_vision_model", "hidden_size": 32, "intermediate_size": 64,
            "num_hidden_layers": 2, "num_attention_heads": 2, "image_size": 32,
            "patch_size": 16, "hidden_act": "gelu", "projection_dim": 16
        },
        "torch_dtype": "float16",
        "transformers_version": "4.36.0"
    });
    std::fs::write(dir.path().join("config.json"), hf_config.to_string()).unwrap();
    let mut tensors = source.base_tensors().unwrap();
    // llava-hf checkpoints carry the CLIP head too; it is ignored.
    tensors.insert(
        "vision_tower.vision_model.post_layernorm.weight".into(),
        Tensor::ones(32, candle_core::DType::F32, &Device::Cpu).unwrap(),
    );
    let names: Vec<&str> = tensors.keys().map(String::as_str).collect();
    for name in [
        "language_model.model.embed_tokens.weight",
        "language_model.lm_head.weight",
        "multi_modal_projector.linear_1.bias",
        "vision_tower.vision_model.embeddings.class_embedding",
        "vision_tower.vision_model.pre_layrnorm.weight",
    ] {
        assert!(names.contains(&name), "{name}");
    }
    let f16: std::collections::HashMap<String, Tensor> = tensors
        .into_iter()
        .map(|(k, v)| (k, v.to_dtype(candle_core::DType::F16).unwrap()))
        .collect();
    candle_core::safetensors::save(&f16, dir.path().join("model-00001-of-00001.safetensors"))
        .unwrap();
    std::fs::write(
        dir.path().join("tokenizer.json"),
        source.tokenizer().to_json().unwrap(),
    )
    .unwrap();

    let model = Llarva::load(dir.path(), &Device::Cpu).unwrap();
    let instruction = common::short_instruction([0.5, 0.5], true);
    let answer = model
        .predict(&common::colour_image(0, 48), &instruction)
        .unwrap();
    assert_eq!(answer.actions.len(), 1);
    let trace = answer.trace.unwrap();
    assert!(trace.iter().all(|p| p.x < 48 && p.y < 48));
}

#[test]
fn missing_weights_and_bad_configs_are_named() {
    let dir = tempfile::tempdir().unwrap();
    let err = Llarva::load(dir.path(), &Device::Cpu)
        .unwrap_err()
        .to_string();
    assert!(err.contains("config.json"), "{err}");

    let model = common::micro_model(31, false);
    model.save(dir.path()).unwrap();
    let mut tensors = model.base_tensors().unwrap();
    tensors.remove("language_model.model.norm.weight");
    let map: std::collections::HashMap<_, _> = tensors.into_iter().collect();
    candle_core::safetensors::save(&map, dir.path().join("model.safetensors")).unwrap();
    let err = Llarva::load(dir.path(), &Device::Cpu)
        .unwrap_err()
        .to_string();
    assert!(err.contains("language_model.model.norm.weight"), "{err}");

    std::fs::write(dir.path().join("config.json"), "{\"text_config\": 3}").unwrap();
    let err = Llarva::load(dir.path(), &Device::Cpu)
        .unwrap_err()
        .to_string();
    assert!(err.contains("config.json"), "{err}");
}

#[test]
fn weights_holding_nan_or_infinity_are_refused_on_load() {
    let model = common::micro_model(23, true);
    let dir = tempfile::tempdir().unwrap();
    model.save(dir.path()).unwrap();
    let file = dir.path().join("model.safetensors");
    let mut tensors = llarva_model::read_safetensors(&file, &Device::Cpu).unwrap();
    for bad in [f32::NAN, f32::INFINITY] {
        let (name, first) = tensors
            .iter()
            .next()
            .map(|(k, v)| (k.clone(), v.clone()))
            .unwrap();
        let mut values = first.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        values[0] = bad;
        let poisoned = Tensor::from_vec(values, first.shape(), &Device::Cpu).unwrap();
        tensors.insert(name.clone(), poisoned);
        let map: std::collections::HashMap<String, Tensor> = tensors.clone().into_iter().collect();
        candle_core::safetensors::save(&map, &file).unwrap();
        let err = Llarva::load(dir.path(), &Device::Cpu)
            .err()
            .unwrap()
            .to_string();
        assert!(
            err.contains(&name) && err.contains("NaN or infinite"),
            "{err}"
        );
        tensors.insert(name, first);
    }
}
