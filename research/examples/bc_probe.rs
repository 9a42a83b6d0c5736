//! How well does an image-BC model do open loop, on frames it did not see? For N records of a
//! dataset (say, the expert's demos of the evaluation scenes): the error of its action against
//! the record's in units of each component's spread over those records, and the pixel error
//! of its trace's end point against the record's, next to what always answering the records'
//! mean would score. Closed-loop failure with a small open-loop error points at drift; a large
//! one at generalisation.
//!
//! Given a `grounding.json` of `llarva demos` instead, it asks a grounding model
//! (`llarva image-bc --grounding`, or a LLARVA model co-trained on grounding questions with
//! `llarva pretrain --grounding`) where each object of N frames named once in its frame is
//! (per kind of object too: how many points land on another object), and prints the mean
//! pixel error, its median, the shares within 3 and 8 px (a sphere is about 8 px wide at
//! 128 px) and beyond 16 px (a patch: another object, or the wrong patch), and what the mean
//! position scores.
//!
//! `cargo run --release -p llarva-research --example bc_probe -- MODEL_DIR ANNOTATIONS.json [N]`
use std::path::Path;

use llarva_model::ImageBc;
use llarva_prompt::Instruction;

/// Where a grounding model puts a named object: an `ImageBc` trained with `--grounding`, or a
/// LLARVA model co-trained on grounding questions (`llarva pretrain --grounding`).
enum Locator {
    ImageBc(Box<ImageBc>),
    Llarva(Box<llarva_model::Llarva>),
}

impl Locator {
    /// The point (pixel indices) the model gives for `name` in `image`.
    fn locate(
        &self,
        image: &image::RgbImage,
        name: &str,
    ) -> Result<(i32, i32), Box<dyn std::error::Error>> {
        match self {
            Locator::ImageBc(model) => {
                let instruction = Instruction {
                    task: name.to_string(),
                    history: Vec::new(),
                    ..Instruction::example()
                };
                let answer = model.predict(image, &instruction)?;
                let Some(p) = answer.trace.as_ref().and_then(|t| t.first()) else {
                    return Err("the model writes no trace point: is it a grounding model?".into());
                };
                Ok((p.x, p.y))
            }
            Locator::Llarva(model) => {
                let p = model.point_at(image, &llarva_prompt::Grounding::new(name))?;
                Ok((p.x, p.y))
            }
        }
    }
}

