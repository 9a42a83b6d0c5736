//! The model-folder loader on mutated files (issue 42): a saved model's `config.json`, its
//! adapter's `adapter_config.json` and the safetensors header of its weights, each corrupted
//! at random (bytes flipped, cut short, spliced, numbers swapped for absurd ones), must load or
//! be refused with an error, never panic, and never take long. proptest drives the inputs, so
//! CI runs a fixed number of cases of each kind and a failure shrinks to a small one.
#![allow(clippy::unwrap_used)]
mod common;

use std::path::{Path, PathBuf};
use std::sync::OnceLock;
use std::time::{Duration, Instant};

use candle_core::Device;
use llarva_model::{Llarva, LoraConfig};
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

/// One corruption of a file's bytes.
#[derive(Debug, Clone)]
enum Mutation {
    /// XOR one byte (the position taken modulo the length).
    Flip(usize, u8),
    /// Keep only the first bytes (a share of the length, in thousandths).
    Truncate(u16),
    /// Insert bytes at a position.
    Splice(usize, Vec<u8>),
    /// Replace the n-th run of ASCII digits with an absurd number.
    Number(usize, &'static str),
}

fn mutation() -> impl Strategy<Value = Mutation> {
    let absurd = prop::sample::select(vec![
        "0",
        "-1",
        "4294967296",
        "18446744073709551615",
        "1e308",
        "-1e308",
        "NaN",
        "1e-320",
        "99999999999999999999999",
    ]);
    prop_oneof![
        (any::<usize>(), 1..=255u8).prop_map(|(at, x)| Mutation::Flip(at, x)),
        (0..1000u16).prop_map(Mutation::Truncate),
        (any::<usize>(), prop::collection::vec(any::<u8>(), 1..16))
            .prop_map(|(at, b)| Mutation::Splice(at, b)),
        (0..64usize, absurd).prop_map(|(n, v)| Mutation::Number(n, v)),
    ]
}

fn apply(bytes: &mut Vec<u8>, m: &Mutation) {
    let len = bytes.len().max(1);
    match m {
        Mutation::Flip(at, x) => {
            if let Some(b) = bytes.get_mut(at % len) {
                *b ^= x;
            }
        }
        Mutation::Truncate(share) => bytes.truncate(bytes.len() * usize::from(*share) / 1000),
        Mutation::Splice(at, extra) => {
            let at = at % (bytes.len() + 1);
            bytes.splice(at..at, extra.iter().copied());
        }
        Mutation::Number(n, value) => {
            let mut runs = Vec::new();
            let mut i = 0;
            while i < bytes.len() {
                if bytes[i].is_ascii_digit() {
                    let start = i;
                    while i < bytes.len() && bytes[i].is_ascii_digit() {
                        i += 1;
                    }
                    runs.push(start..i);
                } else {
                    i += 1;
                }
            }
            if let Some(run) = runs.get(n % runs.len().max(1)).cloned() {
                bytes.splice(run, value.bytes());
            }
        }
    }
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

/// Runs `load`; a panic or more than 10 s fails the case.
fn must_not_panic<T>(what: &str, load: impl FnOnce() -> T) {
    let started = Instant::now();
    // Nothing the closure touches is used after a panic, so unwinding cannot leave a broken
    // state behind.
    let outcome = std::panic::catch_unwind(std::panic::AssertUnwindSafe(load));
    assert!(outcome.is_ok(), "{what}: the loader panicked");
    assert!(
        started.elapsed() < Duration::from_secs(10),
        "{what}: took {:?}",
        started.elapsed()
    );
}

fn cases() -> u32 {
    std::env::var("PROPTEST_CASES")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(48)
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
