//! Inference figures: the latency of the full predict path, the vision tower, prefill and
//! decode rates, and one forward against candle's stock llama with the same weights.
use std::collections::HashMap;
use std::time::Instant;

use candle_core::{DType, Device, IndexOp, Tensor};
use candle_nn::VarBuilder;
use candle_transformers::models::llama as stock;
use llarva_prompt::{AnswerOrder, AnswerShape, ImageSize, Response};

use super::{
    instruction, median, model, percentile, response, time_ms, warm_time_ms, BenchConfig,
    DecoderFigure, PredictFigure,
};
use crate::error::Result;
use crate::llama::{KvCache, Llama};
use crate::model::Llarva;
use llarva_kernels::layer::DecodeThreads;
use llarva_nn::ParamStore;
use llarva_nn::TrainingMode;

/// Latency of the full predict path (preprocess, prompt, vision, prefill, constrained decode,
/// parse) for an answer of `steps` actions, with or without trace, in `order`. With random
/// weights the answer is forced to a realistic one (scored along the generation path), so its
/// length is that of a trained model's answer.
///
/// # Errors
/// Tensor errors.
pub fn predict(
    config: &BenchConfig,
    case: &str,
    steps: usize,
    trace: bool,
    order: AnswerOrder,
) -> Result<PredictFigure> {
    let mut model = model(config.seed, false, order)?;
    model.set_decode_threads(DecodeThreads::for_machine());
    let instruction = instruction(steps, trace);
    let image = image::RgbImage::from_pixel(128, 128, image::Rgb([120, 90, 60]));
    let size = ImageSize {
        width: 128,
        height: 128,
    };
    let mut shape = AnswerShape::new(steps, 8).with_format(model.config().answer_format);
    if trace {
        shape = shape.with_trace(16, size);
    }
    let answer = response(steps, trace).to_text(&model.config().answer_format);
    let answer_tokens = model.tokenizer().encode(&answer)?.len();
    let prompt_positions =
        model.prompt_ids(&instruction)?.len() - 1 + model.config().image_tokens();
    let calls = config.iterations(30);
    let mut every_token = model.clone();
    every_token.set_jump_forward(false);
    let call = |model: &Llarva| -> Result<usize> {
        let pixels = model.preprocess(&image)?;
        let prompt = model.prompt_ids(&instruction)?;
        let (_, generation) = model.score(&pixels, &prompt, shape, &answer)?;
        Response::parse(&answer)?;
        Ok(generation.forwards)
    };
    let forwards = call(&model)?;
    call(&every_token)?;
    // In turn, so that both see the same machine.
    let (mut times, mut reference) = (Vec::with_capacity(calls), Vec::with_capacity(calls));
    for _ in 0..calls {
        for (model, out) in [(&model, &mut times), (&every_token, &mut reference)] {
            let start = Instant::now();
            call(model)?;
            out.push(start.elapsed().as_secs_f64() * 1e3);
        }
    }
    let p95 = percentile(&mut times, 0.95);
    let p50 = median(&mut times);
    // The mask alone: replay the answer's tokens through the allowed sets.
    let ids = model.tokenizer().encode(&answer)?;
    let mask_start = Instant::now();
    let mut listed = 0usize;
    for _ in 0..calls {
        let mut prefix = llarva_prompt::ResponsePrefix::new(shape)?;
        for id in &ids {
            let allowed = model.allowed_tokens(&prefix);
            listed += 1;
            match allowed.iter().find(|(t, _)| t == id) {
                Some((_, next)) => prefix = *next,
                None => break,
            }
        }
    }
    let mask_us_per_token = mask_start.elapsed().as_secs_f64() * 1e6 / listed.max(1) as f64;
    Ok(PredictFigure {
        case: case.to_string(),
        prompt_positions,
        answer_tokens,
        actions: steps,
        calls,
        p50_ms: p50,
        p95_ms: p95,
        forwards,
        p50_ms_every_token: median(&mut reference),
        per_control_step_ms: p50 / steps as f64,
        mask_us_per_token,
    })
}

