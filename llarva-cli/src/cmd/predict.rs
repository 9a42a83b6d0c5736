//! `llarva predict`: one image and one instruction in, the answer out.

use std::path::PathBuf;

use anyhow::Context;
use clap::Args;
use llarva_bridge::predict::{Predictor, Question};
use llarva_prompt::{Format, Response};
use llarva_trace::draw::{overlay, save_png, OverlayStyle};
use llarva_trace::{IntPixel, Trace};
use serde::Serialize;

use llarva_model::read_rgb;

/// Predict the visual trace and the next actions for one camera image.
#[derive(Debug, Args)]
pub struct PredictArgs {
    /// The camera image: PNG or JPEG, any size, RGB, RGBA or grey, 8 or 16 bit.
    image: PathBuf,
    /// The task in words, e.g. "open the top drawer".
    #[arg(long)]
    task: String,
    /// The robot's name, as the instruction writes it.
    #[arg(long, default_value = "Franka")]
    robot: String,
    /// The control mode, as the instruction writes it (default: the one the model was
    /// trained for, when it names one, else "joint velocity").
    #[arg(long)]
    control: Option<String>,
    /// The previous joint states, oldest first, as a JSON list of lists (default: h states of
    /// 7 zeros, the start of an episode, with h as the model was trained, else 5).
    #[arg(long, conflicts_with = "history_file")]
    history: Option<String>,
    /// Read the previous joint states from this JSON file.
    #[arg(long, value_name = "FILE")]
    history_file: Option<PathBuf>,
    /// How many actions to predict (n); default: as the model was trained (its
    /// `llarva_prompt.json`), else 1.
    #[arg(long)]
    steps: Option<usize>,
    /// Do not ask for the visual trace.
    #[arg(long)]
    no_trace: bool,
    /// The model folder (config.json, model.safetensors, tokenizer.json); default:
    /// `$LLARVA_MODEL`, else the repository's `models/llarva-tiny`.
    #[arg(long, value_name = "DIR")]
    model: Option<PathBuf>,
    /// A LoRA adapter (PEFT layout) to apply on top of the model: a folder, the name of one
    /// under the model's `adapters/`, `none`, or `by-task` (each task's own adapter); default:
    /// the one the model's `default_adapter` file names, if any.
    #[arg(long, value_name = "DIR|NAME")]
    adapter: Option<PathBuf>,
    /// Draw the predicted trace on the image and save it as this PNG.
    #[arg(long, value_name = "PNG")]
    overlay: Option<PathBuf>,
    /// Print the answer as JSON.
    #[arg(long)]
    json: bool,
    /// With a keyframe model: the frame's depth image, a 16-bit grey PNG in millimetres (0
    /// where nothing is hit), as `samples/` has one.
    #[arg(long, value_name = "PNG")]
    depth: Option<PathBuf>,
    /// With a keyframe model: keyframes the episode has taken so far.
    #[arg(long, default_value_t = 0)]
    keyframe: usize,
    /// With a keyframe model that reads the episode's first frame: that frame (default: the
    /// image itself, as at the first keyframe).
    #[arg(long, value_name = "IMAGE")]
    first_image: Option<PathBuf>,
    /// The first frame's depth image, as --depth (default: --depth, with the image itself).
    #[arg(long, value_name = "PNG")]
    first_depth: Option<PathBuf>,
}

#[derive(Debug, Serialize)]
struct Prediction<'a> {
    answer: String,
    actions: &'a [Vec<f64>],
    trace: Option<Vec<[i32; 2]>>,
}

/// Reads a depth PNG (`--depth`, `--first-depth`) for a frame of `width x height`.
fn read_depth(path: &std::path::Path, width: u32, height: u32) -> anyhow::Result<Vec<f32>> {
    llarva_sim::read_depth_png(path, width, height).map_err(|err| match err {
        // The size and format errors name the file already; a decoding error is said as before.
        llarva_sim::SimError::DepthSize { .. } | llarva_sim::SimError::DepthFormat { .. } => {
            err.into()
        }
        other => anyhow::Error::new(other)
            .context(format!("cannot read the depth image {}", path.display())),
    })
}

/// Runs `llarva predict` ([`llarva_bridge::predict::Predictor`]).
pub fn run(args: PredictArgs) -> anyhow::Result<()> {
    let model = crate::cmd::model_dir::resolve(args.model.as_deref())?;
    let predictor = Predictor::open(&model, args.adapter.as_deref())?;
    let history = llarva_bridge::models::read_history(
        args.history.as_deref(),
        args.history_file.as_deref(),
        predictor.trained_history(),
    )?;
    let image = read_rgb(&args.image)?;
    let depth = match &args.depth {
        Some(path) => Some(read_depth(path, image.width(), image.height())?),
        None => None,
    };
    let first = match &args.first_image {
        Some(path) => {
            let first = read_rgb(path)?;
            let depth = match &args.first_depth {
                Some(d) => Some(read_depth(d, first.width(), first.height())?),
                None => None,
            };
            Some((first, depth))
        }
        None if args.first_depth.is_some() => anyhow::bail!("--first-depth needs --first-image"),
        None => None,
    };
    if args.steps == Some(0) {
        anyhow::bail!("--steps must be at least 1");
    }
    let question = Question {
        robot: &args.robot,
        control: args.control.as_deref(),
        history,
        steps: args.steps,
        trace: !args.no_trace,
        depth_m: depth.as_deref(),
        keyframe: args.keyframe,
        first: first.as_ref().map(|(rgb, depth)| (rgb, depth.as_deref())),
        ..Question::new(&image, &args.task)
    };
    emit(&args, &image, &predictor.predict(&question)?)
}

/// Prints an answer (and draws its overlay).
fn emit(args: &PredictArgs, image: &image::RgbImage, response: &Response) -> anyhow::Result<()> {
    let answer = response.to_text(&Format::default());
    let trace: Option<Vec<[i32; 2]>> = response
        .trace
        .as_ref()
        .map(|points| points.iter().map(|p| [p.x, p.y]).collect());
    if let (Some(path), Some(points)) = (&args.overlay, &trace) {
        let pixels: Vec<IntPixel> = points.iter().map(|p| IntPixel::new(p[0], p[1])).collect();
        let predicted = Trace::from_int_pixels(&pixels);
        // Small camera frames are upscaled so that the trace is legible.
        let scale = (512 / image.width().max(image.height()).max(1)).clamp(1, 8);
        let drawn = overlay(image, None, Some(&predicted), &OverlayStyle::scaled(scale))?;
        save_png(&drawn, path)?;
    }
    let prediction = Prediction {
        answer,
        actions: &response.actions,
        trace,
    };
    crate::cmd::output::print(|out| {
        if args.json {
            serde_json::to_writer_pretty(&mut *out, &prediction)?;
            return writeln!(out);
        }
        writeln!(out, "{}", prediction.answer)?;
        for (i, action) in prediction.actions.iter().enumerate() {
            writeln!(out, "action {i}: {action:?}")?;
        }
        if let Some(points) = &prediction.trace {
            writeln!(out, "trace: {} points", points.len())?;
        }
        if let Some(path) = &args.overlay {
            writeln!(out, "overlay written to {}", path.display())?;
        }
        Ok(())
    })
    .context("writing the prediction")
}
