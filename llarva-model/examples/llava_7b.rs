//! What the real LLARVA architecture costs on a CPU: a LLaVA-1.5-7B-shaped folder with random
//! weights, loaded and asked for one LLARVA answer with constrained decoding.
//!
//! ```sh
//! # Write the folder: llava-hf layout, f16 shards (13.5 GB of disk).
//! cargo run --release -p llarva-model --example llava_7b -- write /tmp/llava-7b
//! # Load it (matrices in f16: Precision::Auto) and predict once; prints load time, memory,
//! # time to the first token and decoding speed.
//! cargo run --release -p llarva-model --example llava_7b -- run /tmp/llava-7b
//! # The same folder through the command line.
//! cargo run --release -p llarva-cli -- predict --model /tmp/llava-7b --adapter none samples/open_drawer.png
//! ```
//!
//! The shapes are LLaVA-1.5-7B's: a Vicuna-7B (Llama-2) decoder of hidden size 4096, 32
//! layers and heads, MLP 11 008, vocabulary 32 064 (llava-hf's, padded), and CLIP ViT-L/14 at
//! 336 px (24 layers of width 1024: 576 patches, features from the second-last layer) behind
//! a two-layer GELU projector: 7.06 billion parameters. The weights are uniform with the
//! standard deviation 0.02 of Llama's initialisation, norms at one, biases at zero. The
//! tokenizer, prompt settings and normalisation are the shipped tiny model's (a 1 387-word
//! vocabulary: the prompt is shorter than Llama's tokenizer would make it, and the answer's
//! tokens are the same kind, one per number or word); `--layers N` writes fewer decoder
//! layers for a quick check.
#![allow(missing_docs)]

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

use candle_core::{DType, Device, Tensor};
use llarva_model::{read_rgb, AdapterChoice, GenerationConfig, ModelFolder};
use llarva_prompt::{ControlPhrase, ImageSize};

type Error = Box<dyn std::error::Error>;

/// Decoder and vision shapes.
struct Shape {
    hidden: usize,
    ffn: usize,
    layers: usize,
    vocab: usize,
    vision_hidden: usize,
    vision_ffn: usize,
    vision_layers: usize,
    image: usize,
    patch: usize,
}

const LLAVA_7B: Shape = Shape {
    hidden: 4096,
    ffn: 11008,
    layers: 32,
    vocab: 32064,
    vision_hidden: 1024,
    vision_ffn: 4096,
    vision_layers: 24,
    image: 336,
    patch: 14,
};

/// A fast deterministic generator (SplitMix64) for uniform weights.
struct Rng(u64);

impl Rng {
    fn next(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9e37_79b9_7f4a_7c15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        z ^ (z >> 31)
    }
}

/// A tensor to write: name, shape, and how it starts (`None`: random; `Some(v)`: constant v).
type Planned = (String, Vec<usize>, Option<f32>);

/// Every tensor of the folder.
fn tensors(s: &Shape) -> Vec<Planned> {
    let mut out = Vec::new();
    let mut add =
        |name: String, shape: Vec<usize>, init: Option<f32>| out.push((name, shape, init));
    let (d, vd) = (s.hidden, s.vision_hidden);
    let v = "vision_tower.vision_model";
    let patches = (s.image / s.patch).pow(2);
    add(format!("{v}.embeddings.class_embedding"), vec![vd], None);
    add(
        format!("{v}.embeddings.patch_embedding.weight"),
        vec![vd, 3, s.patch, s.patch],
        None,
    );
    add(
        format!("{v}.embeddings.position_embedding.weight"),
        vec![patches + 1, vd],
        None,
    );
    for norm in ["pre_layrnorm", "post_layernorm"] {
        add(format!("{v}.{norm}.weight"), vec![vd], Some(1.0));
        add(format!("{v}.{norm}.bias"), vec![vd], Some(0.0));
    }
    for i in 0..s.vision_layers {
        let l = format!("{v}.encoder.layers.{i}");
        for p in ["q_proj", "k_proj", "v_proj", "out_proj"] {
            add(format!("{l}.self_attn.{p}.weight"), vec![vd, vd], None);
            add(format!("{l}.self_attn.{p}.bias"), vec![vd], Some(0.0));
        }
        add(format!("{l}.mlp.fc1.weight"), vec![s.vision_ffn, vd], None);
        add(format!("{l}.mlp.fc1.bias"), vec![s.vision_ffn], Some(0.0));
        add(format!("{l}.mlp.fc2.weight"), vec![vd, s.vision_ffn], None);
        add(format!("{l}.mlp.fc2.bias"), vec![vd], Some(0.0));
        for norm in ["layer_norm1", "layer_norm2"] {
            add(format!("{l}.{norm}.weight"), vec![vd], Some(1.0));
            add(format!("{l}.{norm}.bias"), vec![vd], Some(0.0));
        }
    }
    add(
        "multi_modal_projector.linear_1.weight".into(),
        vec![d, vd],
        None,
    );
    add(
        "multi_modal_projector.linear_1.bias".into(),
        vec![d],
        Some(0.0),
    );
    add(
        "multi_modal_projector.linear_2.weight".into(),
        vec![d, d],
        None,
    );
    add(
        "multi_modal_projector.linear_2.bias".into(),
        vec![d],
        Some(0.0),
    );
    let m = "language_model.model";
    add(format!("{m}.embed_tokens.weight"), vec![s.vocab, d], None);
    for i in 0..s.layers {
        let l = format!("{m}.layers.{i}");
        for p in ["q_proj", "k_proj", "v_proj", "o_proj"] {
            add(format!("{l}.self_attn.{p}.weight"), vec![d, d], None);
        }
        add(format!("{l}.mlp.gate_proj.weight"), vec![s.ffn, d], None);
        add(format!("{l}.mlp.up_proj.weight"), vec![s.ffn, d], None);
        add(format!("{l}.mlp.down_proj.weight"), vec![d, s.ffn], None);
        add(format!("{l}.input_layernorm.weight"), vec![d], Some(1.0));
        add(
            format!("{l}.post_attention_layernorm.weight"),
            vec![d],
            Some(1.0),
        );
    }
    add(format!("{m}.norm.weight"), vec![d], Some(1.0));
    add(
        "language_model.lm_head.weight".into(),
        vec![s.vocab, d],
        None,
    );
    out
}

