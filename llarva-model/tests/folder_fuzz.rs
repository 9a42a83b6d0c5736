//! The model-folder loader on mutated files (issue 42): a saved model's `config.json`, its
//! adapter's `adapter_config.json` and the safetensors header of its weights, each corrupted
//! at random (bytes flipped, cut short, spliced, numbers swapped for absurd ones), must load or
//! be refused with an error, never panic, and never take long. proptest drives the inputs, so
//! CI runs a fixed number of cases of each kind and a failure shrinks to a small one.
#![allow(clippy::unwrap_used)]
mod common;
mod mutation;

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use candle_core::Device;
use llarva_model::{Llarva, LoraConfig};
use mutation::{apply, cases, must_not_panic, mutation, Mutation};
use proptest::prelude::*;

/// A saved micro model with an adapter, written once: the files every case starts from.
fn pristine() -> &'static (tempfile::TempDir, PathBuf, PathBuf) {
    static DIRS: OnceLock<(tempfile::TempDir, PathBuf, PathBuf)> = OnceLock::new();
    DIRS.get_or_init(|| {
        let root = tempfile::tempdir().unwrap();
        let (model, adapter) = (root.path().join("model"), root.path().join("adapter"));
        let base = common::micro_model(3, false);
        base.save(&model).unwrap();
        base.with_new_adapter(LoraConfig::new(4, 8.0), 5)
            .unwrap()
            .save_adapter(&adapter)
            .unwrap();
        (root, model, adapter)
    })
}

/// A copy of `from` in a fresh folder, with `file` corrupted by `mutations`.
fn corrupted(from: &Path, file: &str, mutations: &[Mutation]) -> tempfile::TempDir {
    let dir = tempfile::tempdir().unwrap();
    for entry in std::fs::read_dir(from).unwrap() {
        let entry = entry.unwrap();
        if entry.file_type().unwrap().is_file() {
            std::fs::copy(entry.path(), dir.path().join(entry.file_name())).unwrap();
        }
    }
    let path = dir.path().join(file);
    let mut bytes = std::fs::read(&path).unwrap();
    for m in mutations {
        apply(&mut bytes, m);
    }
    std::fs::write(&path, bytes).unwrap();
    dir
}

/// The safetensors header only: the 8-byte length and the JSON after it (the tensors' bytes
/// are left alone, so each case tests the header's parsing and checks).
fn header_mutation() -> impl Strategy<Value = Vec<Mutation>> {
    prop::collection::vec(mutation(), 1..4)
}

proptest! {
    // 48 cases of each kind in CI; `PROPTEST_CASES=5000` for a longer search.
    #![proptest_config(ProptestConfig { cases: cases(), ..ProptestConfig::default() })]

    #[test]
    fn a_corrupted_config_loads_or_is_refused_never_panics(
        mutations in prop::collection::vec(mutation(), 1..4),
    ) {
        let (_, model, _) = pristine();
        let dir = corrupted(model, "config.json", &mutations);
        let path = dir.path().to_path_buf();
        must_not_panic("config.json", move || Llarva::load(&path, &Device::Cpu).map(|_| ()));
    }

    #[test]
    fn a_corrupted_adapter_manifest_loads_or_is_refused_never_panics(
        mutations in prop::collection::vec(mutation(), 1..4),
    ) {
        let (_, model, adapter) = pristine();
        let base = Llarva::load(model, &Device::Cpu).unwrap();
        let dir = corrupted(adapter, "adapter_config.json", &mutations);
        let path = dir.path().to_path_buf();
        must_not_panic("adapter_config.json", move || base.with_adapter_from(&path).map(|_| ()));
    }

    #[test]
    fn a_corrupted_safetensors_header_loads_or_is_refused_never_panics(
        mutations in header_mutation(),
    ) {
        let (_, model, _) = pristine();
        let weights = std::fs::read(model.join("model.safetensors")).unwrap();
        let header_len = u64::from_le_bytes(weights[..8].try_into().unwrap()) as usize;
        let (mut header, body) = (weights[..8 + header_len].to_vec(), &weights[8 + header_len..]);
        for m in &mutations {
            apply(&mut header, m);
        }
        let dir = corrupted(model, "config.json", &[]);
        std::fs::write(dir.path().join("model.safetensors"), [&header[..], body].concat()).unwrap();
        let path = dir.path().to_path_buf();
        must_not_panic("model.safetensors", move || Llarva::load(&path, &Device::Cpu).map(|_| ()));
    }
}
