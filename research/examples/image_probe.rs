//! Does a model look at its image? The loss on N dataset records with their own images against
//! the same records with each image swapped for the next record's (equal losses: the image is
//! ignored), how much the projected image features vary across images, and the gradient norm
//! of each module (is any part of the model cut off from the loss?).
//!
//! `cargo run --release -p llarva-research --example image_probe -- MODEL_DIR ANNOTATIONS.json [N [VISION_DIR]]`
//!
//! `MODEL_DIR` is a base model folder (an adapter is not applied); the records are spread
//! evenly over the file. `VISION_DIR`, a `llarva image-bc --trace-only` folder, replaces the
//! model's encoder before probing.
use std::collections::BTreeMap;
use std::path::Path;

use candle_core::Device;
use llarva_model::{Llarva, TrainExample};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().collect();
    if args.len() < 3 {
        return Err("usage: image_probe MODEL_DIR ANNOTATIONS.json [N [VISION_DIR]]".into());
    }
    let model_dir = Path::new(&args[1]);
    let data = Path::new(&args[2]);
    let n: usize = args.get(3).map_or(Ok(64), |s| s.parse())?;
    let model = Llarva::load_trainable(model_dir, &Device::Cpu)?;
    // Optionally, another encoder (a `llarva image-bc --trace-only` folder) in place of the
    // model's own, to see what it brings before step 1 changes it.
    if let Some(vision) = args.get(4) {
        let tensors = llarva_model::read_safetensors(
            &Path::new(vision).join("model.safetensors"),
            &Device::Cpu,
        )?;
        model.init_vision_tower(&tensors)?;
    }
    let samples: Vec<_> = llarva_prompt::read_dataset(data)?
        .into_iter()
        .filter_map(Result::ok)
        .collect();
    let stride = (samples.len() / n).max(1);
    let picked: Vec<_> = samples.iter().step_by(stride).take(n).cloned().collect();
    let root = data.parent().unwrap_or(Path::new("."));
    let examples = model.examples_from_samples(&picked, root)?;
    let batch = 8;
    let (mut own, mut swapped) = (0f64, 0f64);
    let mut norms: BTreeMap<String, f64> = BTreeMap::new();
    let vars = model.named_trainable_vars();
    for chunk in examples.chunks(batch) {
        let loss = model.loss(chunk)?;
        own += f64::from(loss.to_scalar::<f32>()?);
        let grads = loss.backward()?;
        for (name, var) in &vars {
            if let Some(g) = grads.get(var.as_tensor()) {
                let group = group_of(name);
                *norms.entry(group).or_default() +=
                    f64::from(g.sqr()?.sum_all()?.to_scalar::<f32>()?);
            }
        }
        let mut other: Vec<TrainExample> = chunk.to_vec();
        let images: Vec<_> = chunk.iter().map(|e| e.image.clone()).collect();
        for (i, e) in other.iter_mut().enumerate() {
            e.image = images[(i + 1) % images.len()].clone();
        }
        swapped += f64::from(model.loss(&other)?.to_scalar::<f32>()?);
    }
    let chunks = examples.len().div_ceil(batch) as f64;
    let images: Vec<_> = examples.iter().take(16).map(|e| e.image.clone()).collect();
    let images = candle_core::Tensor::stack(&images, 0)?;
    let features = model.image_features(&images)?;
    let across_images = features.var_keepdim(0)?.mean_all()?.to_scalar::<f32>()?;
    let flat = features.flatten_all()?;
    let overall = flat.var_keepdim(0)?.squeeze(0)?.to_scalar::<f32>()?;
    let pix = images.var_keepdim(0)?.mean_all()?.to_scalar::<f32>()?;
    println!(
        "projected features: variance across images {across_images:.3e}, overall {overall:.3e}; pixel variance across images {pix:.3e}"
    );
    // The same for the encoder's own output, before the projector.
    let store = llarva_model::ParamStore::from_tensors(model.base_tensors()?, false);
    let config = model.config();
    let vit = llarva_model::layers::VisionTransformer::new(
        &config.vision_config,
        config.vision_layers_used(),
        store.var_builder(&Device::Cpu).pp("vision_tower"),
        &llarva_model::TrainingMode::new(0),
    )?;
    let raw = vit.forward(&images)?;
    let raw_across = raw.var_keepdim(0)?.mean_all()?.to_scalar::<f32>()?;
    let raw_overall = raw
        .flatten_all()?
        .var_keepdim(0)?
        .squeeze(0)?
        .to_scalar::<f32>()?;
    println!(
        "encoder features: variance across images {raw_across:.3e}, overall {raw_overall:.3e}"
    );
    println!(
        "{} examples: loss with own images {:.4}, with swapped images {:.4}",
        examples.len(),
        own / chunks,
        swapped / chunks
    );
    for (group, sq) in &norms {
        println!("{group:40} grad norm {:.3e}", (sq / chunks).sqrt());
    }
    let missing: Vec<_> = vars
        .iter()
        .filter(|(name, _)| !norms.contains_key(&group_of(name)))
        .map(|(name, _)| name.clone())
        .collect();
    println!("groups without gradient: {missing:?}");
    Ok(())
}

fn group_of(name: &str) -> String {
    let parts: Vec<&str> = name.split('.').collect();
    let keep = if name.contains("layers.") { 5 } else { 3 };
    parts[..parts.len().min(keep)].join(".")
}
