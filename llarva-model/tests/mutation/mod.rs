//! Random corruptions of a file's bytes for the loaders' proptests (issue 42): shared by
//! `llarva-model/tests/folder_fuzz.rs` and `llarva-keyframe/tests/ensemble_fuzz.rs`, which
//! include this file by path.

use std::time::{Duration, Instant};

use proptest::prelude::*;

/// One corruption of a file's bytes.
#[derive(Debug, Clone)]
pub enum Mutation {
    /// XOR one byte (the position taken modulo the length).
    Flip(usize, u8),
    /// Keep only the first bytes (a share of the length, in thousandths).
    Truncate(u16),
    /// Insert bytes at a position.
    Splice(usize, Vec<u8>),
    /// Replace the n-th run of ASCII digits with an absurd number.
    Number(usize, &'static str),
}

pub fn mutation() -> impl Strategy<Value = Mutation> {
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

pub fn apply(bytes: &mut Vec<u8>, m: &Mutation) {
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

/// Runs `load`; a panic or more than 10 s fails the case.
pub fn must_not_panic<T>(what: &str, load: impl FnOnce() -> T) {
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

/// Cases per proptest: 48, or `PROPTEST_CASES`.
pub fn cases() -> u32 {
    std::env::var("PROPTEST_CASES")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(48)
}
