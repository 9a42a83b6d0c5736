//! `llarva pretrain` and `llarva fine-tune`: the paper's two training steps.
//!
//! Step 1 trains every weight of a fresh model on a mix of robots, control modes and tasks;
//! step 2 freezes that base and trains a LoRA adapter (and the projector) on the downstream
//! task(s). The run itself (the validation split by whole episodes, the shuffle, checkpoints
//! every N steps to `OUT/checkpoints/last` for `--resume`, the logs `OUT/train_log.jsonl` and
//! `OUT/val_log.jsonl`) is the model crate's [`llarva_model::run::LlarvaTraining`]; this module
//! parses the flags, shows progress, draws `OUT/loss_curve.png` and prints the summary.

use std::path::PathBuf;

use anyhow::{bail, Context};
use candle_core::Device;
use clap::Args;
use indicatif::ProgressBar;
use llarva_bridge::{lerobot, runs::TrainingSummary};
use llarva_model::run::{
    named_config, LlarvaStart, LlarvaTraining, RunConfig, RunEvent, RunOutcome,
};
use llarva_model::{LoraConfig, ModelError};

/// Options shared by both training steps.
#[derive(Debug, Clone, Args)]
pub struct CommonArgs {
    /// Dataset files (LLaVA JSON or JSON Lines; images relative to each file's folder), or
    /// LeRobot folders (`lerobot:DIR[#camera=KEY,robot=R,steps=N]`: docs/datasets.md).
    #[arg(long, required = true, num_args = 1.., value_name = "DATASET")]
    pub data: Vec<PathBuf>,
    /// The output folder.
    #[arg(long)]
    pub out: PathBuf,
    /// Passes over the training records.
    #[arg(long, default_value_t = 3)]
    pub epochs: usize,
    /// Stop after this many optimizer steps in all (instead of the epochs' count).
    #[arg(long)]
    pub max_steps: Option<usize>,
    /// Peak learning rate (default: 1e-3 for pretrain, 5e-4 for fine-tune).
    #[arg(long)]
    pub lr: Option<f64>,
    /// Records per optimizer step.
    #[arg(long, default_value_t = 8)]
    pub batch_size: usize,
    /// Warmup steps (default: 5% of the steps).
    #[arg(long)]
    pub warmup: Option<usize>,
    /// Seed of the initialisation, the split, the shuffle, augmentation and dropout.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// A checkpoint and validation loss every this many steps [default: 200; on resume, the run's]
    #[arg(long)]
    pub checkpoint_every: Option<usize>,
    /// Share of episodes held out for validation, 0 for none [default: 0.05; on resume, the run's]
    #[arg(long)]
    pub val_fraction: Option<f64>,
    /// Validation records used at each evaluation (the first ones of the held-out episodes).
    #[arg(long, default_value_t = 64)]
    pub val_records: usize,
    /// Train without image augmentation (by default, brightness and contrast jitter).
    #[arg(long)]
    pub no_augment: bool,
    /// Stop after this many steps of this invocation, leaving a checkpoint to `--resume` from
    /// (for job slots with a time limit).
    #[arg(long, value_name = "STEPS")]
    pub stop_after: Option<usize>,
    /// Continue the run whose checkpoint is in `OUT/checkpoints/last`.
    #[arg(long, conflicts_with = "overwrite")]
    pub resume: bool,
    /// Replace what `OUT` holds.
    #[arg(long)]
    pub overwrite: bool,
    /// Clip the gradient's global norm to this before each update (0: no clipping).
    #[arg(long, default_value_t = 1.0, value_name = "NORM")]
    pub max_grad_norm: f64,
    /// Print a JSON summary instead of text.
    #[arg(long)]
    pub json: bool,
}

