//! Does the image embedding an action is fed say how high the target is? For the first frame
//! of each reach_target episode under the given dataset folders, the projected image features
//! of the token holding the target's pixel (the token an action at its point receives), with
//! the target's height (the first keyframe's z) and its pixel count. Writes one JSON line per
//! scene, with what the fed-value directions read there (`null` for a model without them);
//! a ridge fit on them (`research/fed_embedding_probe.py`) says whether the height is in the
//! embedding or read elsewhere.
//!
//! `cargo run --release -p llarva-research --example height_probe -- MODEL_DIR OUT.jsonl DATA_DIR...`
use std::io::Write;
use std::path::Path;

use candle_core::Device;
use llarva_model::Llarva;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().collect();
    if args.len() < 4 {
        return Err("usage: height_probe MODEL_DIR OUT.jsonl DATA_DIR...".into());
    }
    let model = Llarva::load(Path::new(&args[1]), &Device::Cpu)?;
    let side = model.config().image_tokens_per_side();
    let mut out = std::io::BufWriter::new(std::fs::File::create(&args[2])?);
    for data in &args[3..] {
        let root = Path::new(data).join("episodes/reach_target");
        let mut dirs: Vec<_> = std::fs::read_dir(&root)?
            .filter_map(|e| e.ok().map(|e| e.path()))
            .collect();
        dirs.sort();
        for dir in dirs {
            let episode: serde_json::Value =
                serde_json::from_reader(std::fs::File::open(dir.join("episode.json"))?)?;
            let step = &episode["steps"][0];
            let target = &step["objects"][0];
            let (x, y) = (
                target["x"].as_f64().unwrap_or(0.0),
                target["y"].as_f64().unwrap_or(0.0),
            );
            let image = image::open(dir.join("front_rgb/000000.png"))?.to_rgb8();
            let (w, h) = image.dimensions();
            let col = ((x / f64::from(w) * side as f64) as usize).min(side - 1);
            let row = ((y / f64::from(h) * side as f64) as usize).min(side - 1);
            let features = model.image_features(&model.preprocess(&image)?.unsqueeze(0)?)?;
            let token: Vec<f32> = features.get(0)?.get(row * side + col)?.to_vec1()?;
            let at = llarva_prompt::Point {
                x: x as i32,
                y: y as i32,
            };
            let fed = model.fed_values_at(&image, at)?;
            let line = serde_json::json!({
                "fed": fed,
                "z": step["action"][2],
                "x": x, "y": y, "pixels": target["pixels"],
                "features": token,
            });
            writeln!(out, "{line}")?;
        }
    }
    Ok(())
}
