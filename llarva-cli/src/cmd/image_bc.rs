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
//! `train_log.jsonl`, `val_log.jsonl`, `loss_curve.png` and `training.json`; the loop, the split
//! and the shuffle are the model crate's [`llarva_model::run::TrainingRun`], as for `pretrain`.

use anyhow::{bail, Context};
use clap::Args;
use llarva_model::run::{
    named_config, read_grounding_items, read_items, split_by_episode, TrainingItem, TrainingRun,
    TRAIN_LOG,
};
use llarva_model::{Augment, ImageBc, ImageBcConfig, NormStats, TrainConfig, Trainer};
use llarva_prompt::{ControlPhrase, Instruction, Response};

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

/// The items of `grounding.json` files: one per frame and object seen by at least
/// `min_pixels` pixels, whose task is the object's name and whose trace is the one point where
/// it is seen (the rest of the instruction is not read by a trace-only model).
fn grounding_items(
    paths: &[std::path::PathBuf],
    min_pixels: u32,
) -> anyhow::Result<Vec<TrainingItem>> {
    Ok(read_grounding_items(paths, min_pixels)?
        .into_iter()
        .map(|g| TrainingItem {
            image: g.image,
            episode: g.episode,
            instruction: Instruction {
                robot: String::new(),
                control: ControlPhrase::JointVelocity,
                task: g.object,
                history: Vec::new(),
                horizon: None,
                ask_trace: true,
            },
            response: Response {
                trace: Some(vec![g.at]),
                actions: Vec::new(),
            },
        })
        .collect())
}

/// The model of a fresh run, its sizes read off the first training record.
fn fresh_model(args: &ImageBcArgs, train: &[TrainingItem]) -> anyhow::Result<ImageBc> {
    let model_config = named_config(&args.config).with_context(|| "--config")?;
    let config = if args.grounding {
        ImageBcConfig::trace_only(&model_config, 1)
    } else if args.trace_only {
        if args.trace_points == 0 {
            bail!("--trace-only needs --trace-points above 0");
        }
        ImageBcConfig::trace_only(&model_config, args.trace_points)
    } else {
        let first = &train[0];
        let action_dim = first.response.actions.first().map_or(0, Vec::len);
        let state_dim = first.instruction.history.last().map_or(0, Vec::len);
        if action_dim == 0 {
            bail!(
                "the record of {} has no action to learn",
                first.image.display()
            );
        }
        ImageBcConfig::baseline(&model_config, args.trace_points, action_dim, state_dim)
    };
    let task_words = if args.task_words || args.grounding {
        ImageBcConfig::task_vocabulary(train.iter().map(|i| i.instruction.task.as_str()))
    } else {
        Vec::new()
    };
    let config = ImageBcConfig {
        pooled: args.pooled,
        attention_heads: args.attention_heads,
        pointing_weight: args.pointing_weight,
        task_words,
        ..config
    };
    let mut model = ImageBc::random(config, args.common.seed, true)?;
    if !args.trace_only && !args.grounding {
        model.set_stats(Some(NormStats::from_samples(
            train.iter().map(|i| (&i.instruction, &i.response)),
        )));
    }
    Ok(model)
}

/// Runs `llarva image-bc`.
pub fn run(args: ImageBcArgs) -> anyhow::Result<()> {
    let common = &args.common;
    let config = common.run_config()?;
    config.prepare_out().map_err(cli_error)?;
    let items = if args.grounding {
        grounding_items(&common.data, args.min_pixels)?
    } else {
        read_items(&common.data)?
    };
    let (train, val) = split_by_episode(items, common.val_fraction, common.seed);
    if train.is_empty() {
        bail!("no training records are left after the validation split");
    }
    let run = TrainingRun {
        config: &config,
        train: &train,
        val: &val,
        grounding: &[],
        grounding_share: 0.0,
        validate_at_stop: true,
    };
    let ckpt = config.checkpoint_dir();
    let (model, mut trainer) = if config.resumes() {
        run.run_data().check_resume(&ckpt)?;
        let model = ImageBc::load(&ckpt, true)
            .with_context(|| format!("cannot resume from {}", ckpt.display()))?;
        let trainer = Trainer::resume_for(&model, &ckpt, &candle_core::Device::Cpu)
            .with_context(|| format!("cannot resume from {}", ckpt.display()))?;
        config.check_resumed(trainer.config())?;
        (model, trainer)
    } else {
        let model = fresh_model(&args, &train)?;
        let total = config.total_steps(train.len());
        let trainer_config = TrainConfig {
            schedule: config.schedule(total, 5e-4),
            batch_size: common.batch_size,
            seed: common.seed,
            // Colour jitter only. Shifts would move the trace targets with the image
            // (`ImageBc` does), but on grounding they did no better at 600 steps
            // (docs/training.md).
            augment: config.augment.then_some(Augment {
                max_shift_px: 0,
                ..Augment::default()
            }),
            log: Some(common.out.join(TRAIN_LOG)),
            ..TrainConfig::default()
        };
        let trainer = Trainer::new(&model, trainer_config)?;
        (model, trainer)
    };
    let mut progress = Progress::new("image-bc", common.json);
    let outcome = run.run(&mut trainer, &model, &mut |event| progress.observe(event));
    progress.finish();
    let outcome = outcome.map_err(cli_error)?;
    if !outcome.stopped_early {
        model
            .save(&common.out)
            .with_context(|| format!("cannot save the model in {}", common.out.display()))?;
    }
    report(
        "image-bc",
        common,
        &outcome,
        None,
        Some(model.config().action_dim == 0),
        "mean squared error (normalised units)",
    )
}