fn write(out: &Path, shape: &Shape) -> Result<(), Error> {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("../models/llarva-tiny");
    std::fs::create_dir_all(out)?;
    let tiny: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(root.join("config.json"))?)?;
    let config = serde_json::json!({
        "architectures": ["LlavaForConditionalGeneration"],
        "model_type": "llava",
        "torch_dtype": "float16",
        "image_token_index": tiny["image_token_index"],
        "projector_hidden_act": "gelu",
        "vision_feature_layer": -2,
        "vision_feature_select_strategy": "default",
        "text_config": {
            "model_type": "llama",
            "vocab_size": shape.vocab,
            "hidden_size": shape.hidden,
            "intermediate_size": shape.ffn,
            "num_hidden_layers": shape.layers,
            "num_attention_heads": 32,
            "num_key_value_heads": 32,
            "rms_norm_eps": 1e-5,
            "rope_theta": 10000.0,
            "max_position_embeddings": 4096,
            "tie_word_embeddings": false,
            "bos_token_id": 1,
            "eos_token_id": 2
        },
        "vision_config": {
            "model_type": "clip_vision_model",
            "hidden_size": shape.vision_hidden,
            "intermediate_size": shape.vision_ffn,
            "num_hidden_layers": shape.vision_layers,
            "num_attention_heads": 16,
            "image_size": shape.image,
            "patch_size": shape.patch,
            "hidden_act": "quick_gelu",
            "layer_norm_eps": 1e-5
        },
        "image_mean": [0.48145466, 0.4578275, 0.40821073],
        "image_std": [0.26862954, 0.26130258, 0.27577711],
        // The tiny tokenizer's prompt and answer settings.
        "prompt_template": tiny["prompt_template"],
        "answer_format": tiny["answer_format"],
        "default_action_dim": tiny["default_action_dim"],
    });
    std::fs::write(
        out.join("config.json"),
        serde_json::to_string_pretty(&config)?,
    )?;
    for file in ["tokenizer.json", "normalization.json", "llarva_prompt.json"] {
        std::fs::copy(root.join(file), out.join(file))?;
    }
    // Shards of at most 2 GB, as `save_pretrained(max_shard_size="2GB")` writes them.
    let all = tensors(shape);
    let mut shards: Vec<Vec<Planned>> = vec![Vec::new()];
    let mut bytes = 0;
    for t in all {
        let size = t.1.iter().product::<usize>() * 2;
        if bytes + size > 2_000_000_000 && !shards.last().is_some_and(Vec::is_empty) {
            shards.push(Vec::new());
            bytes = 0;
        }
        bytes += size;
        shards.last_mut().ok_or("no shard")?.push(t);
    }
    let n = shards.len();
    let mut rng = Rng(7);
    let mut weight_map = BTreeMap::new();
    let (mut params, mut total_bytes) = (0usize, 0usize);
    let start = Instant::now();
    for (k, shard) in shards.into_iter().enumerate() {
        let file = format!("model-{:05}-of-{n:05}.safetensors", k + 1);
        let mut data = Vec::with_capacity(shard.len());
        for (name, dims, init) in shard {
            let count: usize = dims.iter().product();
            // Uniform on ±0.02·√3: standard deviation 0.02.
            let values: Vec<f32> = match init {
                Some(v) => vec![v; count],
                None => (0..count)
                    .map(|_| ((rng.next() >> 40) as f32 / (1u64 << 24) as f32 - 0.5) * 0.0693)
                    .collect(),
            };
            let t = Tensor::from_vec(values, dims, &Device::Cpu)?.to_dtype(DType::F16)?;
            params += count;
            total_bytes += count * 2;
            weight_map.insert(name.clone(), file.clone());
            data.push((name, t));
        }
        let path = out.join(&file);
        let tmp = out.join(format!("{file}.tmp"));
        safetensors::serialize_to_file(data.iter().map(|(k, v)| (k.as_str(), v)), None, &tmp)?;
        std::fs::rename(&tmp, &path)?;
        eprintln!(
            "{} ({:.1} s)",
            path.display(),
            start.elapsed().as_secs_f64()
        );
    }
    let index = serde_json::json!({
        "metadata": { "total_size": total_bytes },
        "weight_map": weight_map,
    });
    std::fs::write(
        out.join("model.safetensors.index.json"),
        serde_json::to_string_pretty(&index)?,
    )?;
    println!(
        "wrote {} ({:.2} billion parameters, {:.1} GB in {n} f16 shards) in {:.0} s",
        out.display(),
        params as f64 / 1e9,
        total_bytes as f64 / 1e9,
        start.elapsed().as_secs_f64()
    );
    Ok(())
}