/// Step 1: pre-train every weight of a new model.
#[derive(Debug, Args)]
pub struct PretrainArgs {
    #[command(flatten)]
    common: CommonArgs,
    /// The architecture: `tiny` (llarva-tiny, the default model), `micro` (seconds to train,
    /// for smoke tests), a preset name, or a `config.json` file. Default: tiny; a resumed run
    /// keeps its checkpoint's, and refuses another.
    #[arg(long)]
    config: Option<String>,
    /// Which part of the answer the model writes first, overriding the config's: the trace
    /// (plans before acting, the paper's order) or the actions (inference can stop after them).
    #[arg(long, value_enum)]
    answer_order: Option<OrderArg>,
    /// Start every weight from this model folder, its architecture included (a model trained
    /// on grounding questions, say, then trained on the mix).
    #[arg(long, value_name = "DIR", conflicts_with_all = ["config", "answer_order", "pointing_weight"])]
    init: Option<PathBuf>,
    /// Start the vision tower from a pre-trained encoder: a folder written by
    /// `llarva image-bc --trace-only` (or any model folder, or `.safetensors` file, with the
    /// same `vision_config`'s `vision_tower.*` weights).
    #[arg(long, value_name = "DIR|FILE")]
    vision_init: Option<PathBuf>,
    /// Keep the `--vision-init` encoder fixed: only the projector and the decoder learn, as
    /// LLaVA trains on top of its CLIP encoder.
    #[arg(long, requires = "vision_init")]
    freeze_vision: bool,
    /// Weight of the decoder's pointing loss, overriding the config's: the first answer
    /// state scores the image tokens and learns the patch where the record's trace ends (the
    /// object the task names). Without it a decoder trained from scratch does not learn which
    /// object a colour word names (docs/training.md).
    #[arg(long, value_name = "WEIGHT", allow_negative_numbers = true)]
    pointing_weight: Option<f64>,
    /// Co-train on grounding questions ("where is the purple sphere in the image?", answered
    /// with its point) made from these `grounding.json` files of `llarva demos`: every named
    /// object seen by 4 pixels or more in each frame. Frames of held-out episodes are left out.
    #[arg(long, value_name = "FILE", num_args = 1..)]
    grounding: Vec<PathBuf>,
    /// With `--grounding`: the share of steps whose batch is grounding questions (the others
    /// are records).
    #[arg(long, default_value_t = 0.5, value_name = "SHARE")]
    grounding_share: f64,
}

/// The order of the answer's parts, as `--answer-order` spells it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum OrderArg {
    /// The trajectory, then the actions.
    TraceFirst,
    /// The actions, then the trajectory.
    ActionsFirst,
}

impl From<OrderArg> for llarva_prompt::AnswerOrder {
    fn from(order: OrderArg) -> Self {
        match order {
            OrderArg::TraceFirst => llarva_prompt::AnswerOrder::TraceFirst,
            OrderArg::ActionsFirst => llarva_prompt::AnswerOrder::ActionsFirst,
        }
    }
}

/// Step 2: fine-tune a LoRA adapter on top of a pre-trained base.
#[derive(Debug, Args)]
pub struct FineTuneArgs {
    #[command(flatten)]
    common: CommonArgs,
    /// The pre-trained model folder (from `llarva pretrain`).
    #[arg(long)]
    base: PathBuf,
    /// The adapter's rank.
    #[arg(long, default_value_t = 16)]
    lora_r: usize,
    /// The adapter's scale numerator (the update is scaled by alpha / r).
    #[arg(long, default_value_t = 32.0)]
    lora_alpha: f64,
    /// The key layout of the written adapter, for peft to load it onto transformers' llava-hf
    /// model: `transformers5` (4.52 and later, and 5.x) or `transformers4` (before 4.52).
    #[arg(long, default_value = "transformers5", value_parser = parse_peft_layout)]
    peft_layout: llarva_model::PeftLayout,
}

fn parse_peft_layout(arg: &str) -> Result<llarva_model::PeftLayout, String> {
    llarva_model::PeftLayout::from_arg(arg).map_err(|e| e.to_string())
}

