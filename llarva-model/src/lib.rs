//! The LLARVA vision-action model (Niu et al., CoRL 2024, "Vision-Action Instruction Tuning
//! Enhances Robot Learning") on candle.
//!
//! A LLaVA-style model: a vision encoder ([`VisionTransformer`](layers::VisionTransformer),
//! CLIP layout), the `mlp2x_gelu` [`Projector`](layers::Projector), and a Llama decoder
//! ([`Llama`](layers::Llama)) written from differentiable ops
//! so that it trains, with LoRA adapters on its Linears. It reads one camera image and a
//! structured [`llarva_prompt::Instruction`], and answers with the end-effector's 2-D visual
//! trace and the next actions. Generation is constrained by
//! [`llarva_prompt::ResponsePrefix`], so every answer parses. Checkpoints are Hugging Face
//! folders; adapters use PEFT's layout.
//!
//! It promises: a fixed seed gives the same weights, the same training run and the same
//! samples on the same machine; a frozen base is never changed by training; every answer of
//! [`Llarva::predict`] parses and has the requested shape.
//!
//! # The stages of a prediction
//! Each is a function that can be called and tested alone; [`Llarva::predict`] chains them.
//! 1. [`Llarva::preprocess`]: pad to a square with the mean colour, resize, normalise.
//! 2. [`NormStats::normalize_instruction`]: the history in normalised units (when the
//!    checkpoint has statistics; a robot it has none for is [`ModelError::MissingStats`]).
//! 3. [`Llarva::prompt_ids`]: the template around the instruction, tokenised, one image token.
//! 4. [`Llarva::image_features`] and [`Llarva::embed_sequence`]: ViT, projector, image
//!    embeddings spliced in at the image token.
//! 5. [`Llarva::generate`]: prefill with a [`KvCache`](layers::KvCache), then one token at a
//!    time (on one thread, or two: [`DecodeThreads`]), masked by
//!    [`llarva_prompt::ResponsePrefix`], until the answer is complete.
//! 6. [`llarva_prompt::Response::parse`] and [`NormStats::denormalize`]: back to pixels and the
//!    robot's units.
//!
//! Training chains [`Llarva::example`] (normalise, tokenise), [`Llarva::loss`] (masked
//! cross-entropy on the answer) and [`Trainer`]. [`ImageBc`], the same vision encoder with a
//! regression head, pre-trains the encoder on trace points ([`Llarva::init_vision_tower`]
//! starts a model from it) and is the image-only behaviour-cloning baseline.
//!
//! The crate root re-exports what a user calls: the model, its configuration, loading and
//! adapters, generation, training and the image behaviour-cloning baseline, the statistics,
//! the tokenizer and the error type, and the pieces of `llarva-nn` a user of the model meets
//! (the trainer, the parameter store, image reading). The layers under the model are in
//! [`layers`], for the crate's tests, benchmarks and research probes; the kernels under them
//! are `llarva-kernels`'. With the `bench`
//! feature, `bench` measures this machine (it needs `candle-transformers`, a reference the
//! library does not otherwise build).
//!
//! # Opening a model folder and training
//! [`ModelFolder::open`] opens a folder the way the `llarva` binary does: the default (or a
//! named, or no) adapter with its normalisation, and the [`PromptSpec`] (h, n, trace) the
//! instruction should follow. [`run::LlarvaTraining`] is a whole pre-training or fine-tuning run
//! (validation split by whole episodes, the one shuffle [`batch_indices`], checkpoints and
//! resume, logs), built on [`run::TrainingRun`], which trains any [`run::RunModel`].
//! `cargo run --release -p llarva-model --example predict` opens the shipped default model and
//! predicts on the simulator frame in the repository's `samples/`.
//!
//! It depends on `llarva-prompt`, `llarva-kernels` and `llarva-nn` among its siblings.
#![warn(missing_docs)]

#[cfg(feature = "bench")]
pub mod bench;
mod checkpoint;
mod config;
mod conv_tower;
mod error;
mod folder;
mod gguf;
mod image_bc;
pub mod layers;
mod llama;
mod llava_original;
mod model;
pub mod run;
mod stats;
mod task_adapters;
mod tokenizer;
mod train;
mod vision;

pub use checkpoint::{AdapterConfig, PeftLayout, TargetModules, PEFT_PREFIX};
pub use config::{
    LlarvaConfig, PromptTemplate, TextConfig, VisionConfig, MAX_LAYERS, MAX_POSITIONS, MAX_VOCAB,
    MAX_WIDTH,
};
pub use conv_tower::{is_running_statistic, ConvTower, ConvTowerConfig};
pub use error::{ModelError, Result};
pub use folder::{
    load_with_adapter, resolve_adapter, wants_by_task, AdapterChoice, ModelFolder, PromptSpec,
    DEFAULT_ADAPTER_FILE, NORMALIZATION_FILE, NO_ADAPTER, PROMPT_SPEC_FILE,
};
pub use gguf::read_gguf_llama;
pub use image_bc::{ImageBc, ImageBcConfig, ImageBcExample, IMAGE_BC_CONFIG, MAX_TRACE_POINTS};
pub use llarva_kernels::Activation;
pub use llarva_kernels::{DecodeThreads, Kernels};
pub use llarva_nn::Augment;
pub use llarva_nn::{batch_indices, LrSchedule, StepReport, TrainConfig, Trainable, Trainer};
pub use llarva_nn::{image_dimensions, read_rgb, LoraConfig, TrainingMode, MAX_IMAGE_SIDE_PX};
pub use llarva_nn::{read_safetensors, Precision};
pub use llarva_nn::{ParamStore, SplitMix64};
pub use model::{
    Adapter, FedAction, Generation, GenerationConfig, Llarva, Pointing, Sampling, TrainExample,
    VISION_TOWER,
};
pub use stats::{ActionScale, Moments, NormStats, RobotStats};
pub use task_adapters::{TaskAdapter, TaskAdapters, BY_TASK, MIN_WORD_OVERLAP};
pub use tokenizer::{
    grammar_vocab_size, Tokenizer, BOS_ID, EOS_ID, IMAGE_ID, IMAGE_TOKEN, PAD_ID, UNK_ID,
};
pub use train::resume_training;

// Kept at the root until the `llarva` binary names it `llarva_nn::write_atomic` (its data,
// eval, plot, spec, train and image-bc commands call it); not part of the library's surface.
#[doc(hidden)]
pub use llarva_nn::write_atomic;
