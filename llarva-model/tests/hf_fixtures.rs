//! Folders that transformers and peft wrote (`tests/fixtures/hf/`, made by
//! `scripts/hf_fixtures/run.sh`): each loads with [`Llarva::load`] and gives the logits that
//! transformers gave on the same input, to 1e-4.
#![allow(clippy::unwrap_used)]
mod common;

use std::path::{Path, PathBuf};

use candle_core::{Device, Tensor};
use common::max_diff;
use llarva_model::{read_safetensors, Llarva, Precision};

const TOLERANCE: f32 = 1e-4;

/// A fixture folder: under `tests/fixtures/hf/`, or under `$LLARVA_HF_FIXTURES` (where
/// `scripts/hf_fixtures/run.sh` makes new ones).
fn fixture(name: &str) -> PathBuf {
    let root = std::env::var_os("LLARVA_HF_FIXTURES").map_or_else(
        || Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/hf"),
        PathBuf::from,
    );
    root.join(name)
}

/// The crate's logits on a fixture's stored input, and transformers' logits.
fn both(model: &Llarva, inputs: &Path) -> (Tensor, Tensor) {
    let io = read_safetensors(&inputs.join("llarva_fixture.safetensors"), &Device::Cpu).unwrap();
    let ids: Vec<u32> = io["input_ids"]
        .to_vec1::<f32>()
        .unwrap()
        .into_iter()
        .map(|v| v as u32)
        .collect();
    let ours = model.logits(&io["pixel_values"], &ids).unwrap();
    (ours, io["logits"].clone())
}

fn assert_matches(name: &str, model: &Llarva, inputs: &Path) {
    assert_matches_to(name, model, inputs, TOLERANCE);
}

/// Matrices in f16 round each product's input and weights to 11 bits: about 1e-3 of a logit.
const F16_TOLERANCE: f32 = 2e-2;

fn assert_matches_to(name: &str, model: &Llarva, inputs: &Path, tolerance: f32) {
    let (ours, theirs) = both(model, inputs);
    let diff = max_diff(&ours, &theirs);
    eprintln!("{name}: max abs diff {diff:.2e}");
    let scale: f32 = theirs
        .abs()
        .unwrap()
        .max_all()
        .unwrap()
        .to_scalar()
        .unwrap();
    assert!(
        diff < tolerance && scale > 0.1,
        "{name}: logits differ from transformers' by {diff} (largest logit {scale})"
    );
}

#[test]
fn a_llava_hf_folder_from_transformers_4_gives_its_logits() {
    let dir = fixture("llava_hf_4x");
    let model = Llarva::load(&dir, &Device::Cpu).unwrap();
    assert_matches("llava_hf_4x", &model, &dir);
}

#[test]
fn folders_load_in_f16_and_give_their_logits_to_f16_rounding() {
    let dir = fixture("llava_hf_4x");
    let full = Llarva::load(&dir, &Device::Cpu).unwrap();
    let half = Llarva::load_in(&dir, &Device::Cpu, Precision::F16).unwrap();
    // The matrices take half the bytes; vectors and the patch kernel stay f32.
    assert!(
        half.weight_bytes() < full.weight_bytes() * 6 / 10,
        "{} vs {}",
        half.weight_bytes(),
        full.weight_bytes()
    );
    assert_matches_to("llava_hf_4x in f16", &half, &dir, F16_TOLERANCE);
    // A small folder loads in f32 by default: bit for bit the f32 load.
    let auto = Llarva::load_in(&dir, &Device::Cpu, Precision::Auto).unwrap();
    assert_eq!(auto.weight_bytes(), full.weight_bytes());
    // An adapter on an f16 base (the original layout: LoRA run, pickles, CLIP folder), and
    // merged into it.
    let lora = fixture("llava_original_lora").join("lora");
    let half = Llarva::load_in(&lora, &Device::Cpu, Precision::F16).unwrap();
    assert_matches_to("llava_original_lora in f16", &half, &lora, F16_TOLERANCE);
    let dir = fixture("peft_regex_targets");
    let base = Llarva::load_in(dir.join("base"), &Device::Cpu, Precision::F16).unwrap();
    let adapted = base.with_adapter_from(dir.join("adapter_vision")).unwrap();
    let vision = dir.join("adapter_vision");
    assert_matches_to("adapter_vision on f16", &adapted, &vision, F16_TOLERANCE);
    let merged = adapted.merge_adapter().unwrap();
    // The merged matrices stay f16 (the adapter's own projector comes in f32).
    let base_f32 = Llarva::load(dir.join("base"), &Device::Cpu).unwrap();
    assert!(merged.weight_bytes() < base_f32.weight_bytes() * 6 / 10);
    assert_matches_to(
        "adapter_vision merged in f16",
        &merged,
        &vision,
        F16_TOLERANCE,
    );
}

