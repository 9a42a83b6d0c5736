//! Each fused kernel against its plain-op reference (values and gradients, within 1e-5
//! relative) and against central finite differences, for odd sizes, causal masks with an
//! offset, full attention, right padding and inputs large enough to be split over threads;
//! then the whole model, fused against reference.
#![allow(clippy::unwrap_used)]
mod common;

use candle_core::{Device, Tensor, Var};
use llarva_kernels::fused;
use llarva_model::Kernels;

fn randn(shape: &[usize], seed: u64) -> Tensor {
    // Deterministic values without a global RNG: a SplitMix64 stream mapped to [-1, 1).
    let mut rng = llarva_model::SplitMix64::new(seed);
    let n: usize = shape.iter().product();
    let v: Vec<f32> = (0..n)
        .map(|_| (rng.next_f64() * 2.0 - 1.0) as f32)
        .collect();
    Tensor::from_vec(v, shape, &Device::Cpu).unwrap()
}

/// max |a - b| / max |b|.
fn rel(a: &Tensor, b: &Tensor) -> f32 {
    let diff = common::max_diff(a, b);
    let scale: f32 = b.abs().unwrap().max_all().unwrap().to_scalar().unwrap();
    diff / scale.max(1e-20)
}

/// A scalar loss `sum(f(inputs) * w)` with fixed random `w`.
fn weighted(y: &Tensor, seed: u64) -> Tensor {
    (y * randn(y.dims(), seed)).unwrap().sum_all().unwrap()
}

type Op = dyn Fn(&[Tensor]) -> Tensor;

/// Checks values and gradients of `fused_op` against `reference_op`, and the fused gradients
/// against central differences at a few coordinates of every input.
fn check(name: &str, inputs: &[Tensor], grad_inputs: usize, fused_op: &Op, reference_op: &Op) {
    let vars: Vec<Var> = inputs
        .iter()
        .map(|t| Var::from_tensor(t).unwrap())
        .collect();
    let tensors: Vec<Tensor> = vars.iter().map(|v| v.as_tensor().clone()).collect();
    let yf = fused_op(&tensors);
    let yr = reference_op(&tensors);
    assert_eq!(yf.dims(), yr.dims(), "{name}");
    let r = rel(&yf, &yr);
    assert!(r < 1e-5, "{name}: values differ by {r:e} relative");
    let gf = weighted(&yf, 99).backward().unwrap();
    let gr = weighted(&yr, 99).backward().unwrap();
    for (i, v) in vars.iter().enumerate().take(grad_inputs) {
        let a = gf.get(v.as_tensor()).unwrap();
        let b = gr.get(v.as_tensor()).unwrap();
        let r = rel(a, b);
        assert!(
            r < 1e-5,
            "{name}: gradient of input {i} differs by {r:e} relative"
        );
        // Central differences of the fused op at a few coordinates.
        let base: Vec<f32> = inputs[i].flatten_all().unwrap().to_vec1().unwrap();
        let analytic: Vec<f32> = a.flatten_all().unwrap().to_vec1().unwrap();
        let scale = analytic.iter().fold(0f32, |m, g| m.max(g.abs())).max(1e-3);
        let h = 1e-2f32;
        for j in (0..base.len()).step_by((base.len() / 5).max(1)) {
            let eval = |delta: f32| -> f64 {
                let mut x = base.clone();
                x[j] += delta;
                let mut args = inputs.to_vec();
                args[i] = Tensor::from_vec(x, inputs[i].dims(), &Device::Cpu).unwrap();
                f64::from(weighted(&fused_op(&args), 99).to_scalar::<f32>().unwrap())
            };
            let numeric = ((eval(h) - eval(-h)) / (2.0 * f64::from(h))) as f32;
            assert!(
                (numeric - analytic[j]).abs() <= 2e-2 * scale,
                "{name}: input {i} coordinate {j}: numeric {numeric} vs analytic {}",
                analytic[j]
            );
        }
    }
}

#[test]
fn rms_norm_matches_reference_and_finite_differences() {
    for (rows, n) in [(7usize, 5usize), (3, 64), (2, 3)] {
        let x = (randn(&[rows, n], 1) * 3.0).unwrap();
        let w = (randn(&[n], 2) + 1.5).unwrap();
        check(
            &format!("rms_norm {rows}x{n}"),
            &[x, w],
            2,
            &|a| fused::rms_norm(&a[0], &a[1], 1e-5).unwrap(),
            &|a| candle_nn::ops::rms_norm_slow(&a[0], &a[1], 1e-5).unwrap(),
        );
    }
    // Rank 3, as the decoder calls it.
    let x = randn(&[2, 3, 6], 3);
    let w = randn(&[6], 4);
    check(
        "rms_norm 2x3x6",
        &[x, w],
        2,
        &|a| fused::rms_norm(&a[0], &a[1], 1e-5).unwrap(),
        &|a| candle_nn::ops::rms_norm_slow(&a[0], &a[1], 1e-5).unwrap(),
    );
}

