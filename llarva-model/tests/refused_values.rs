//! Values out of their domain in a model folder are refused by name when it loads (issue 42):
//! a `config.json` whose `rms_norm_eps` or `layer_norm_eps` is not a finite number above 0
//! (a negative epsilon loaded and answered with actions in the hundreds), and an
//! `adapter_config.json` whose `lora_alpha` is not a finite number above 0 or scales the update
//! past `MAX_LORA_SCALE` (1e308 loaded). Counts from flags are bounded before they allocate: a
//! LoRA rank above the decoder's width (`--lora-r 4294967296` aborted) and more image-BC trace
//! points than `MAX_TRACE_POINTS` (`--trace-points 100000000` aborted).
#![allow(clippy::unwrap_used)]
mod common;

use std::path::Path;

use candle_core::Device;
use llarva_model::{ImageBc, ImageBcConfig, Llarva, LoraConfig, Tokenizer, MAX_TRACE_POINTS};

/// `dir/file` with `edit` applied to its JSON.
fn edit_json(dir: &Path, file: &str, edit: impl FnOnce(&mut serde_json::Value)) {
    let path = dir.join(file);
    let mut value: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
    edit(&mut value);
    std::fs::write(&path, serde_json::to_string_pretty(&value).unwrap()).unwrap();
}

#[test]
fn a_config_with_an_epsilon_out_of_its_domain_is_refused_at_load() {
    let root = tempfile::tempdir().unwrap();
    let model = common::micro_model(3, false);
    for (part, key, eps) in [
        ("text_config", "rms_norm_eps", -1e-5),
        ("text_config", "rms_norm_eps", 0.0),
        ("vision_config", "layer_norm_eps", -1.0),
    ] {
        let dir = root.path().join(format!("{key}{eps}"));
        model.save(&dir).unwrap();
        Llarva::load(&dir, &Device::Cpu).unwrap();
        edit_json(&dir, "config.json", |c| c[part][key] = eps.into());
        let err = Llarva::load(&dir, &Device::Cpu).unwrap_err().to_string();
        assert!(
            err.contains(&format!("{part}.{key} {eps}")) && err.contains("above 0"),
            "{key} {eps}: {err}"
        );
    }
}

#[test]
fn an_adapter_whose_lora_alpha_is_out_of_its_domain_is_refused_at_load() {
    let root = tempfile::tempdir().unwrap();
    let base = common::micro_model(3, false);
    let tuned = base.with_new_adapter(LoraConfig::new(4, 8.0), 5).unwrap();
    for (i, alpha) in [-1.0, 0.0, 1e308, 1e5].into_iter().enumerate() {
        let dir = root.path().join(format!("alpha{i}"));
        tuned.save_adapter(&dir).unwrap();
        base.with_adapter_from(&dir).unwrap();
        edit_json(&dir, "adapter_config.json", |c| {
            c["lora_alpha"] = alpha.into()
        });
        let err = base.with_adapter_from(&dir).unwrap_err().to_string();
        assert!(
            err.contains(&format!("lora_alpha {alpha}")) && err.contains("adapter_config.json"),
            "{alpha}: {err}"
        );
    }
    // The same values as `fine-tune --lora-alpha` are refused before a run starts.
    for alpha in [f64::NAN, -1.0, 1e308] {
        let err = base
            .with_new_adapter(LoraConfig::new(4, alpha), 5)
            .unwrap_err();
        assert!(err.to_string().contains("lora_alpha"), "{alpha}: {err}");
    }
}

#[test]
fn a_lora_rank_above_the_decoders_width_is_refused_before_it_allocates() {
    let base = common::micro_model(3, false);
    let width = base.config().text_config.hidden_size;
    base.with_new_adapter(LoraConfig::new(width, 2.0 * width as f64), 5)
        .unwrap();
    for r in [width + 1, 1 << 32] {
        let err = base
            .with_new_adapter(LoraConfig::new(r, 2.0 * r as f64), 5)
            .unwrap_err()
            .to_string();
        assert!(
            err.contains(&format!("rank r {r}")) && err.contains(&format!("hidden size {width}")),
            "{r}: {err}"
        );
    }
}

#[test]
fn more_image_bc_trace_points_than_the_cap_are_refused_before_they_allocate() {
    let model = common::micro_config(&Tokenizer::grammar().unwrap());
    ImageBc::random(ImageBcConfig::trace_only(&model, 30), 1, true).unwrap();
    for points in [MAX_TRACE_POINTS + 1, 100_000_000] {
        let err = ImageBc::random(ImageBcConfig::trace_only(&model, points), 1, true)
            .unwrap_err()
            .to_string();
        assert!(
            err.contains(&format!("trace_points {points}")) && err.contains("1024"),
            "{points}: {err}"
        );
    }
}

/// Found by `folder_fuzz.rs`: a `config.json` whose vocabulary is 2^64-1 overflowed an addition
/// at load (a panic). Sizes past their bounds are refused by name before anything is sized
/// from them.
#[test]
fn config_sizes_past_their_bounds_are_refused_by_name() {
    let root = tempfile::tempdir().unwrap();
    let model = common::micro_model(3, false);
    for (part, key, value) in [
        ("text_config", "vocab_size", u64::MAX),
        ("text_config", "max_position_embeddings", 1 << 32),
        ("text_config", "num_hidden_layers", 1 << 20),
        ("vision_config", "image_size", 1 << 30),
    ] {
        let dir = root.path().join(key);
        model.save(&dir).unwrap();
        edit_json(&dir, "config.json", |c| c[part][key] = value.into());
        let err = Llarva::load(&dir, &Device::Cpu).unwrap_err().to_string();
        assert!(
            err.contains(&format!("{part}.{key} {value} is above")),
            "{key} {value}: {err}"
        );
    }
}
