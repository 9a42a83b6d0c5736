//! The keyframe-ensemble loader on mutated files (issue 42): the shipped default's
//! `keyframe_ensemble.json` and a member's `keyframe_config.json` (and its safetensors
//! header), each corrupted at random, must load or be refused with an error, never panic and
//! never take long. The corruptions are llarva-model's loader fuzz's (`mutation`).
#![allow(clippy::unwrap_used)]
#[path = "../../llarva-model/tests/mutation/mod.rs"]
mod mutation;

use std::path::{Path, PathBuf};

use candle_core::Device;
use llarva_keyframe::KeyframeEnsemble;
use mutation::{apply, cases, must_not_panic, mutation, Mutation};
use proptest::prelude::*;

/// The shipped default's keyframe ensemble: a manifest and two member folders.
fn shipped() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../models/llarva-tiny/adapters/keyframe")
}

/// A copy of the folder tree `from` in `to`.
fn copy_tree(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for entry in std::fs::read_dir(from).unwrap() {
        let entry = entry.unwrap();
        let target = to.join(entry.file_name());
        if entry.file_type().unwrap().is_dir() {
            copy_tree(&entry.path(), &target);
        } else {
            std::fs::copy(entry.path(), target).unwrap();
        }
    }
}

/// A copy of the shipped ensemble with `file` (relative to it) passed through `change`.
fn corrupted(file: &str, change: impl FnOnce(&mut Vec<u8>)) -> tempfile::TempDir {
    let dir = tempfile::tempdir().unwrap();
    copy_tree(&shipped(), dir.path());
    let path = dir.path().join(file);
    let mut bytes = std::fs::read(&path).unwrap();
    change(&mut bytes);
    std::fs::write(&path, bytes).unwrap();
    dir
}

fn load(dir: &tempfile::TempDir, what: &str) {
    let path = dir.path().to_path_buf();
    must_not_panic(what, move || {
        KeyframeEnsemble::load(&path, &Device::Cpu).map(|_| ())
    });
}

fn mutations() -> impl Strategy<Value = Vec<Mutation>> {
    prop::collection::vec(mutation(), 1..4)
}

#[test]
fn the_pristine_copy_loads() {
    let dir = corrupted("keyframe_ensemble.json", |_| {});
    KeyframeEnsemble::load(dir.path(), &Device::Cpu).unwrap();
}

proptest! {
    // 48 cases of each kind in CI; `PROPTEST_CASES=3000` for a longer search.
    #![proptest_config(ProptestConfig { cases: cases(), ..ProptestConfig::default() })]

    #[test]
    fn a_corrupted_ensemble_manifest_loads_or_is_refused_never_panics(m in mutations()) {
        let dir = corrupted("keyframe_ensemble.json", |b| m.iter().for_each(|x| apply(b, x)));
        load(&dir, "keyframe_ensemble.json");
    }

    #[test]
    fn a_corrupted_member_config_loads_or_is_refused_never_panics(m in mutations()) {
        let dir = corrupted("height/keyframe_config.json", |b| m.iter().for_each(|x| apply(b, x)));
        load(&dir, "height/keyframe_config.json");
    }

    #[test]
    fn a_corrupted_member_weights_header_loads_or_is_refused_never_panics(m in mutations()) {
        let dir = corrupted("height3/keyframe_model.safetensors", |bytes| {
            let header_len = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
            let mut header = bytes[..8 + header_len].to_vec();
            m.iter().for_each(|x| apply(&mut header, x));
            let body = bytes[8 + header_len..].to_vec();
            *bytes = [header, body].concat();
        });
        load(&dir, "height3/keyframe_model.safetensors");
    }
}