#[test]
fn activations_match_reference_and_finite_differences() {
    use llarva_model::Activation;
    // Odd sizes, and one above the size from which the kernels split the work over threads.
    for shape in [vec![7usize, 5], vec![2, 3, 6], vec![3, 20_001]] {
        for act in [Activation::Silu, Activation::QuickGelu, Activation::Gelu] {
            let x = (randn(&shape, 11) * 4.0).unwrap();
            check(
                &format!("{act:?} {shape:?}"),
                &[x],
                1,
                &move |a| fused::activation(&a[0], act).unwrap(),
                &move |a| act.forward_reference(&a[0]).unwrap(),
            );
        }
    }
}

#[test]
fn swiglu_matches_reference_and_finite_differences() {
    for shape in [vec![7usize, 5], vec![2, 3, 6], vec![3, 20_001]] {
        let gate = (randn(&shape, 12) * 4.0).unwrap();
        let up = (randn(&shape, 13) * 2.0).unwrap();
        check(
            &format!("swiglu {shape:?}"),
            &[gate, up],
            2,
            &|a| fused::swiglu(&a[0], &a[1]).unwrap(),
            &|a| (a[0].silu().unwrap() * &a[1]).unwrap(),
        );
    }
    let err = fused::swiglu(&randn(&[2, 3], 1), &randn(&[3, 2], 2)).unwrap_err();
    assert!(err.to_string().contains("differ"), "{err}");
}

#[test]
fn rope_matches_reference_and_finite_differences() {
    for (b, h, t, d) in [
        (2usize, 3usize, 7usize, 6usize),
        (1, 1, 1, 2),
        (1, 2, 5, 10),
    ] {
        let x = randn(&[b, h, t, d], 5);
        let angles = randn(&[t, d / 2], 6);
        let (cos, sin) = (angles.cos().unwrap(), angles.sin().unwrap());
        check(
            &format!("rope {b}x{h}x{t}x{d}"),
            &[x, cos, sin],
            1,
            &|a| fused::rope(&a[0], &a[1], &a[2]).unwrap(),
            &|a| candle_nn::rotary_emb::rope_slow(&a[0], &a[1], &a[2]).unwrap(),
        );
    }
}

#[test]
fn attention_matches_reference_and_finite_differences() {
    // (batch, heads, kv_heads, t, kv, head_dim, causal)
    for (b, h, kvh, t, kv, d, causal) in [
        (2usize, 4usize, 2usize, 7usize, 11usize, 5usize, true), // causal with an offset
        (1, 3, 3, 7, 7, 5, true),                                // square causal
        (2, 2, 1, 7, 11, 5, false),                              // full attention
        (1, 6, 2, 1, 9, 4, true),                                // one query (decoding)
        (1, 2, 1, 40, 50, 20, true),                             // large enough for the matmul path
        (2, 2, 2, 33, 33, 16, false),                            // the matmul path, full attention
    ] {
        let q = (randn(&[b, h, t, d], 7) * 2.0).unwrap();
        let k = (randn(&[b, kvh, kv, d], 8) * 2.0).unwrap();
        let v = randn(&[b, kvh, kv, d], 9);
        let scale = 1.0 / (d as f64).sqrt();
        check(
            &format!("attention b{b} h{h}/{kvh} t{t} kv{kv} d{d} causal {causal}"),
            &[q, k, v],
            3,
            &move |a| fused::attention(&a[0], &a[1], &a[2], scale, causal).unwrap(),
            &move |a| fused::attention_reference(&a[0], &a[1], &a[2], scale, causal).unwrap(),
        );
    }
}