#[test]
fn a_folder_stored_in_bf16_loads_in_f32_and_in_f16() {
    let src = fixture("llava_hf_4x");
    let tmp = tempfile::tempdir().unwrap();
    for file in ["config.json", "tokenizer.json"] {
        std::fs::copy(src.join(file), tmp.path().join(file)).unwrap();
    }
    let tensors = read_safetensors(&src.join("model.safetensors"), &Device::Cpu).unwrap();
    let bf16: Vec<(String, Tensor)> = tensors
        .into_iter()
        .map(|(k, v)| (k, v.to_dtype(candle_core::DType::BF16).unwrap()))
        .collect();
    safetensors::serialize_to_file(
        bf16.iter().map(|(k, v)| (k.as_str(), v)),
        None,
        &tmp.path().join("model.safetensors"),
    )
    .unwrap();
    for precision in [Precision::F32, Precision::F16] {
        let model = Llarva::load_in(tmp.path(), &Device::Cpu, precision).unwrap();
        // bf16 keeps 8 bits of each weight: the logits move by about 1e-2.
        assert_matches_to("llava_hf_4x in bf16", &model, &src, 5e-2);
    }
}

#[test]
fn a_truncated_or_corrupt_safetensors_file_is_named() {
    let src = fixture("llava_hf_4x").join("model.safetensors");
    let tmp = tempfile::tempdir().unwrap();
    let bytes = std::fs::read(&src).unwrap();
    let cases: [(&str, &[u8], &str); 2] = [
        ("cut.safetensors", &bytes[..bytes.len() - 100], "truncated"),
        (
            "junk.safetensors",
            b"\x10\0\0\0\0\0\0\0not json at all!",
            "JSON",
        ),
    ];
    for (name, contents, says) in cases {
        let path = tmp.path().join(name);
        std::fs::write(&path, contents).unwrap();
        let err = read_safetensors(&path, &Device::Cpu)
            .unwrap_err()
            .to_string();
        assert!(err.contains(name) && err.contains(says), "{err}");
    }
}

#[test]
fn a_llava_hf_folder_from_transformers_5_with_rope_theta_500000_gives_its_logits() {
    let dir = fixture("llava_hf_5x_rope");
    let model = Llarva::load(&dir, &Device::Cpu).unwrap();
    assert_eq!(model.config().text_config.rope_base(), 500_000.0);
    assert_matches("llava_hf_5x_rope", &model, &dir);
}

#[test]
fn a_peft_adapter_with_a_regex_target_and_no_projector_gives_its_logits() {
    let dir = fixture("peft_regex_targets");
    let base = Llarva::load(dir.join("base"), &Device::Cpu).unwrap();
    assert_matches("peft_regex_targets/base", &base, &dir.join("base"));
    let adapted = base.with_adapter_from(dir.join("adapter")).unwrap();
    let lora = &adapted.adapter().unwrap().config;
    // The pattern picked q, v and down in both layers: six modules.
    assert_eq!(lora.modules.as_ref().map(|m| m.len()), Some(6), "{lora:?}");
    assert_matches("peft_regex_targets/adapter", &adapted, &dir.join("adapter"));
    // The adapter changes the logits: the comparison above is not the base's.
    let (with, _) = both(&adapted, &dir.join("adapter"));
    let (without, _) = both(&base, &dir.join("adapter"));
    assert!(max_diff(&with, &without) > 1e-2);
}