impl CommonArgs {
    /// The run's settings, the flags checked.
    ///
    /// # Errors
    /// A flag out of range, named.
    pub(crate) fn run_config(&self) -> anyhow::Result<RunConfig> {
        if self.batch_size == 0 {
            bail!("--batch-size must be at least 1");
        }
        if let Some(f) = self.val_fraction.filter(|f| !(0.0..1.0).contains(f)) {
            bail!("--val-fraction {f} must be in [0, 1)");
        }
        if self.checkpoint_every == Some(0) {
            bail!("--checkpoint-every must be at least 1");
        }
        Ok(RunConfig {
            datasets: self.data.clone(),
            out: self.out.clone(),
            epochs: self.epochs,
            max_steps: self.max_steps,
            lr: self.lr,
            batch_size: self.batch_size,
            warmup: self.warmup,
            seed: self.seed,
            checkpoint_every: self.checkpoint_every,
            val_fraction: self.val_fraction,
            val_records: self.val_records,
            augment: !self.no_augment,
            stop_after: self.stop_after,
            resume: self.resume,
            overwrite: self.overwrite,
            max_grad_norm: Some(self.max_grad_norm).filter(|n| *n != 0.0),
        })
    }
}

/// A run's error in the words of the command line: the flags that fix it.
pub(crate) fn cli_error(err: ModelError) -> anyhow::Error {
    match err {
        ModelError::OutputOccupied { out } => anyhow::anyhow!(
            "the output folder {} is not empty; pass --resume to continue its run, --overwrite to replace it, or choose another --out",
            out.display()
        ),
        ModelError::NoCheckpoint { out } => anyhow::anyhow!(
            "--resume: {} holds no checkpoint (checkpoints/last)",
            out.display()
        ),
        ModelError::Diverged {
            step,
            loss,
            peak_lr,
        } => anyhow::anyhow!(
            "the loss became {loss} at step {step}; lower --lr (now {peak_lr}) and --resume from the last checkpoint"
        ),
        ModelError::VisionInit { path, source } => {
            anyhow::Error::from(*source).context(format!("--vision-init {}", path.display()))
        }
        other => other.into(),
    }
}

/// The progress bar of a run, fed by its [`RunEvent`]s.
pub(crate) struct Progress {
    command: &'static str,
    quiet: bool,
    bar: Option<ProgressBar>,
}

impl Progress {
    /// A bar for `command`, hidden when `quiet` (`--json`).
    pub(crate) fn new(command: &'static str, quiet: bool) -> Progress {
        Progress {
            command,
            quiet,
            bar: None,
        }
    }

    /// Shows one event.
    pub(crate) fn observe(&mut self, event: &RunEvent) {
        match *event {
            RunEvent::Started {
                first_step,
                total_steps,
            } => {
                let bar =
                    crate::cmd::sim_args::progress(total_steps as u64, self.command, self.quiet);
                bar.set_position(first_step as u64);
                self.bar = Some(bar);
            }
            RunEvent::Step(report) => {
                if let Some(bar) = &self.bar {
                    bar.inc(1);
                    bar.set_message(format!("loss {:.4} lr {:.2e}", report.loss, report.lr));
                }
            }
            RunEvent::Validation { step, loss } => {
                if let Some(bar) = &self.bar {
                    bar.println(format!("step {step}: validation loss {loss:.4}"));
                }
            }
        }
    }

    /// A line above the bar (on stderr when it is hidden); none before the run starts.
    pub(crate) fn say(&self, line: String) {
        self.bar
            .iter()
            .for_each(|bar| crate::cmd::keyframe::say(bar, line.clone()));
    }

    /// Clears the bar.
    pub(crate) fn finish(&self) {
        if let Some(bar) = &self.bar {
            bar.finish_and_clear();
        }
    }
}

/// Reports a run's end: the stop message when it stopped early, else the loss curve,
/// `OUT/training.json` and the summary (as JSON with `--json`).
pub(crate) fn report(
    command: &'static str,
    common: &CommonArgs,
    outcome: &RunOutcome,
    base: Option<PathBuf>,
    trace_only: Option<bool>,
    y_desc: &str,
) -> anyhow::Result<()> {
    let out = &common.out;
    if outcome.stopped_early {
        return Ok(crate::cmd::output::print(|w| {
            writeln!(
                w,
                "stopped at step {} of {} as asked; the checkpoint is in {}, continue with --resume",
                outcome.steps,
                outcome.total_steps,
                out.join("checkpoints/last").display()
            )
        })?);
    }
    let mut summary = TrainingSummary {
        command,
        out,
        base,
        datasets: &common.data,
        trace_only,
        outcome,
        loss_curve: PathBuf::new(),
    };
    let text = summary.write(y_desc)?;
    crate::cmd::output::print(|w| match common.json {
        true => writeln!(w, "{text}"),
        false => summary.write_text(w),
    })?;
    Ok(())
}