/// Keys and values read through views of longer buffers (as the KV cache hands them over)
/// give what contiguous copies give, on the loop and on the matmul path.
#[test]
fn attention_reads_cache_views() {
    for (t, kv, d) in [(1usize, 11usize, 5usize), (40, 50, 20)] {
        let q = randn(&[1, 4, t, d], 13);
        let kbuf = randn(&[1, 2, kv + 9, d], 14);
        let vbuf = randn(&[1, 2, kv + 9, d], 15);
        let (k, v) = (
            kbuf.narrow(2, 0, kv).unwrap(),
            vbuf.narrow(2, 0, kv).unwrap(),
        );
        assert!(!k.is_contiguous());
        let viewed = fused::attention(&q, &k, &v, 0.3, true).unwrap();
        let copied = fused::attention(
            &q,
            &k.contiguous().unwrap(),
            &v.contiguous().unwrap(),
            0.3,
            true,
        )
        .unwrap();
        assert!(rel(&viewed, &copied) < 1e-6, "t={t}");
    }
}

/// Right padding after the real positions changes nothing before it under a causal mask, and
/// the padded rows get no gradient from a loss on the real ones.
#[test]
fn causal_attention_ignores_right_padding() {
    let (t, pad, d) = (6usize, 3usize, 5usize);
    let q = randn(&[1, 2, t + pad, d], 10);
    let k = randn(&[1, 1, t + pad, d], 11);
    let v = Var::from_tensor(&randn(&[1, 1, t + pad, d], 12)).unwrap();
    let full = fused::attention(&q, &k, v.as_tensor(), 0.4, true).unwrap();
    let short = fused::attention(
        &q.narrow(2, 0, t).unwrap(),
        &k.narrow(2, 0, t).unwrap(),
        &v.as_tensor().narrow(2, 0, t).unwrap(),
        0.4,
        true,
    )
    .unwrap();
    assert!(rel(&full.narrow(2, 0, t).unwrap(), &short) < 1e-6);
    let grads = weighted(&full.narrow(2, 0, t).unwrap(), 3)
        .backward()
        .unwrap();
    let dv = grads.get(v.as_tensor()).unwrap();
    let padded: f32 = dv
        .narrow(2, t, pad)
        .unwrap()
        .abs()
        .unwrap()
        .sum_all()
        .unwrap()
        .to_scalar()
        .unwrap();
    assert_eq!(padded, 0.0);
}

/// The whole model's loss and every gradient, the whole-layer op and the per-op fused
/// kernels each against the reference, on a padded batch.
#[test]
fn model_loss_and_gradients_fused_match_reference() {
    let model = common::micro_model(4, true);
    assert_eq!(model.kernels(), Kernels::Layer);
    let mut reference = model.clone();
    reference.set_kernels(Kernels::Reference);
    let mut examples = common::synthetic_examples(&model, 3);
    // Unequal lengths, so the batch is padded.
    let keep = examples[1].answer.len() - 2;
    examples[1].answer.truncate(keep);
    let lr = reference.loss(&examples).unwrap();
    let gr = lr.backward().unwrap();
    let vars = model.named_trainable_vars();
    let max_abs = |t: &Tensor| -> f32 { t.abs().unwrap().max_all().unwrap().to_scalar().unwrap() };
    // Some gradients are zero in exact arithmetic (a key bias shifts every score of a row
    // alike), so the scale is at least a small fraction of the largest gradient anywhere.
    let global = vars
        .iter()
        .map(|(_, v)| max_abs(gr.get(v.as_tensor()).unwrap()))
        .fold(0f32, f32::max);
    for kernels in [Kernels::Layer, Kernels::Fused] {
        let mut fused_model = model.clone();
        fused_model.set_kernels(kernels);
        let lf = fused_model.loss(&examples).unwrap();
        assert!(rel(&lf, &lr) < 1e-5, "{kernels:?}: loss {lf} vs {lr}");
        let gf = lf.backward().unwrap();
        for (name, var) in &vars {
            let a = gf.get(var.as_tensor()).unwrap();
            let b = gr.get(var.as_tensor()).unwrap();
            let diff = max_abs(&(a - b).unwrap());
            let r = diff / max_abs(b).max(1e-3 * global);
            assert!(
                r < 1e-4,
                "{kernels:?} {name}: gradients differ by {r:e} relative"
            );
        }
    }
}