/// candle's stock `candle_transformers::models::llama` with the dimensions of `cfg` and the
/// decoder weights of `store` (llava-hf names), the peer the decoder is measured against.
///
/// # Errors
/// When a weight is missing or has the wrong shape.
pub fn stock_llama(
    cfg: &crate::TextConfig,
    store: &ParamStore,
) -> Result<(stock::Llama, stock::Config)> {
    let tensors: HashMap<String, Tensor> = store.tensors()?.into_iter().collect();
    let scfg = stock::LlamaConfig {
        hidden_size: cfg.hidden_size,
        intermediate_size: cfg.intermediate_size,
        vocab_size: cfg.vocab_size,
        num_hidden_layers: cfg.num_hidden_layers,
        num_attention_heads: cfg.num_attention_heads,
        num_key_value_heads: cfg.num_key_value_heads,
        rms_norm_eps: cfg.rms_norm_eps,
        rope_theta: cfg.rope_base() as f32,
        bos_token_id: None,
        eos_token_id: None,
        rope_scaling: None,
        max_position_embeddings: cfg.max_position_embeddings,
        tie_word_embeddings: Some(false),
    }
    .into_config(false);
    let llama = stock::Llama::load(
        VarBuilder::from_tensors(tensors, DType::F32, &Device::Cpu),
        &scfg,
    )?;
    Ok((llama, scfg))
}

/// Prefill and decode rates on the predict prompt, and one forward over 256 positions against
/// candle's stock llama with the same weights.
///
/// # Errors
/// Tensor errors.
pub fn decoder(config: &BenchConfig) -> Result<DecoderFigure> {
    let dev = Device::Cpu;
    let mut model = model(config.seed, false, AnswerOrder::TraceFirst)?;
    model.set_decode_threads(DecodeThreads::for_machine());
    let image = image::RgbImage::from_pixel(128, 128, image::Rgb([120, 90, 60]));
    let pixels = model.preprocess(&image)?;
    let prompt = model.prompt_ids(&instruction(1, true))?;
    let features = model.image_features(&pixels.unsqueeze(0)?)?;
    let x = model
        .embed_sequence(&prompt, &features.get(0)?)?
        .unsqueeze(0)?;
    let positions = x.dim(1)?;
    let llm = model.language_model();
    let n = config.iterations(20);
    let mut vision = warm_time_ms(n, || {
        let pixels = model.preprocess(&image)?;
        model.image_features_inference(&pixels.unsqueeze(0)?)?;
        Ok(())
    })?;
    let vision_ms = median(&mut vision);
    let mut prefill = warm_time_ms(n, || {
        let mut cache = KvCache::new();
        llm.forward_embeds_fused(&x, Some(&mut cache))?;
        Ok(())
    })?;
    let prefill_ms = median(&mut prefill);
    // Decoding: a fresh prefill, then 32 tokens one at a time, each timed.
    let token = llm.embed(&Tensor::new(&[[40u32]], &dev)?)?;
    let mut decode = Vec::new();
    for _ in 0..config.iterations(5) {
        let mut cache = KvCache::new();
        llm.forward_embeds_fused(&x, Some(&mut cache))?;
        decode.extend(time_ms(32, || {
            let h = llm.forward_embeds_fused(&token, Some(&mut cache))?;
            llm.logits(&h.i((0, 0))?)?;
            Ok(())
        })?);
    }
    let decode_ms = median(&mut decode);

    let cfg = model.config().text_config.clone();
    let store = ParamStore::random(config.seed ^ 1, false);
    let ours = Llama::new(&cfg, store.var_builder(&dev), None, TrainingMode::default())?;
    let (theirs, scfg) = stock_llama(&cfg, &store)?;
    let stock_positions = 256.min(cfg.max_position_embeddings);
    let ids: Vec<u32> = (0..stock_positions as u32)
        .map(|i| (i * 7) % cfg.vocab_size as u32)
        .collect();
    let ids = Tensor::new(ids.as_slice(), &dev)?.unsqueeze(0)?;
    let last = stock_positions - 1;
    // Interleave the two so that machine noise falls on both alike.
    let (mut mine, mut stock_times) = (Vec::new(), Vec::new());
    let mut cache = stock::Cache::new(false, DType::F32, &scfg, &dev)?;
    theirs.forward(&ids, 0, &mut cache)?;
    for _ in 0..config.iterations(20) {
        mine.extend(time_ms(1, || {
            let h = ours.forward_embeds_fused(&ours.embed(&ids)?, None)?;
            ours.logits(&h.i((.., last..last + 1, ..))?)?;
            Ok(())
        })?);
        stock_times.extend(time_ms(1, || {
            theirs.forward(&ids, 0, &mut cache)?;
            Ok(())
        })?);
    }
    let ours_forward_ms = median(&mut mine);
    let stock_forward_ms = median(&mut stock_times);
    Ok(DecoderFigure {
        vision_ms,
        prefill_positions: positions,
        prefill_ms,
        prefill_tokens_per_s: positions as f64 / (prefill_ms * 1e-3),
        decode_ms,
        decode_tokens_per_s: 1e3 / decode_ms,
        stock_positions,
        ours_forward_ms,
        stock_forward_ms,
        speedup_vs_stock: stock_forward_ms / ours_forward_ms,
    })
}
