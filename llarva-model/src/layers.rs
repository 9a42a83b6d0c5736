//! The layers under [`Llarva`](crate::Llarva): the Llama decoder's (attention, MLP, decoder
//! layer, rotary tables, the KV cache), the vision encoder and the projector.
//!
//! Public for the crate's own tests and benchmarks and for research probes that run a part of
//! the model alone; a program that loads, trains or runs the model needs none of them (the
//! crate root has what it calls). The kernels under them are `llarva-kernels`', the norms,
//! LoRA Linears and parameter store `llarva-nn`'s.
pub use crate::llama::{Attention, DecoderLayer, KvCache, Llama, LoraSource, Mlp, Rotary};
pub use crate::vision::{Projector, VisionTransformer};
