//! The building blocks of llarva-rs's models, on candle: what the LLaVA-style model
//! (`llarva-model`) and the keyframe network (`llarva-keyframe`) share, and nothing that only
//! one of them needs.
//!
//! - [`ParamStore`]: seeded, named parameters (frozen tensors or trainable variables), and
//!   [`SplitMix64`], the generator every seeded draw of the models uses;
//! - [`Linear`] with an optional [`LoraAdapter`] ([`LoraConfig`]), [`TrainingMode`] (dropout),
//!   [`RmsNorm`] and [`LayerNorm`] from differentiable ops, [`BatchNormNhwc`] on the fused kernels;
//! - checkpoint files: [`write_atomic`], checkpoint folders committed in one rename and
//!   recovered after a kill ([`recover_checkpoint`]), [`read_safetensors`] one tensor at a time;
//! - model folders' files: [`inside_folder`] (names confined to the folder, symlinks out
//!   refused), [`regular_file`] and [`read_text_capped`] (only regular files, read under a cap);
//! - images: [`read_rgb`] (sizes checked from the header before any pixel is decoded),
//!   [`preprocess`] and [`Augment`];
//! - training: [`Trainable`], the [`Trainer`] (AdamW, warmup and cosine decay, clipping,
//!   checkpoints with the optimizer's moments), [`batch_indices`] (the one seeded shuffle), and
//!   the JSON Lines logs ([`append_json_line`]), and the one training loop of every run
//!   ([`run_steps`] over a [`Batches`] source, with its [`RunEvent`]s).
//!
//! It promises: a fixed seed gives the same parameters and the same batches; a checkpoint is
//! either wholly the old one or wholly the new one after any kill; no file is left
//! half-written. Its kernels are `llarva-kernels`'.
#![warn(missing_docs)]

mod batch_norm;
mod checkpoint;
mod error;
mod folder_file;
mod image_file;
mod layers;
mod logs;
mod lora;
mod out_lock;
mod params;
mod pickle_scan;
mod preprocess;
mod run_data;
mod run_loop;
mod train;

pub use batch_norm::BatchNormNhwc;
pub use checkpoint::{
    commit_dir, crash_point, files_bytes, read_safetensors, read_weights, read_weights_in,
    recover_checkpoint, safetensors_bytes, sibling, weight_files, write_atomic, write_json,
    Precision,
};
pub use error::{NnError, Result};
pub use folder_file::{
    inside_folder, read_capped, read_folder_text, read_text_capped, regular_file, shown_name,
    MAX_JSON_BYTES, MAX_NAME_FILE_BYTES, MAX_SHOWN_NAME_CHARS, MAX_TOKENIZER_BYTES,
};
pub use image_file::{image_dimensions, read_rgb, MAX_IMAGE_SIDE_PX, MAX_PIXELS_PER_FILE_BYTE};
pub use layers::{LayerNorm, RmsNorm};
pub use logs::{append_json_line, read_points, repair_log, LogPoint, TRAIN_LOG, VAL_LOG};
pub use lora::{Linear, LoraAdapter, LoraConfig, TrainingMode, MAX_LORA_SCALE};
pub use out_lock::{ignore_file_size_signal, OutLock};
pub use params::{seeded_init, ParamStore, SplitMix64};
pub use pickle_scan::{check_pickle, MAX_PICKLE_BYTES, MAX_PICKLE_DEPTH, MAX_PICKLE_NODES};
pub use preprocess::{expand_to_square, preprocess, Augment};
pub use run_data::{ContentDigest, RunData, RUN_DATA_FILE};
pub use run_loop::{check_resume, run_steps, Batches, LoopOutcome, LoopSettings, RunEvent};
pub use train::{
    batch_indices, run_folder, LrSchedule, StepReport, TrainConfig, Trainable, Trainer,
};