/// Runs one training step of the paper with a progress bar, then reports it.
fn train(command: &'static str, common: &CommonArgs, start: LlarvaStart) -> anyhow::Result<()> {
    let base = match &start {
        LlarvaStart::FineTune { base, .. } => Some(base.clone()),
        LlarvaStart::Pretrain { .. } => None,
    };
    let training = LlarvaTraining {
        config: common.run_config()?,
        start,
    };
    let mut progress = Progress::new(command, common.json);
    let outcome = training.run_with(&Device::Cpu, &lerobot::read, &mut |e| progress.observe(e));
    progress.finish();
    let outcome = outcome.map_err(cli_error)?;
    report(
        command,
        common,
        &outcome,
        base,
        None,
        "cross-entropy (nats per answer token)",
    )
}

/// Runs `llarva pretrain`.
pub fn pretrain(args: PretrainArgs) -> anyhow::Result<()> {
    let share = args.grounding_share;
    let in_range = share > 0.0 && share < 1.0;
    if !args.grounding.is_empty() && !in_range {
        bail!("--grounding-share {share} must be between 0 and 1 (exclusive)");
    }
    // A resumed run continues its checkpoint's architecture; one given for it (the same
    // command with --resume added) must be the checkpoint's. A resume with no checkpoint yet
    // starts from the beginning, with the given one.
    let run = args.common.run_config()?;
    let resumes = args.common.resume && run.has_checkpoint();
    if args.common.resume && !resumes && args.config.is_none() && args.init.is_none() {
        // Nothing to continue: a new run, whose architecture must be named rather than fall
        // to a default the user may not have meant.
        bail!(
            "--resume found no checkpoint in {}: to begin the run there, name its --config (tiny, micro, llarva-tiny-conv or a file) or --init",
            run.out.display()
        );
    }
    let given =
        args.config.is_some() || args.answer_order.is_some() || args.pointing_weight.is_some();
    let config = if args.init.is_some() || (resumes && !given) {
        None
    } else {
        let mut config = match args.config.as_deref() {
            None if resumes => run.checkpoint_config()?,
            name => named_config(name.unwrap_or("tiny")).with_context(|| "--config")?,
        };
        if let Some(order) = args.answer_order {
            config.answer_format.order = order.into();
        }
        if let Some(weight) = args.pointing_weight {
            config.pointing_weight = weight;
            config
                .validate()
                .with_context(|| format!("--pointing-weight {weight}"))?;
        }
        if resumes {
            run.check_resumed_architecture(&config)?;
        }
        (!resumes).then(|| Box::new(config))
    };
    train(
        "pretrain",
        &args.common,
        LlarvaStart::Pretrain {
            config,
            init: args.init,
            vision_init: args.vision_init,
            freeze_vision: args.freeze_vision,
            grounding: args.grounding,
            grounding_share: share,
        },
    )
}

/// Runs `llarva fine-tune`.
pub fn fine_tune(args: FineTuneArgs) -> anyhow::Result<()> {
    if args.lora_r == 0 {
        bail!("--lora-r must be at least 1");
    }
    let has_checkpoint = args.common.run_config()?.has_checkpoint();
    // A resume with no checkpoint yet starts from the beginning, on the base.
    let resumes = args.common.resume && has_checkpoint;
    if !resumes && !args.base.join("config.json").is_file() {
        bail!(
            "--base {}: no model there (config.json is missing)",
            args.base.display()
        );
    }
    train(
        "fine-tune",
        &args.common,
        LlarvaStart::FineTune {
            base: args.base,
            lora: LoraConfig::new(args.lora_r, args.lora_alpha),
            peft_layout: args.peft_layout,
        },
    )
}
