//! The research probes of llarva-rs, as examples of this crate: each one measured something
//! that `docs/results.md` or `docs/training.md` reports. The crate itself holds no code;
//! its README (below) is the index.
#![doc = include_str!("../README.md")]
