//! The model-folder loaders on arbitrary files (issue 42): the first byte picks a file of a
//! pristine folder, the rest replaces it, and the folder is loaded. Every input must load or be
//! refused with an error: a panic, an abort, a hang (libFuzzer's `-timeout`) or a run-away
//! allocation (`-rss_limit_mb`) is a finding.
//!
//! | first byte % 4 | the file replaced | loaded by |
//! | --- | --- | --- |
//! | 0 | a micro LLaVA-style model's `config.json` | `Llarva::load` |
//! | 1 | its `model.safetensors` header (the 8-byte length is the input's; the tensors' bytes stay) | `Llarva::load` |
//! | 2 | the shipped default's `keyframe_ensemble.json` | `KeyframeEnsemble::load` |
//! | 3 | its first member's `keyframe_config.json` | `KeyframeEnsemble::load` |
//!
//! proptest drives the same corruptions in CI (`llarva-model/tests/folder_fuzz.rs`,
//! `llarva-keyframe/tests/ensemble_fuzz.rs`); this target lets coverage guide the search.
#![no_main]

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use candle_core::Device;
use libfuzzer_sys::fuzz_target;
use llarva_keyframe::KeyframeEnsemble;
use llarva_model::{Llarva, LlarvaConfig, Tokenizer};

/// The pristine folders, made once per process: a micro model, and a copy of the shipped
/// default's keyframe ensemble.
fn pristine() -> &'static (tempfile::TempDir, PathBuf, PathBuf) {
    static DIRS: OnceLock<(tempfile::TempDir, PathBuf, PathBuf)> = OnceLock::new();
    DIRS.get_or_init(|| {
        let root = tempfile::tempdir().expect("a temporary folder");
        let model = root.path().join("model");
        let tokenizer = Tokenizer::grammar().expect("the grammar tokenizer");
        let config = LlarvaConfig::llarva_micro(tokenizer.vocab_size());
        Llarva::random(config, tokenizer, 3, false, &Device::Cpu)
            .and_then(|m| m.save(&model))
            .expect("a micro model saved");
        let shipped =
            Path::new(env!("CARGO_MANIFEST_DIR")).join("../models/llarva-tiny/adapters/keyframe");
        let keyframe = root.path().join("keyframe");
        copy_dir(&shipped, &keyframe);
        (root, model, keyframe)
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
    let (_, model, keyframe) = pristine();
    let dir = tempfile::tempdir().expect("a temporary folder");
    let copy = dir.path().join("folder");
    match kind % 4 {
        0 | 1 => {
            copy_dir(model, &copy);
            if kind % 4 == 0 {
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
            let file = if kind % 4 == 2 {
                "keyframe_ensemble.json"
            } else {
                "height/keyframe_config.json"
            };
            std::fs::write(copy.join(file), rest).expect("a write");
            let _ = KeyframeEnsemble::load(&copy, &Device::Cpu);
        }
    }
});
