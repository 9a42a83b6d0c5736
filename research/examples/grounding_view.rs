//! Where does a grounding model look? For one frame of a `grounding.json`, one panel per named
//! object: the frame (4x), tinted by the first attention readout's weight on each patch, the
//! object's labelled centre (yellow square) and the model's point (green cross). The objects'
//! names are printed in panel order.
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

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().collect();
    if args.len() < 5 {
        return Err("usage: grounding_view MODEL_DIR grounding.json FRAME OUT.png".into());
    }
    let model = ImageBc::load(&args[1], false)?;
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
    let side = model.config().vision_config.patches_per_side() as u32;
    for (k, object) in objects.iter().enumerate() {
        let name = object["name"].as_str().unwrap_or_default();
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
        let pixels = model.preprocess(&image)?.unsqueeze(0)?;
        let (_, logits) = model.forward_with_logits(&pixels, &states)?;
        let logits: Vec<f32> = logits
            .ok_or("the model has no attention readout")?
            .squeeze(0)?
            .to_vec1()?;
        let top = logits.iter().copied().fold(f32::MIN, f32::max);
        let weights: Vec<f32> = logits.iter().map(|l| (l - top).exp()).collect();
        let peak = weights.iter().copied().fold(0.0, f32::max);
        let mut panel = imageops::resize(&image, w, h, imageops::FilterType::Nearest);
        for (x, y, p) in panel.enumerate_pixels_mut() {
            let cell = (y / (h / side)) * side + x / (w / side);
            let a = weights[cell as usize] / peak;
            // Dim what the readout ignores, keep what it attends to.
            for c in 0..3 {
                p.0[c] = (f32::from(p.0[c]) * (0.4 + 0.6 * a)).round() as u8;
            }
        }
        let at = |key: &str| object[key].as_f64().unwrap_or(f64::NAN);
        mark(&mut panel, at("x"), at("y"), [250, 220, 0], false);
        let answer = model.predict(&image, &instruction)?;
        if let Some(p) = answer.trace.as_ref().and_then(|t| t.first()) {
            mark(
                &mut panel,
                f64::from(p.x) + 0.5,
                f64::from(p.y) + 0.5,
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
