//! The model-folder loaders on arbitrary files (issue 42): the first byte picks a file of a
//! pristine folder, the rest replaces it, and the folder is loaded. Every input must load or be
//! refused with an error: a panic, an abort, a hang (libFuzzer's `-timeout`) or a run-away
//! allocation (`-rss_limit_mb`) is a finding.
//!
//! | first byte % 5 | the file replaced | loaded by |
//! | --- | --- | --- |
//! | 0 | a micro LLaVA-style model's `config.json` | `Llarva::load` |
//! | 1 | its `model.safetensors` header (the 8-byte length is the input's; the tensors' bytes stay) | `Llarva::load` |
//! | 2 | the shipped default's `keyframe_ensemble.json` | `KeyframeEnsemble::load` |
//! | 3 | its first member's `keyframe_config.json` | `KeyframeEnsemble::load` |
//! | 4 | a LoRA adapter's `adapter_config.json` | `Llarva::with_adapter_from` |
//!
//! proptest drives the same corruptions in CI (`llarva-model/tests/folder_fuzz.rs`,
//! `llarva-keyframe/tests/ensemble_fuzz.rs`); this target lets coverage guide the search.
#![no_main]

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use candle_core::Device;
use libfuzzer_sys::fuzz_target;
use llarva_keyframe::KeyframeEnsemble;
use llarva_model::{Llarva, LlarvaConfig, LoraConfig, Tokenizer};

/// The pristine folders, made once per process: a micro model and a LoRA adapter of it, and
/// a copy of the shipped default's keyframe ensemble.
struct Pristine {
    _root: tempfile::TempDir,
    model: PathBuf,
    base: Llarva,
    adapter: PathBuf,
    keyframe: PathBuf,
}

fn pristine() -> &'static Pristine {
    static DIRS: OnceLock<Pristine> = OnceLock::new();
    DIRS.get_or_init(|| {
        let root = tempfile::tempdir().expect("a temporary folder");
        let (model, adapter) = (root.path().join("model"), root.path().join("adapter"));
        let tokenizer = Tokenizer::grammar().expect("the grammar tokenizer");
        let config = LlarvaConfig::llarva_micro(tokenizer.vocab_size());
        let base = Llarva::random(config, tokenizer, 3, false, &Device::Cpu).expect("a model");
        base.save(&model).expect("a micro model saved");
        base.with_new_adapter(LoraConfig::new(4, 8.0), 5)
            .and_then(|m| m.save_adapter(&adapter))
            .expect("an adapter saved");
        let shipped =
            Path::new(env!("CARGO_MANIFEST_DIR")).join("../models/llarva-tiny/adapters/keyframe");
        let keyframe = root.path().join("keyframe");
        copy_dir(&shipped, &keyframe);
        Pristine {
            _root: root,
            model,
            base,
            adapter,
            keyframe,
        }
    })
}

fn copy_dir(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).expect("a folder");
    for entry in std::fs::read_dir(from).expect("a readable folder") {
        let entry = entry.expect("an entry");
        let target = to.join(entry.file_name());
        if entry.file_type().expect("a file type").is_dir() {
            copy_dir(&entry.path(), &target);
        } else {
            std::fs::copy(entry.path(), &target).expect("a copy");
        }
    }
}

fuzz_target!(|data: &[u8]| {
    let Some((&kind, rest)) = data.split_first() else {
        return;
    };
    let Pristine {
        model,
        base,
        adapter,
        keyframe,
        ..
    } = pristine();
    let dir = tempfile::tempdir().expect("a temporary folder");
    let copy = dir.path().join("folder");
    match kind % 5 {
        4 => {
            copy_dir(adapter, &copy);
            std::fs::write(copy.join("adapter_config.json"), rest).expect("a write");
            let _ = base.with_adapter_from(&copy);
        }
        0 | 1 => {
            copy_dir(model, &copy);
            if kind % 5 == 0 {
                std::fs::write(copy.join("config.json"), rest).expect("a write");
            } else {
                let weights = std::fs::read(model.join("model.safetensors")).expect("weights");
                let len = u64::from_le_bytes(weights[..8].try_into().expect("8 bytes")) as usize;
                let body = &weights[8 + len..];
                let header = (rest.len() as u64).to_le_bytes();
                let bytes = [&header[..], rest, body].concat();
                std::fs::write(copy.join("model.safetensors"), bytes).expect("a write");
            }
            let _ = Llarva::load(&copy, &Device::Cpu);
        }
        _ => {
            copy_dir(keyframe, &copy);
            let file = if kind % 5 == 2 {
                "keyframe_ensemble.json"
            } else {
                "height/keyframe_config.json"
            };
            std::fs::write(copy.join(file), rest).expect("a write");
            let _ = KeyframeEnsemble::load(&copy, &Device::Cpu);
        }
    }
});