/// Training a LoRA adapter: the whole-layer op over the folded weights (`W + s B A`) gives the
/// loss and the adapter's gradients of the per-op reference, `B` made non-zero so that `A`'s
/// gradients are too.
#[test]
fn adapter_loss_and_gradients_through_the_folded_layer_op_match_reference() {
    let base = common::micro_model(5, true);
    let model = base
        .with_new_adapter(llarva_model::LoraConfig::new(4, 8.0), 3)
        .unwrap();
    assert_eq!(model.kernels(), Kernels::Layer);
    let vars = model.named_trainable_vars();
    let mut seed = 100;
    for (name, var) in &vars {
        if name.contains("lora_B") {
            seed += 1;
            let values = (randn(var.as_tensor().dims(), seed) * 0.05).unwrap();
            var.set(&values).unwrap();
        }
    }
    let mut reference = model.clone();
    reference.set_kernels(Kernels::Reference);
    let examples = common::synthetic_examples(&model, 3);
    let lr = reference.loss(&examples).unwrap();
    let lf = model.loss(&examples).unwrap();
    assert!(rel(&lf, &lr) < 1e-5, "loss {lf} vs {lr}");
    let (gr, gf) = (lr.backward().unwrap(), lf.backward().unwrap());
    let max_abs = |t: &Tensor| -> f32 { t.abs().unwrap().max_all().unwrap().to_scalar().unwrap() };
    let mut adapters = 0;
    for (name, var) in &vars {
        let (a, b) = (
            gf.get(var.as_tensor()).unwrap(),
            gr.get(var.as_tensor()).unwrap(),
        );
        assert!(max_abs(b) > 0.0, "{name}: no gradient");
        let r = max_abs(&(a - b).unwrap()) / max_abs(b);
        assert!(r < 1e-4, "{name}: gradients differ by {r:e} relative");
        adapters += usize::from(name.contains("lora_A"));
    }
    assert_eq!(
        adapters,
        2 * 7,
        "an A for every decoder Linear of both layers"
    );
}

/// A Llama of odd sizes (width 24, three query heads of 8 over one key head, MLP 40, and
/// 7 positions, then 150: three causal query blocks of the op, the last one partial), the
/// whole-layer op against the plain-op reference: hidden states, the input's
/// gradient and every weight's, then central differences of the op's loss in the input and
/// in a few weights.
#[test]
fn decoder_layer_op_matches_reference_and_finite_differences() {
    use llarva_model::TextConfig;
    let cfg = TextConfig {
        vocab_size: 30,
        hidden_size: 24,
        intermediate_size: 40,
        num_hidden_layers: 2,
        num_attention_heads: 3,
        num_key_value_heads: Some(1),
        max_position_embeddings: 160,
        ..TextConfig::default()
    };
    // The op reuses its large buffers from one pass to the next on a thread, unzeroed: the
    // third pass gets the first one's, and must not read what they held.
    for (positions, seed) in [(150, 31), (7, 32), (150, 33)] {
        check_layer_op(&cfg, positions, seed);
    }
}

fn check_layer_op(cfg: &llarva_model::TextConfig, positions: usize, seed: u64) {
    use llarva_model::layers::Llama;
    use llarva_model::{ParamStore, TrainingMode};
    let store = ParamStore::random(7, true);
    let llama = Llama::new(
        cfg,
        store.var_builder(&Device::Cpu),
        None,
        TrainingMode::default(),
    )
    .unwrap();
    assert_eq!(llama.kernels(), Kernels::Layer);
    let mut reference = llama.clone();
    reference.set_kernels(Kernels::Reference);
    let x0 = randn(&[2, positions, 24], seed);
    let x = Var::from_tensor(&x0).unwrap();
    let yl = llama.forward_embeds(x.as_tensor(), None).unwrap();
    let yr = reference.forward_embeds(x.as_tensor(), None).unwrap();
    let r = rel(&yl, &yr);
    assert!(r < 1e-5, "hidden states differ by {r:e} relative");
    let gl = weighted(&yl, 5).backward().unwrap();
    let gr = weighted(&yr, 5).backward().unwrap();
    let mut checked = vec![("input".to_string(), x.clone())];
    for (name, var) in store.named_vars() {
        if name.contains("layers.") {
            checked.push((name, var));
        }
    }
    assert_eq!(checked.len(), 1 + 2 * 9, "input and nine weights per layer");
    for (name, var) in &checked {
        let a = gl.get(var.as_tensor()).unwrap();
        let b = gr.get(var.as_tensor()).unwrap();
        let r = rel(a, b);
        assert!(r < 1e-5, "{name}: gradients differ by {r:e} relative");
    }
    // Central differences through the op, in the input and in three weights of layer 1, on
    // the short sequence (over 150 positions the f32 loss is too coarse for them; the
    // reference above covers the long one).
    if positions > 16 {
        return;
    }
    let loss = |llama: &Llama, x: &Tensor| -> f64 {
        f64::from(
            weighted(&llama.forward_embeds(x, None).unwrap(), 5)
                .to_scalar::<f32>()
                .unwrap(),
        )
    };
    let h = 1e-2f32;
    for (name, var) in &checked {
        if !(name == "input"
            || name.ends_with("layers.1.self_attn.k_proj.weight")
            || name.ends_with("layers.1.mlp.up_proj.weight")
            || name.ends_with("layers.1.input_layernorm.weight"))
        {
            continue;
        }
        let analytic: Vec<f32> = gl
            .get(var.as_tensor())
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        let base = var.as_tensor().copy().unwrap();
        let values: Vec<f32> = base.flatten_all().unwrap().to_vec1().unwrap();
        let scale = analytic.iter().fold(0f32, |m, g| m.max(g.abs())).max(1e-3);
        for j in (0..values.len()).step_by((values.len() / 6).max(1)) {
            let eval = |delta: f32| -> f64 {
                let mut v = values.clone();
                v[j] += delta;
                var.set(&Tensor::from_vec(v, base.dims(), &Device::Cpu).unwrap())
                    .unwrap();
                loss(&llama, x.as_tensor())
            };
            let numeric = ((eval(h) - eval(-h)) / (2.0 * f64::from(h))) as f32;
            var.set(&base).unwrap();
            assert!(
                (numeric - analytic[j]).abs() <= 2e-2 * scale,
                "{name} coordinate {j}: numeric {numeric} vs analytic {}",
                analytic[j]
            );
        }
    }
}