#[test]
fn a_peft_adapter_on_the_vision_tower_too_gives_its_logits() {
    let dir = fixture("peft_regex_targets");
    let base = Llarva::load(dir.join("base"), &Device::Cpu).unwrap();
    let adapted = base.with_adapter_from(dir.join("adapter_vision")).unwrap();
    let modules = adapted.adapter().unwrap().config.modules.clone().unwrap();
    let vision = modules
        .iter()
        .filter(|m| m.starts_with("vision_tower."))
        .count();
    // q, out and fc1 in each of the 3 encoder layers; q and o in each of the 2 decoder layers.
    assert_eq!((vision, modules.len()), (9, 13), "{modules:?}");
    assert_matches(
        "peft_regex_targets/adapter_vision",
        &adapted,
        &dir.join("adapter_vision"),
    );
    // Merged into the base, the adapter gives the same logits.
    let merged = adapted.merge_adapter().unwrap();
    assert_matches(
        "peft_regex_targets/adapter_vision merged",
        &merged,
        &dir.join("adapter_vision"),
    );
}

#[test]
fn adapter_settings_that_change_the_arithmetic_are_refused_by_name() {
    let src = fixture("peft_regex_targets");
    let base = Llarva::load(src.join("base"), &Device::Cpu).unwrap();
    for (key, value) in [
        ("use_dora", serde_json::json!(true)),
        ("rank_pattern", serde_json::json!({"q_proj": 8})),
        ("layers_to_transform", serde_json::json!([0])),
        ("bias", serde_json::json!("all")),
    ] {
        let dir = tempfile::tempdir().unwrap();
        for file in ["adapter_config.json", "adapter_model.safetensors"] {
            std::fs::copy(src.join("adapter").join(file), dir.path().join(file)).unwrap();
        }
        let path = dir.path().join("adapter_config.json");
        let mut config: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
        config[key] = value;
        std::fs::write(&path, config.to_string()).unwrap();
        let err = base.with_adapter_from(dir.path()).unwrap_err().to_string();
        assert!(
            err.contains(key) && err.contains("adapter_config.json"),
            "{key}: {err}"
        );
    }
}

#[test]
fn an_original_llava_lora_run_with_its_pickles_gives_its_logits() {
    // lora/ holds the adapter (adapter_model.bin), non_lora_trainables.bin and a llava_llama
    // config; the base decoder (vicuna/) and CLIP tower (clip/) are the folders it names.
    let dir = fixture("llava_original_lora").join("lora");
    let model = Llarva::load(&dir, &Device::Cpu).unwrap();
    assert_eq!(model.config().vision_feature_layer, -2);
    let lora = &model.adapter().unwrap().config;
    assert_eq!((lora.r, lora.target_modules.len()), (4, 7));
    assert_matches("llava_original_lora", &model, &dir);
}

#[test]
fn original_llava_settings_the_crate_does_not_implement_are_refused_by_name() {
    let src = fixture("llava_original_lora");
    for (key, value) in [
        ("mm_projector_type", serde_json::json!("linear")),
        ("mm_use_im_start_end", serde_json::json!(true)),
        ("mm_vision_select_feature", serde_json::json!("cls_patch")),
        ("mm_vision_tower", serde_json::json!("nowhere/clip-vit")),
    ] {
        let dir = tempfile::tempdir().unwrap();
        let lora = dir.path().join("lora");
        std::fs::create_dir(&lora).unwrap();
        for entry in std::fs::read_dir(src.join("lora")).unwrap() {
            let entry = entry.unwrap();
            std::fs::copy(entry.path(), lora.join(entry.file_name())).unwrap();
        }
        let mut config: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(lora.join("config.json")).unwrap())
                .unwrap();
        config[key] = value;
        // The base and tower by absolute path, so that only `key` is at fault.
        if key != "mm_vision_tower" {
            config["mm_vision_tower"] = src.join("clip").display().to_string().into();
        }
        std::fs::write(lora.join("config.json"), config.to_string()).unwrap();
        let mut adapter: serde_json::Value = serde_json::from_str(
            &std::fs::read_to_string(lora.join("adapter_config.json")).unwrap(),
        )
        .unwrap();
        adapter["base_model_name_or_path"] = src.join("vicuna").display().to_string().into();
        std::fs::write(lora.join("adapter_config.json"), adapter.to_string()).unwrap();
        let err = match Llarva::load(&lora, &Device::Cpu) {
            Ok(_) => panic!("{key}: loaded"),
            Err(e) => e.to_string(),
        };
        assert!(
            err.contains(key) && err.contains("config.json"),
            "{key}: {err}"
        );
    }
}

