//! `llarva image-bc`: trains a vision transformer with a regression head
//! ([`llarva_model::ImageBc`]) on the same datasets as `pretrain` and `fine-tune`.
//!
//! With `--trace-only` it is the vision pre-training of the default model: the encoder learns
//! to find the gripper and the objects by regressing trace points from the image alone, and
//! `llarva pretrain --vision-init OUT` starts step 1 from it. Without, it is the paper's
//! image-only behaviour-cloning baseline (image and current state in, action out), which
//! `llarva eval --policy image-bc --model OUT` runs.
//!
//! The run writes what `pretrain` writes: `OUT/checkpoints/last` every N steps (`--resume`),
//! `train_log.jsonl`, `val_log.jsonl`, `loss_curve.png` and `training.json`; the run is the model
//! crate's [`llarva_model::run::ImageBcTraining`] (the loop, the split and the shuffle those of
//! `pretrain`). This module parses the flags and shows progress.

use anyhow::Context;
use clap::Args;
use llarva_model::run::{named_config, ImageBcTraining};

use crate::cmd::train::{cli_error, report, CommonArgs, Progress};

/// Train an image-to-action regressor: vision pre-training or the image-only BC baseline.
#[derive(Debug, Args)]
pub struct ImageBcArgs {
    #[command(flatten)]
    common: CommonArgs,
    /// The architecture whose vision encoder is trained: `tiny`, `micro`, a preset name, or a
    /// `config.json` file (only its `vision_config` and image normalisation are used).
    #[arg(long, default_value = "tiny")]
    config: String,
    /// Trace points regressed, evenly spaced in time from now to the end of the episode
    /// (0 for none, when the baseline should learn actions only).
    #[arg(long, default_value_t = 8)]
    trace_points: usize,
    /// Regress the trace from the image alone (vision pre-training for
    /// `llarva pretrain --vision-init`); otherwise the current state is an input and the
    /// action an output.
    #[arg(long)]
    trace_only: bool,
    /// The head reads the mean of the patch features instead of every patch in its place, so
    /// the encoder must write where things are into its features (as a decoder's attention
    /// needs).
    #[arg(long)]
    pooled: bool,
    /// The head reads the patches through this many attention readouts (a spatial soft-argmax
    /// whose queries the task words make), as a decoder's attention does; 0 reads them in
    /// place (or pooled).
    #[arg(long, default_value_t = 0, value_name = "N")]
    attention_heads: usize,
    /// With `--attention-heads`: weight of the pointing loss that teaches the first readout to
    /// attend to the patch where the trace ends (the named object, in grounding).
    #[arg(long, default_value_t = 0.0, value_name = "WEIGHT")]
    pointing_weight: f64,
    /// The head also reads the task, as a bag of the training tasks' words (saved with the
    /// model): a language-conditioned model, which knows which object the task names. Without
    /// it the baseline is image-only, as the paper's Image-BC.
    #[arg(long)]
    task_words: bool,
    /// `--data` names `grounding.json` files of `llarva demos` instead of records: the model
    /// learns where every named object is seen from its name ("purple sphere" to one point),
    /// a vision pre-training whose target names each object, not only the one a task is about.
    /// Implies `--trace-only --task-words` with one trace point.
    #[arg(long)]
    grounding: bool,
    /// With `--grounding`: objects seen by fewer pixels than this are left out.
    #[arg(long, default_value_t = 4, value_name = "PIXELS")]
    min_pixels: u32,
}

/// Runs `llarva image-bc`.
pub fn run(args: ImageBcArgs) -> anyhow::Result<()> {
    let common = &args.common;
    let training = ImageBcTraining {
        config: common.run_config()?,
        architecture: Box::new(named_config(&args.config).with_context(|| "--config")?),
        trace_points: args.trace_points,
        trace_only: args.trace_only,
        pooled: args.pooled,
        attention_heads: args.attention_heads,
        pointing_weight: args.pointing_weight,
        task_words: args.task_words,
        grounding: args.grounding.then_some(args.min_pixels),
    };
    let mut progress = Progress::new("image-bc", common.json);
    let done = training.run_with(&llarva_bridge::lerobot::read, &mut |e| progress.observe(e));
    progress.finish();
    let (model, outcome) = done.map_err(cli_error)?;
    report(
        "image-bc",
        common,
        &outcome,
        None,
        Some(model.config().action_dim == 0),
        "mean squared error (normalised units)",
    )
}