/// The in-place AdamW step against the same update from separate tensor ops, over two steps
/// with weight decay and a clipping factor.
#[test]
fn adamw_step_matches_plain_ops() {
    let shape = [7usize, 5];
    let p = randn(&shape, 20);
    let (m, v) = (p.zeros_like().unwrap(), p.zeros_like().unwrap());
    let mut reference = (p.copy().unwrap(), m.copy().unwrap(), v.copy().unwrap());
    let (b1, b2, eps, wd, lr, scale) = (0.9f64, 0.99f64, 1e-8f64, 0.01f64, 0.05f64, 0.7f64);
    for t in 1..=2usize {
        let g = randn(&shape, 20 + t as u64);
        let hyper = fused::AdamWStep {
            lr,
            beta1: b1,
            beta2: b2,
            eps,
            weight_decay: wd,
            t,
            grad_scale: scale,
        };
        fused::adamw_step(&p, &m, &v, &g, &hyper).unwrap();
        let (rp, rm, rv) = &reference;
        let g = (g * scale).unwrap();
        let nm = ((rm * b1).unwrap() + (&g * (1.0 - b1)).unwrap()).unwrap();
        let nv = ((rv * b2).unwrap() + (g.sqr().unwrap() * (1.0 - b2)).unwrap()).unwrap();
        let bias1 = 1.0 - b1.powi(t as i32);
        let bias2 = 1.0 - b2.powi(t as i32);
        let update = ((&nm / bias1).unwrap()
            / ((&nv / bias2).unwrap().sqrt().unwrap() + eps).unwrap())
        .unwrap();
        let np = ((rp * (1.0 - lr * wd)).unwrap() - (update * lr).unwrap()).unwrap();
        reference = (np, nm, nv);
    }
    assert!(rel(&p, &reference.0) < 1e-6);
    assert!(rel(&m, &reference.1) < 1e-6);
    assert!(rel(&v, &reference.2) < 1e-6);
}

/// The preallocated KV cache: decoding past its first capacity (it doubles) matches the
/// uncached forward, and a clone continues independently of the original.
#[test]
fn kv_cache_grows_in_place_and_clones_are_independent() {
    use llarva_model::layers::KvCache;
    let (llama, all, full) = cached_decoding_case(16, 4, 7, 90);
    let mut cache = KvCache::new();
    let prefill = all.narrow(1, 0, 10).unwrap();
    llama
        .forward_embeds_fused(&llama.embed(&prefill).unwrap(), Some(&mut cache))
        .unwrap();
    assert_eq!(cache.capacity(), 64);
    let mut snapshot = None;
    for pos in 10..90 {
        let x = llama.embed(&all.narrow(1, pos, 1).unwrap()).unwrap();
        let h = llama.forward_embeds_fused(&x, Some(&mut cache)).unwrap();
        let want = full.narrow(1, pos, 1).unwrap();
        assert!(rel(&h, &want) < 1e-4, "position {pos}: {}", rel(&h, &want));
        if pos == 40 {
            snapshot = Some(cache.clone());
        }
    }
    assert_eq!(cache.len(), 90);
    assert_eq!(cache.capacity(), 128);
    // The clone taken at 41 positions continues from there, untouched by the original.
    let mut snapshot = snapshot.unwrap();
    assert_eq!(snapshot.len(), 41);
    let x = llama.embed(&all.narrow(1, 41, 1).unwrap()).unwrap();
    let h = llama.forward_embeds_fused(&x, Some(&mut snapshot)).unwrap();
    assert!(rel(&h, &full.narrow(1, 41, 1).unwrap()) < 1e-4);
}

