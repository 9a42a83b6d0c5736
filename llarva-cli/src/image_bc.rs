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
//! `train_log.jsonl`, `val_log.jsonl`, `loss_curve.png` and `training.json`.

use std::time::Instant;

use anyhow::{bail, Context};
use clap::Args;
use llarva_model::{
    Augment, ImageBc, ImageBcConfig, ImageBcExample, LrSchedule, NormStats, TrainConfig, Trainer,
};

use llarva_prompt::{ControlMode, Instruction, Response};

use crate::train::{
    append_json_line, batch_indices, draw_loss_curve, named_config, prepare_out, read_items, split,
    validation_loss, CommonArgs, Item, RunData, Summary, ValPoint,
};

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
fn grounding_items(paths: &[std::path::PathBuf], min_pixels: u32) -> anyhow::Result<Vec<Item>> {
    Ok(crate::dataset::read_grounding_items(paths, min_pixels)?
        .into_iter()
        .map(|g| Item {
            image: g.image,
            episode: g.episode,
            instruction: Instruction {
                robot: String::new(),
                control: ControlMode::JointVelocity,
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

fn examples(model: &ImageBc, items: &[&Item]) -> anyhow::Result<Vec<ImageBcExample>> {
    items
        .iter()
        .map(|item| {
            let image = crate::image_input::load_rgb(&item.image)
                .with_context(|| format!("cannot read {}", item.image.display()))?;
            model
                .example(image, &item.instruction, &item.response)
                .with_context(|| {
                    format!("cannot make a training example of {}", item.image.display())
                })
        })
        .collect()
}

/// The model of a fresh run, its sizes read off the first training record.
fn fresh_model(args: &ImageBcArgs, train: &[Item]) -> anyhow::Result<ImageBc> {
    let model_config = named_config(&args.config)?;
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
    if common.batch_size == 0 || common.checkpoint_every == 0 {
        bail!("--batch-size and --checkpoint-every must be at least 1");
    }
    if !(0.0..1.0).contains(&common.val_fraction) {
        bail!("--val-fraction {} must be in [0, 1)", common.val_fraction);
    }
    prepare_out(common)?;
    let out = &common.out;
    let items = if args.grounding {
        grounding_items(&common.data, args.min_pixels)?
    } else {
        read_items(&common.data)?
    };
    let (train, val) = split(items, common.val_fraction, common.seed);
    if train.is_empty() {
        bail!("no training records are left after the validation split");
    }
    let run_data = RunData {
        datasets: common.data.clone(),
        train_records: train.len(),
        val_records: val.len(),
        grounding_records: 0,
    };
    let ckpt = out.join("checkpoints/last");
    let (model, mut trainer, resumed) = if common.resume {
        run_data.check_resume(&ckpt)?;
        let model = ImageBc::load(&ckpt, true)
            .with_context(|| format!("cannot resume from {}", ckpt.display()))?;
        let trainer = Trainer::resume_for(&model, &ckpt, &candle_core::Device::Cpu)
            .with_context(|| format!("cannot resume from {}", ckpt.display()))?;
        let step = trainer.steps();
        (model, trainer, Some(step))
    } else {
        let model = fresh_model(&args, &train)?;
        let total = common
            .max_steps
            .unwrap_or(common.epochs * train.len().div_ceil(common.batch_size))
            .max(1);
        let config = TrainConfig {
            schedule: LrSchedule {
                peak: common.lr.unwrap_or(5e-4),
                warmup_steps: common.warmup.unwrap_or(total / 20).clamp(1, total),
                total_steps: total,
                min_ratio: 0.1,
            },
            batch_size: common.batch_size,
            seed: common.seed,
            // Colour jitter only. Shifts would move the trace targets with the image
            // (`ImageBc` does), but on grounding they did no better at 600 steps
            // (docs/training.md).
            augment: (!common.no_augment).then_some(Augment {
                max_shift_px: 0,
                ..Augment::default()
            }),
            log: Some(out.join("train_log.jsonl")),
            ..TrainConfig::default()
        };
        let trainer = Trainer::new(&model, config)?;
        (model, trainer, None)
    };
    let total = trainer.config().schedule.total_steps;
    let (batch_size, seed) = (trainer.config().batch_size, trainer.config().seed);
    let trainable = trainer.parameter_count();
    let bar = crate::sim_args::progress(total as u64, "image-bc", common.json);
    bar.set_position(trainer.steps() as u64);
    let (started, first_step) = (Instant::now(), trainer.steps());
    let (mut last_loss, mut last_val) = (None, None);
    while trainer.steps() < total {
        let step = trainer.steps();
        let chosen: Vec<&Item> = batch_indices(train.len(), batch_size, seed, step)
            .into_iter()
            .map(|i| &train[i])
            .collect();
        let report = trainer
            .step(&model, &examples(&model, &chosen)?)
            .with_context(|| format!("training step {step}"))?;
        if !report.loss.is_finite() {
            bail!(
                "the loss became {} at step {step}; lower --lr and --resume from the last checkpoint",
                report.loss
            );
        }
        last_loss = Some(report.loss);
        bar.inc(1);
        bar.set_message(format!("loss {:.4} lr {:.2e}", report.loss, report.lr));
        let done = trainer.steps();
        let stop = common.stop_after == Some(done - first_step) && done < total;
        if done % common.checkpoint_every == 0 || done == total || stop {
            if let Some(loss) =
                validation_loss(&model, &val, common.val_records, batch_size, examples)?
            {
                append_json_line(&out.join("val_log.jsonl"), &ValPoint { step: done, loss })?;
                last_val = Some(loss);
                bar.println(format!("step {done}: validation loss {loss:.4}"));
            }
            run_data.save_checkpoint(&trainer, &model, &ckpt)?;
        }
        if stop {
            bar.finish_and_clear();
            crate::output::print(|w| {
                writeln!(
                    w,
                    "stopped at step {done} of {total} as asked; continue with --resume"
                )
            })?;
            return Ok(());
        }
    }
    bar.finish_and_clear();
    let wall = started.elapsed().as_secs_f64();
    model
        .save(out)
        .with_context(|| format!("cannot save the model in {}", out.display()))?;
    let summary = Summary {
        command: "image-bc",
        out: out.clone(),
        base: None,
        datasets: common.data.clone(),
        trace_only: Some(model.config().action_dim == 0),
        train_records: train.len(),
        grounding_records: None,
        val_records: val.len(),
        trainable_parameters: trainable,
        steps: trainer.steps(),
        batch_size,
        peak_lr: trainer.config().schedule.peak,
        final_train_loss: last_loss,
        final_val_loss: last_val,
        wall_time_s: wall,
        samples_per_s: ((trainer.steps() - first_step) * batch_size) as f64 / wall.max(1e-9),
        resumed_from_step: resumed,
        loss_curve: draw_loss_curve(out, "image-bc", "mean squared error (normalised units)")?,
    };
    llarva_model::write_atomic(
        &out.join("training.json"),
        serde_json::to_string_pretty(&summary)?.as_bytes(),
    )?;
    crate::output::print(|w| {
        if common.json {
            serde_json::to_writer_pretty(&mut *w, &summary)?;
            return writeln!(w);
        }
        writeln!(
            w,
            "image-bc: {} steps of {batch_size} on {} records ({} held out) in {wall:.1} s, {:.1} samples/s",
            summary.steps, summary.train_records, summary.val_records, summary.samples_per_s
        )?;
        if let (Some(loss), Some(val)) = (last_loss, last_val) {
            writeln!(w, "final train loss {loss:.4}, validation loss {val:.4}")?;
        }
        writeln!(
            w,
            "saved the model in {}; loss curve {}",
            out.display(),
            summary.loss_curve.display()
        )
    })?;
    Ok(())
}