/// Pixel errors of a grounding model on the objects of `n` frames of a `grounding.json`.
fn grounding(model: &Locator, data: &Path, n: usize) -> Result<(), Box<dyn std::error::Error>> {
    let root = data.parent().unwrap_or(Path::new("."));
    let frames: Vec<serde_json::Value> = serde_json::from_str(&std::fs::read_to_string(data)?)?;
    let stride = (frames.len() / n.max(1)).max(1);
    let (mut found, mut truth) = (Vec::new(), Vec::new());
    let dist = |a: (f64, f64), b: (f64, f64)| ((a.0 - b.0).powi(2) + (a.1 - b.1).powi(2)).sqrt();
    // Per kind of object (the name's last word): errors, and how many points land within 4 px
    // of another object of the frame (the wrong object named) rather than the one asked.
    let mut kinds: std::collections::BTreeMap<String, (Vec<f64>, usize)> = Default::default();
    let mut confusions: std::collections::BTreeMap<String, usize> = Default::default();
    for frame in frames.iter().step_by(stride).take(n) {
        let image = frame["image"].as_str().ok_or("a frame without an image")?;
        let image = image::open(root.join(image))?.to_rgb8();
        let objects = frame["objects"]
            .as_array()
            .ok_or("a frame without objects")?;
        let at = |o: &serde_json::Value| {
            let v = |k: &str| o[k].as_f64().unwrap_or(f64::NAN);
            (v("x"), v("y"))
        };
        for (i, object) in objects.iter().enumerate() {
            let name = object["name"].as_str().unwrap_or_default();
            // Named once in the frame only: "the button base" of three has no one answer.
            let named = objects
                .iter()
                .filter(|o| o["name"] == object["name"])
                .count();
            if object["pixels"].as_u64().unwrap_or(0) < 4 || named > 1 {
                continue;
            }
            let (x, y) = model.locate(&image, name)?;
            // Predicted points are pixel indices; a pixel's centre is at +0.5.
            let point = (f64::from(x) + 0.5, f64::from(y) + 0.5);
            let landed = objects.iter().enumerate().find(|(j, o)| {
                *j != i && dist(point, at(o)) <= 4.0 && dist(point, at(object)) > 4.0
            });
            let wrong = landed.is_some();
            if let Some((_, o)) = landed {
                let pair = format!("{name} -> {}", o["name"].as_str().unwrap_or_default());
                *confusions.entry(pair).or_insert(0usize) += 1;
            }
            let kind = kinds
                .entry(name.rsplit(' ').next().unwrap_or_default().to_owned())
                .or_default();
            kind.0.push(dist(point, at(object)));
            kind.1 += usize::from(wrong);
            found.push(point);
            truth.push(at(object));
        }
    }
    for (kind, (mut errors, wrong)) in kinds {
        errors.sort_by(f64::total_cmp);
        println!(
            "  {kind}: {} objects, median {:.1} px, {:.0} % beyond 8 px, {:.0} % at another object",
            errors.len(),
            errors[errors.len() / 2],
            100.0 * errors.iter().filter(|e| **e > 8.0).count() as f64 / errors.len() as f64,
            100.0 * wrong as f64 / errors.len() as f64
        );
    }
    let mut confusions: Vec<_> = confusions.into_iter().collect();
    confusions.sort_by_key(|c| std::cmp::Reverse(c.1));
    let top: Vec<String> = confusions
        .iter()
        .take(12)
        .map(|(pair, n)| format!("{pair} {n}"))
        .collect();
    println!("  asked -> pointed at, most often: {}", top.join(", "));
    let k = truth.len().max(1) as f64;
    let errors: Vec<f64> = found
        .iter()
        .zip(&truth)
        .map(|(a, b)| dist(*a, *b))
        .collect();
    let mean = (
        truth.iter().map(|t| t.0).sum::<f64>() / k,
        truth.iter().map(|t| t.1).sum::<f64>() / k,
    );
    let blind = truth.iter().map(|t| dist(mean, *t)).sum::<f64>() / k;
    let within = |px: f64| 100.0 * errors.iter().filter(|e| **e <= px).count() as f64 / k;
    let mut sorted = errors.clone();
    sorted.sort_by(f64::total_cmp);
    let median = sorted.get(sorted.len() / 2).copied().unwrap_or(f64::NAN);
    println!(
        "{} objects: model mean {:.1} px, median {median:.1} px, {:.0} % within 3 px, {:.0} % within 8 px, {:.0} % beyond 16 px (another object or patch); the mean position {blind:.1} px",
        truth.len(),
        errors.iter().sum::<f64>() / k,
        within(3.0),
        within(8.0),
        100.0 - within(16.0)
    );
    Ok(())
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().collect();
    if args.len() < 3 {
        return Err("usage: bc_probe MODEL_DIR ANNOTATIONS.json [N]".into());
    }
    let data = Path::new(&args[2]);
    let n: usize = args.get(3).map_or(Ok(200), |s| s.parse())?;
    if data.file_name().is_some_and(|f| f == "grounding.json") {
        let locator = if Path::new(&args[1]).join("image_bc.json").is_file() {
            Locator::ImageBc(Box::new(ImageBc::load(&args[1], false)?))
        } else {
            Locator::Llarva(Box::new(llarva_model::Llarva::load(
                &args[1],
                &candle_core::Device::Cpu,
            )?))
        };
        return grounding(&locator, data, n);
    }
    let model = ImageBc::load(&args[1], false)?;
    let root = data.parent().unwrap_or(Path::new("."));
    let samples: Vec<_> = llarva_prompt::read_dataset(data)?
        .into_iter()
        .filter_map(Result::ok)
        .collect();
    let stride = (samples.len() / n).max(1);
    let (mut predicted, mut labels, mut ends, mut label_ends) = (vec![], vec![], vec![], vec![]);
    for s in samples.iter().step_by(stride).take(n) {
        let (Some(image), Some(response)) = (&s.image, &s.response) else {
            continue;
        };
        let image = image::open(root.join(image))?.to_rgb8();
        let answer = model.predict(&image, &s.instruction)?;
        if let (Some(a), Some(l)) = (answer.actions.first(), response.actions.first()) {
            predicted.push(a.clone());
            labels.push(l.clone());
        }
        if let (Some(t), Some(l)) = (
            answer.trace.as_ref().and_then(|t| t.last()),
            response.trace.as_ref().and_then(|t| t.last()),
        ) {
            ends.push((f64::from(t.x), f64::from(t.y)));
            label_ends.push((f64::from(l.x), f64::from(l.y)));
        }
    }
    let dims = labels.first().map_or(0, Vec::len);
    println!("{} records, {dims} action components", labels.len());
    let (mut model_total, mut varying) = (0.0, 0usize);
    for d in 0..dims {
        let col: Vec<f64> = labels.iter().map(|l| l[d]).collect();
        let mean = col.iter().sum::<f64>() / col.len() as f64;
        let std = (col.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / col.len() as f64).sqrt();
        let rmse = (predicted
            .iter()
            .zip(&labels)
            .map(|(p, l)| (p[d] - l[d]).powi(2))
            .sum::<f64>()
            / labels.len() as f64)
            .sqrt();
        if std < 1e-9 {
            println!("action[{d}]: constant in these records, model rmse {rmse:.4}");
            continue;
        }
        model_total += rmse / std;
        varying += 1;
        println!(
            "action[{d}]: label std {std:.4}, model rmse {rmse:.4} ({:.2} std)",
            rmse / std
        );
    }
    println!(
        "action, mean over the varying components: model {:.2} std (the mean action scores 1.00)",
        model_total / varying.max(1) as f64
    );
    if !ends.is_empty() {
        let k = ends.len() as f64;
        let mx = label_ends.iter().map(|e| e.0).sum::<f64>() / k;
        let my = label_ends.iter().map(|e| e.1).sum::<f64>() / k;
        let dist =
            |a: (f64, f64), b: (f64, f64)| ((a.0 - b.0).powi(2) + (a.1 - b.1).powi(2)).sqrt();
        let model_err = ends
            .iter()
            .zip(&label_ends)
            .map(|(a, b)| dist(*a, *b))
            .sum::<f64>()
            / k;
        let mean_err = label_ends.iter().map(|b| dist((mx, my), *b)).sum::<f64>() / k;
        println!("trace end point: model {model_err:.1} px, the mean end point {mean_err:.1} px");
    }
    Ok(())
}