/// Decoding steps of several tokens at once (the whole-layer op up to its limit, the per-op
/// path past it) match the uncached forward, each new token seeing the ones before it.
#[test]
fn multi_token_decoding_steps_match_the_uncached_forward() {
    use llarva_model::layers::KvCache;
    let (llama, all, full) = cached_decoding_case(24, 6, 11, 80);
    let mut cache = KvCache::new();
    llama
        .forward_embeds_fused(
            &llama.embed(&all.narrow(1, 0, 5).unwrap()).unwrap(),
            Some(&mut cache),
        )
        .unwrap();
    let mut pos = 5;
    // Chunks of 1 to 9 tokens; 9 is past the decoding step's limit of 8.
    for chunk in [1, 2, 3, 8, 9, 5, 1, 2, 7, 4, 6] {
        let x = llama.embed(&all.narrow(1, pos, chunk).unwrap()).unwrap();
        let h = llama.forward_embeds_fused(&x, Some(&mut cache)).unwrap();
        let want = full.narrow(1, pos, chunk).unwrap();
        assert!(
            rel(&h, &want) < 1e-5,
            "{chunk} tokens from position {pos}: {}",
            rel(&h, &want)
        );
        pos += chunk;
    }
    assert_eq!(cache.len(), pos);
}

/// A prompt's prefill that returns its last position only (the last layer computes no more
/// than that and the keys and values) matches the uncached forward there, and decoding on from
/// its cache matches it at every later position.
#[test]
fn prefill_of_the_last_position_matches_the_uncached_forward() {
    use llarva_model::layers::KvCache;
    let (llama, all, full) = cached_decoding_case(24, 6, 12, 60);
    for prompt in [1, 2, 40] {
        let mut cache = KvCache::new();
        let x = llama.embed(&all.narrow(1, 0, prompt).unwrap()).unwrap();
        let last = llama.forward_embeds_last(&x, &mut cache).unwrap();
        assert_eq!(last.dims(), &[1, 1, 24]);
        assert_eq!(cache.len(), prompt);
        let want = full.narrow(1, prompt - 1, 1).unwrap();
        assert!(rel(&last, &want) < 1e-5, "{prompt}: {}", rel(&last, &want));
        for pos in prompt..prompt + 6 {
            let x = llama.embed(&all.narrow(1, pos, 1).unwrap()).unwrap();
            let h = llama.forward_embeds_last(&x, &mut cache).unwrap();
            let want = full.narrow(1, pos, 1).unwrap();
            assert!(
                rel(&h, &want) < 1e-5,
                "{prompt}, then {pos}: {}",
                rel(&h, &want)
            );
        }
    }
}

/// A random 2-layer Llama of width `width` (`heads` query heads over 2 key-value heads), a
/// sequence of `len` ids (`1 x len`), and its uncached forward, for the KV-cache tests.
fn cached_decoding_case(
    width: usize,
    heads: usize,
    seed: u64,
    len: u32,
) -> (llarva_model::layers::Llama, Tensor, Tensor) {
    use llarva_model::layers::Llama;
    use llarva_model::{ParamStore, TextConfig, TrainingMode};
    let cfg = TextConfig {
        vocab_size: 50,
        hidden_size: width,
        intermediate_size: width + 16,
        num_hidden_layers: 2,
        num_attention_heads: heads,
        num_key_value_heads: Some(2),
        max_position_embeddings: 256,
        ..TextConfig::default()
    };
    let store = ParamStore::random(seed, false);
    let llama = Llama::new(
        &cfg,
        store.var_builder(&Device::Cpu),
        None,
        TrainingMode::default(),
    )
    .unwrap();
    let ids: Vec<u32> = (0..len).map(|i| (i * 13 + 5) % 50).collect();
    let all = Tensor::new(ids.as_slice(), &Device::Cpu)
        .unwrap()
        .unsqueeze(0)
        .unwrap();
    let full = llama
        .forward_embeds_fused(&llama.embed(&all).unwrap(), None)
        .unwrap();
    (llama, all, full)
}
