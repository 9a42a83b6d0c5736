//! Where does a grounding model look? For one frame of a `grounding.json`, one panel per named
//! object: the frame (4x), tinted by the model's weight on each image token (an image-BC
//! model's first attention readout, a LLARVA model's pointing head), the object's labelled
//! centre (yellow square) and the model's point (green cross). The objects' names are printed
//! in panel order.
//!
//! `cargo run --release -p llarva-research --example grounding_view -- MODEL_DIR grounding.json FRAME OUT.png`
use std::path::Path;

use candle_core::{Device, Tensor};
use image::{imageops, Rgb, RgbImage};
use llarva_model::ImageBc;
use llarva_prompt::Instruction;

const SCALE: u32 = 4;

fn mark(img: &mut RgbImage, x: f64, y: f64, colour: [u8; 3], cross: bool) {
    let (cx, cy) = ((x * f64::from(SCALE)) as i64, (y * f64::from(SCALE)) as i64);
    for d in -6i64..=6 {
        // A cross 3 px thick, or the outline of a square 13 px wide.
        let offsets: &[i64] = if cross { &[-1, 0, 1] } else { &[-6, 6] };
        for &w in offsets {
            let points = [(cx + d, cy + w), (cx + w, cy + d)];
            for (px, py) in points {
                if px >= 0 && py >= 0 && (px as u32) < img.width() && (py as u32) < img.height() {
                    img.put_pixel(px as u32, py as u32, Rgb(colour));
                }
            }
        }
    }
}

/// A grounding model: an `ImageBc` trained with `--grounding` (its first attention readout's
/// logits), or a LLARVA model with a pointing head (its pointing scores).
enum Looker {
    ImageBc(Box<ImageBc>),
    Llarva(Box<llarva_model::Llarva>),
}

type Look = (Vec<f32>, Option<(i32, i32)>);

impl Looker {
    /// Image tokens per side.
    fn side(&self) -> usize {
        match self {
            Looker::ImageBc(m) => m.config().vision_config.patches_per_side(),
            Looker::Llarva(m) => m.config().image_tokens_per_side(),
        }
    }

    /// The scores over the image tokens for `name`, and the model's point.
    fn look(&self, image: &RgbImage, name: &str) -> Result<Look, Box<dyn std::error::Error>> {
        match self {
            Looker::ImageBc(model) => {
                let instruction = Instruction {
                    task: name.to_string(),
                    history: Vec::new(),
                    ..Instruction::example()
                };
                let named: Vec<&str> = name.split(' ').collect();
                let words: Vec<f32> = model
                    .config()
                    .task_words
                    .iter()
                    .map(|w| f32::from(u8::from(named.contains(&w.as_str()))))
                    .collect();
                let states = Tensor::from_vec(words.clone(), (1, words.len()), &Device::Cpu)?;
                let pixels = model.preprocess(image)?.unsqueeze(0)?;
                let (_, logits) = model.forward_with_logits(&pixels, &states)?;
                let logits: Vec<f32> = logits
                    .ok_or("the model has no attention readout")?
                    .squeeze(0)?
                    .to_vec1()?;
                let answer = model.predict(image, &instruction)?;
                let point = answer
                    .trace
                    .as_ref()
                    .and_then(|t| t.first())
                    .map(|p| (p.x, p.y));
                Ok((logits, point))
            }
            Looker::Llarva(model) => {
                let question = llarva_prompt::Grounding::new(name);
                let scores = model.grounding_scores(image, &question)?;
                let p = model.point_at(image, &question)?;
                Ok((scores, Some((p.x, p.y))))
            }
        }
    }
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().collect();
    if args.len() < 5 {
        return Err("usage: grounding_view MODEL_DIR grounding.json FRAME OUT.png".into());
    }
    let data = Path::new(&args[2]);
    let frames: Vec<serde_json::Value> = serde_json::from_str(&std::fs::read_to_string(data)?)?;
    let frame = frames
        .get(args[3].parse::<usize>()?)
        .ok_or("no such frame in the file")?;
    let root = data.parent().unwrap_or(Path::new("."));
    let image = image::open(root.join(frame["image"].as_str().ok_or("no image")?))?.to_rgb8();
    let objects = frame["objects"].as_array().ok_or("no objects")?;
    let (w, h) = (image.width() * SCALE, image.height() * SCALE);
    let mut sheet = RgbImage::new(w * objects.len() as u32, h);
    let model = if Path::new(&args[1]).join("image_bc.json").is_file() {
        Looker::ImageBc(Box::new(ImageBc::load(&args[1], false)?))
    } else {
        Looker::Llarva(Box::new(llarva_model::Llarva::load(
            &args[1],
            &Device::Cpu,
        )?))
    };
    let side = model.side() as u32;
    for (k, object) in objects.iter().enumerate() {
        let name = object["name"].as_str().unwrap_or_default();
        let (logits, point) = model.look(&image, name)?;
        let top = logits.iter().copied().fold(f32::MIN, f32::max);
        let weights: Vec<f32> = logits.iter().map(|l| (l - top).exp()).collect();
        let peak = weights.iter().copied().fold(0.0, f32::max);
        let mut panel = imageops::resize(&image, w, h, imageops::FilterType::Nearest);
        for (x, y, p) in panel.enumerate_pixels_mut() {
            let cell = (y / (h / side)) * side + x / (w / side);
            let a = weights[cell as usize] / peak;
            // Dim what the model ignores, keep what it looks at.
            for c in 0..3 {
                p.0[c] = (f32::from(p.0[c]) * (0.4 + 0.6 * a)).round() as u8;
            }
        }
        let at = |key: &str| object[key].as_f64().unwrap_or(f64::NAN);
        mark(&mut panel, at("x"), at("y"), [250, 220, 0], false);
        if let Some((x, y)) = point {
            mark(
                &mut panel,
                f64::from(x) + 0.5,
                f64::from(y) + 0.5,
                [0, 230, 60],
                true,
            );
        }
        imageops::replace(&mut sheet, &panel, i64::from(k as u32 * w), 0);
        println!("panel {}: {name}", k + 1);
    }
    sheet.save(&args[4])?;
    Ok(())
}