/// A model on a fixture's base with a fresh adapter on every decoder Linear whose matrices
/// are set to fixed, non-zero values (so the adapter changes the logits), the same on every
/// run.
fn with_fixed_adapter(base: &Llarva) -> Llarva {
    let fresh = base
        .with_new_adapter(llarva_model::LoraConfig::new(4, 8.0), 0)
        .unwrap();
    let adapter = fresh.adapter().unwrap();
    let tensors = adapter
        .store
        .tensors()
        .unwrap()
        .into_iter()
        .enumerate()
        .map(|(k, (name, t))| {
            if !name.contains("lora_") {
                return (name, t);
            }
            let n = t.elem_count();
            let values: Vec<f32> = (0..n)
                .map(|i| 0.2 * ((i * 7 + k * 13) as f32 * 0.37).sin())
                .collect();
            (
                name,
                Tensor::from_vec(values, t.dims(), &Device::Cpu).unwrap(),
            )
        })
        .collect();
    Llarva::new(
        base.config().clone(),
        base.tokenizer().clone(),
        llarva_model::ParamStore::from_tensors(base.base_tensors().unwrap(), false),
        Some(llarva_model::Adapter {
            config: adapter.config.clone(),
            store: llarva_model::ParamStore::from_tensors(tensors, true),
        }),
        &Device::Cpu,
    )
    .unwrap()
}

/// The adapters this crate writes for peft, with the base each goes on: the fixture's name,
/// the base's fixture, the layout.
const WRITTEN: [(&str, &str, llarva_model::PeftLayout); 2] = [
    (
        "written_adapter_4x",
        "llava_hf_4x",
        llarva_model::PeftLayout::Transformers4,
    ),
    (
        "written_adapter_5x",
        "llava_hf_5x_rope",
        llarva_model::PeftLayout::Transformers5,
    ),
];

/// Writes the adapters of [`WRITTEN`] into the fixtures (step 1 of
/// `scripts/hf_fixtures/run.sh`; peft then loads each one and stores its logits).
#[test]
#[ignore = "writes fixtures: run by scripts/hf_fixtures/run.sh"]
fn write_adapters_for_peft() {
    for (name, base, layout) in WRITTEN {
        let model = with_fixed_adapter(&Llarva::load(fixture(base), &Device::Cpu).unwrap());
        let out = fixture(name);
        std::fs::create_dir_all(&out).unwrap();
        model.save_adapter_as(&out, layout).unwrap();
    }
}

#[test]
fn adapters_this_crate_writes_give_in_peft_the_logits_they_give_here() {
    for (name, base, layout) in WRITTEN {
        let dir = fixture(name);
        let base_model = Llarva::load(fixture(base), &Device::Cpu).unwrap();
        // What the crate writes today is what peft read.
        let model = with_fixed_adapter(&base_model);
        let now = tempfile::tempdir().unwrap();
        model.save_adapter_as(now.path(), layout).unwrap();
        for file in ["adapter_config.json", "adapter_model.safetensors"] {
            assert_eq!(
                std::fs::read(now.path().join(file)).unwrap(),
                std::fs::read(dir.join(file)).unwrap(),
                "{name}/{file} is not what the crate writes now: remake the fixtures"
            );
        }
        // peft's logits (transformers and peft versions in llarva_fixture.json), and ours.
        let loaded = base_model.with_adapter_from(&dir).unwrap();
        assert_matches(name, &loaded, &dir);
        assert_matches(name, &model, &dir);
        let (with, _) = both(&loaded, &dir);
        let (without, _) = both(&base_model, &dir);
        assert!(
            max_diff(&with, &without) > 1e-2,
            "{name}: the adapter changes nothing"
        );
    }
}