/// A figure of this process's memory from /proc/self/status, in GB (Linux only).
fn status_gb(key: &str) -> Option<f64> {
    let text = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = text.lines().find(|l| l.starts_with(key))?;
    let kb: f64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb * 1024.0 / 1e9)
}

fn run(dir: &Path) -> Result<(), Error> {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let start = Instant::now();
    let folder = ModelFolder::open(dir, AdapterChoice::None)?;
    let load_s = start.elapsed().as_secs_f64();
    let model = &folder.model;
    let rss_loaded = status_gb("VmRSS:");
    let image = read_rgb(&root.join("samples/open_drawer.png"))?;
    let history: Vec<Vec<f64>> = serde_json::from_str(&std::fs::read_to_string(
        root.join("samples/open_drawer_history.json"),
    )?)?;
    let keep = history.len().saturating_sub(folder.spec.history);
    let instruction = folder.spec.instruction(
        "Franka",
        ControlPhrase::JointVelocity,
        "open the bottom drawer",
        history[keep..].to_vec(),
    );
    let normalized = match model.stats() {
        Some(stats) => stats.normalize_instruction(&instruction)?,
        None => instruction.clone(),
    };
    let (width, height) = image.dimensions();
    let shape = model.answer_shape(&instruction, ImageSize { width, height })?;
    let pixels = model.preprocess(&image)?;
    let prompt = model.prompt_ids(&normalized)?;
    let generation = model.generate(&pixels, &prompt, shape, &GenerationConfig::default())?;
    let peak = status_gb("VmHWM:");
    let text_config = &model.config().text_config;
    let report = serde_json::json!({
        "folder": dir.display().to_string(),
        "decoder": format!("hidden {} x {} layers, vocabulary {}", text_config.hidden_size,
            text_config.num_hidden_layers, text_config.vocab_size),
        "weights_gb": model.weight_bytes() as f64 / 1e9,
        "load_s": load_s,
        "rss_after_load_gb": rss_loaded,
        "peak_rss_gb": peak,
        "prompt_positions": generation.prompt_positions,
        "answer_tokens": generation.tokens.len(),
        "decoder_passes": generation.forwards,
        "time_to_first_token_s": generation.prefill_s,
        "prefill_positions_per_s": generation.prompt_positions as f64 / generation.prefill_s,
        "decode_passes_per_s": generation.decode_per_s(),
        "generation_s": generation.total_s,
        "answer": generation.text,
        "threads": rayon_threads(),
    });
    println!("{}", serde_json::to_string_pretty(&report)?);
    Ok(())
}

fn rayon_threads() -> usize {
    std::thread::available_parallelism().map_or(1, usize::from)
}

fn main() -> Result<(), Error> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let usage = "usage: llava_7b write DIR [--layers N] | llava_7b run DIR";
    let dir = PathBuf::from(args.get(1).ok_or(usage)?);
    match args.first().map(String::as_str) {
        Some("write") => {
            let layers = match args.iter().position(|a| a == "--layers") {
                Some(i) => args.get(i + 1).ok_or(usage)?.parse()?,
                None => LLAVA_7B.layers,
            };
            write(&dir, &Shape { layers, ..LLAVA_7B })
        }
        Some("run") => run(&dir),
        _ => Err(usage.into()),
    }
}
