//! The Llama decoder (Touvron et al., 2023), written from differentiable ops so that it trains.
//!
//! RMSNorm, rotary position embeddings, grouped-query attention and a SwiGLU MLP, with the
//! Hugging Face weight names (`model.embed_tokens`, `model.layers.{i}.self_attn.q_proj`, ...,
//! `model.norm`, `lm_head`). Every Linear can carry a LoRA adapter. Unlike
//! `candle_transformers::models::llama`, whose fused RMSNorm, softmax and RoPE have no backward
//! pass, gradients flow through every op here.
use candle_core::{DType, Device, Result, Tensor};
use candle_nn::VarBuilder;

use crate::config::TextConfig;
use llarva_kernels::layer::{DecodeHelper, DecodeThreads};
use llarva_kernels::{KernelPath, Kernels};
use llarva_nn::RmsNorm;
use llarva_nn::{Linear, LoraConfig, TrainingMode};

mod cache;

pub use cache::KvCache;
use cache::{CacheSlot, LayerCache};

/// Where LoRA adapters come from: the config and a builder at the same path as the base.
#[derive(Clone)]
pub struct LoraSource<'a> {
    /// The adapter's hyper-parameters.
    pub config: &'a LoraConfig,
    /// A builder rooted where the base builder is rooted.
    pub vb: VarBuilder<'static>,
}

/// A Linear whose base weight is at `vb.pp(name)`, with an adapter when `lora` targets it.
pub(crate) fn linear(
    in_dim: usize,
    out_dim: usize,
    bias: bool,
    vb: &VarBuilder,
    lora: Option<&LoraSource>,
    name: &str,
    mode: &TrainingMode,
) -> Result<Linear> {
    let adapter = lora
        .map(|l| (l.config, l.vb.pp(name)))
        .filter(|(config, vb)| config.targets_path(&vb.prefix()));
    Linear::new(in_dim, out_dim, bias, vb.pp(name), adapter, mode.clone())
}

pub(crate) fn child<'a>(lora: Option<&LoraSource<'a>>, name: &str) -> Option<LoraSource<'a>> {
    lora.map(|l| LoraSource {
        config: l.config,
        vb: l.vb.pp(name),
    })
}

/// The cos/sin tables of rotary position embeddings.
#[derive(Debug, Clone)]
pub struct Rotary {
    cos: Tensor,
    sin: Tensor,
}

impl Rotary {
    /// Tables for `cfg.max_position_embeddings` positions.
    ///
    /// # Errors
    /// Only on backend failure.
    pub fn new(cfg: &TextConfig, device: &Device) -> Result<Rotary> {
        let dim = cfg.head_dim();
        let inv_freq: Vec<f32> = (0..dim)
            .step_by(2)
            .map(|i| 1.0 / cfg.rope_base().powf(i as f64 / dim as f64) as f32)
            .collect();
        let inv_freq = Tensor::from_vec(inv_freq, (1, dim / 2), device)?;
        let positions = Tensor::arange(0u32, cfg.max_position_embeddings as u32, device)?
            .to_dtype(DType::F32)?
            .reshape((cfg.max_position_embeddings, 1))?;
        let freqs = positions.matmul(&inv_freq)?;
        Ok(Rotary {
            cos: freqs.cos()?,
            sin: freqs.sin()?,
        })
    }

    /// The tables' rows of positions `offset..offset + seq` as values, `seq x head_dim / 2`
    /// each.
    fn values(&self, offset: usize, seq: usize) -> Result<(Vec<f32>, Vec<f32>)> {
        let (cos, sin) = self.tables(offset, seq)?;
        Ok((cos.flatten_all()?.to_vec1()?, sin.flatten_all()?.to_vec1()?))
    }

    /// The tables of positions `offset..offset + seq`, `seq x head_dim / 2` each.
    fn tables(&self, offset: usize, seq: usize) -> Result<(Tensor, Tensor)> {
        let max = self.cos.dim(0)?;
        if offset + seq > max {
            candle_core::bail!(
                "sequence of {} positions exceeds max_position_embeddings {max}",
                offset + seq
            );
        }
        Ok((
            self.cos.narrow(0, offset, seq)?,
            self.sin.narrow(0, offset, seq)?,
        ))
    }

    /// Rotates `x` (`batch x heads x seq x head_dim`) for positions `offset..offset + seq`.
    fn apply(&self, x: &Tensor, offset: usize, path: KernelPath) -> Result<Tensor> {
        let (cos, sin) = self.tables(offset, x.dim(2)?)?;
        match path {
            KernelPath::Inference => candle_nn::rotary_emb::rope(
                &x.contiguous()?,
                &cos.contiguous()?,
                &sin.contiguous()?,
            ),
            KernelPath::Train(Kernels::Fused | Kernels::Layer) => {
                llarva_kernels::fused::rope(x, &cos, &sin)
            }
            KernelPath::Train(Kernels::Reference) => {
                candle_nn::rotary_emb::rope_slow(x, &cos, &sin)
            }
        }
    }
}

/// Multi-head self-attention with grouped key/value heads.
#[derive(Debug, Clone)]
pub struct Attention {
    q_proj: Linear,
    k_proj: Linear,
    v_proj: Linear,
    o_proj: Linear,
    heads: usize,
    kv_heads: usize,
    head_dim: usize,
}

impl Attention {
    /// Reads `q_proj`, `k_proj`, `v_proj`, `o_proj` from `vb`.
    ///
    /// # Errors
    /// When a weight is missing or has the wrong shape.
    pub fn new(
        cfg: &TextConfig,
        vb: VarBuilder,
        lora: Option<&LoraSource>,
        mode: &TrainingMode,
    ) -> Result<Attention> {
        let d = cfg.hidden_size;
        let hd = cfg.head_dim();
        let (h, kvh) = (cfg.num_attention_heads, cfg.kv_heads());
        Ok(Attention {
            q_proj: linear(d, h * hd, false, &vb, lora, "q_proj", mode)?,
            k_proj: linear(d, kvh * hd, false, &vb, lora, "k_proj", mode)?,
            v_proj: linear(d, kvh * hd, false, &vb, lora, "v_proj", mode)?,
            o_proj: linear(h * hd, d, false, &vb, lora, "o_proj", mode)?,
            heads: h,
            kv_heads: kvh,
            head_dim: hd,
        })
    }

    /// Attends over the cached positions and `x` (`batch x seq x hidden`) with the fused
    /// kernels (differentiable).
    ///
    /// # Errors
    /// On shape mismatches.
    pub fn forward(
        &self,
        x: &Tensor,
        rotary: &Rotary,
        offset: usize,
        cache: Option<&mut Option<(Tensor, Tensor)>>,
    ) -> Result<Tensor> {
        self.forward_path(
            x,
            rotary,
            offset,
            cache.map(CacheSlot::Pairs),
            KernelPath::Train(Kernels::Fused),
        )
    }

    pub(crate) fn forward_path(
        &self,
        x: &Tensor,
        rotary: &Rotary,
        offset: usize,
        cache: Option<CacheSlot>,
        path: KernelPath,
    ) -> Result<Tensor> {
        let (b, t, _) = x.dims3()?;
        let shape = |y: Tensor, heads: usize| {
            y.reshape((b, t, heads, self.head_dim))?
                .transpose(1, 2)?
                .contiguous()
        };
        let q = rotary.apply(&shape(self.q_proj.forward(x)?, self.heads)?, offset, path)?;
        let mut k = rotary.apply(
            &shape(self.k_proj.forward(x)?, self.kv_heads)?,
            offset,
            path,
        )?;
        let mut v = shape(self.v_proj.forward(x)?, self.kv_heads)?;
        match cache {
            Some(CacheSlot::Pairs(slot)) => {
                if let Some((ck, cv)) = slot.as_ref() {
                    k = Tensor::cat(&[ck, &k], 2)?;
                    v = Tensor::cat(&[cv, &v], 2)?;
                }
                *slot = Some((k.clone(), v.clone()));
            }
            Some(CacheSlot::Buffers(slot)) => (k, v) = LayerCache::append(slot, &k, &v)?,
            None => {}
        }
        // Grouped-query attention without copying keys (HF's repeat_kv order: query head
        // j*rep + r uses key head j); scale, causal mask, softmax and product in one op.
        let scale = 1.0 / (self.head_dim as f64).sqrt();
        let y = match path {
            KernelPath::Train(Kernels::Reference) => {
                llarva_kernels::fused::attention_reference(&q, &k, &v, scale, true)?
            }
            _ => llarva_kernels::fused::attention(&q, &k, &v, scale, true)?,
        };
        let y = y
            .transpose(1, 2)?
            .reshape((b, t, self.heads * self.head_dim))?;
        self.o_proj.forward(&y)
    }
}

/// The SwiGLU MLP: `down(silu(gate(x)) * up(x))`.
#[derive(Debug, Clone)]
pub struct Mlp {
    gate_proj: Linear,
    up_proj: Linear,
    down_proj: Linear,
}

impl Mlp {
    /// Reads `gate_proj`, `up_proj`, `down_proj` from `vb`.
    ///
    /// # Errors
    /// When a weight is missing or has the wrong shape.
    pub fn new(
        cfg: &TextConfig,
        vb: VarBuilder,
        lora: Option<&LoraSource>,
        mode: &TrainingMode,
    ) -> Result<Mlp> {
        let (d, f) = (cfg.hidden_size, cfg.intermediate_size);
        Ok(Mlp {
            gate_proj: linear(d, f, false, &vb, lora, "gate_proj", mode)?,
            up_proj: linear(d, f, false, &vb, lora, "up_proj", mode)?,
            down_proj: linear(f, d, false, &vb, lora, "down_proj", mode)?,
        })
    }

    /// Applies the MLP, the gate fused ([`llarva_kernels::fused::swiglu`]).
    ///
    /// # Errors
    /// On shape mismatches.
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        self.forward_path(x, KernelPath::Inference)
    }

    fn forward_path(&self, x: &Tensor, path: KernelPath) -> Result<Tensor> {
        let (gate, up) = (self.gate_proj.forward(x)?, self.up_proj.forward(x)?);
        let h = match path {
            KernelPath::Train(Kernels::Reference) => (gate.silu()? * up)?,
            _ => llarva_kernels::fused::swiglu(&gate, &up)?,
        };
        self.down_proj.forward(&h)
    }
}

/// One pre-norm decoder layer.
#[derive(Debug, Clone)]
pub struct DecoderLayer {
    input_layernorm: RmsNorm,
    self_attn: Attention,
    post_attention_layernorm: RmsNorm,
    mlp: Mlp,
}

impl DecoderLayer {
    /// Reads the layer at `vb` (`model.layers.{i}`).
    ///
    /// # Errors
    /// When a weight is missing or has the wrong shape.
    pub fn new(
        cfg: &TextConfig,
        vb: VarBuilder,
        lora: Option<&LoraSource>,
        mode: &TrainingMode,
    ) -> Result<DecoderLayer> {
        let d = cfg.hidden_size;
        Ok(DecoderLayer {
            input_layernorm: RmsNorm::new(d, cfg.rms_norm_eps, vb.pp("input_layernorm"))?,
            self_attn: Attention::new(
                cfg,
                vb.pp("self_attn"),
                child(lora, "self_attn").as_ref(),
                mode,
            )?,
            post_attention_layernorm: RmsNorm::new(
                d,
                cfg.rms_norm_eps,
                vb.pp("post_attention_layernorm"),
            )?,
            mlp: Mlp::new(cfg, vb.pp("mlp"), child(lora, "mlp").as_ref(), mode)?,
        })
    }

    /// The layer's weights packed for [`llarva_kernels::layer::decoder_layer`] (for a layer that
    /// [`DecoderLayer::packed_ready`] accepts).
    fn packed(&self) -> Result<Tensor> {
        let parts = self
            .weight_tensors()
            .iter()
            .map(|w| w.flatten_all())
            .collect::<Result<Vec<_>>>()?;
        Tensor::cat(&parts, 0)
    }

    /// The layer's weights packed as [`DecoderLayer::packed`] does, each adapter folded into
    /// its weight ([`Linear::folded_weight`]): training a LoRA adapter through the whole-layer
    /// op, its gradient reaching `A` and `B` through the fold. `None` where a Linear does not
    /// fold (a bias, adapter dropout, an f16 weight).
    fn packed_folded(&self) -> Result<Option<Tensor>> {
        let mut folded = Vec::with_capacity(7);
        for linear in self.linears() {
            match linear.folded_weight()? {
                Some(w) => folded.push(w),
                None => return Ok(None),
            }
        }
        let [q, k, v, o, gate, up, down] = folded.as_slice() else {
            return Ok(None);
        };
        let order = [
            self.input_layernorm.weight(),
            q,
            k,
            v,
            o,
            self.post_attention_layernorm.weight(),
            gate,
            up,
            down,
        ];
        let parts = order
            .iter()
            .map(|w| w.flatten_all())
            .collect::<Result<Vec<_>>>()?;
        Ok(Some(Tensor::cat(&parts, 0)?))
    }

    /// Whether the layer can run as one op: no Linear carries an adapter or a bias, and every
    /// weight is a contiguous f32 matrix.
    fn packed_ready(&self) -> bool {
        self.linears().iter().all(|l| l.is_plain_f32())
    }

    /// The Linears in the packed order: q, k, v, o, gate, up, down.
    fn linears(&self) -> [&Linear; 7] {
        let (a, m) = (&self.self_attn, &self.mlp);
        [
            &a.q_proj,
            &a.k_proj,
            &a.v_proj,
            &a.o_proj,
            &m.gate_proj,
            &m.up_proj,
            &m.down_proj,
        ]
    }

    fn dims(&self) -> Result<llarva_kernels::layer::LayerDims> {
        let a = &self.self_attn;
        Ok(llarva_kernels::layer::LayerDims {
            d: a.q_proj.weight().dim(1)?,
            heads: a.heads,
            kv_heads: a.kv_heads,
            head_dim: a.head_dim,
            ffn: self.mlp.gate_proj.weight().dim(0)?,
            eps: self.input_layernorm.eps() as f32,
        })
    }

    /// The nine weights the whole-layer op reads, in its order.
    fn weight_tensors(&self) -> llarva_kernels::layer::LayerTensors<'_> {
        let a = &self.self_attn;
        let m = &self.mlp;
        [
            self.input_layernorm.weight(),
            a.q_proj.weight(),
            a.k_proj.weight(),
            a.v_proj.weight(),
            a.o_proj.weight(),
            self.post_attention_layernorm.weight(),
            m.gate_proj.weight(),
            m.up_proj.weight(),
            m.down_proj.weight(),
        ]
    }

    /// A prompt (`batch x t x d`, positions from 0) through the layer as one op, its keys and
    /// values written to the empty cache.
    fn prefill(
        &self,
        x: &Tensor,
        rotary: &Rotary,
        slot: &mut Option<LayerCache>,
    ) -> Result<Tensor> {
        let (cos, sin) = rotary.tables(0, x.dim(1)?)?;
        let (out, k, v) =
            llarva_kernels::layer::prefill(x, &self.weight_tensors(), self.dims()?, &cos, &sin)?;
        LayerCache::append(slot, &k, &v)?;
        Ok(out)
    }

    /// A prompt's last position through the layer (`1 x 1 x d`), the keys and values of every
    /// position written to the empty cache ([`llarva_kernels::layer::prefill_keys`], then the
    /// decoding step's second half for the last position).
    fn prefill_last(
        &self,
        x: &Tensor,
        rotary: &Rotary,
        slot: &mut Option<LayerCache>,
        helper: Option<&DecodeHelper>,
    ) -> Result<Tensor> {
        let (_, t, d) = x.dims3()?;
        let (cos, sin) = rotary.tables(0, t)?;
        let (dims, weights) = (self.dims()?, self.weight_tensors());
        let (q, k, v) = llarva_kernels::layer::prefill_keys(x, &weights, dims, &cos, &sin, helper)?;
        let (keys, values) = LayerCache::append(slot, &k, &v)?;
        let last = x.narrow(1, t - 1, 1)?.flatten_all()?.to_vec1::<f32>()?;
        let out =
            llarva_kernels::layer::decode_rest(&last, &q, &weights, &dims, &keys, &values, helper)?;
        Tensor::from_vec(out, (1, 1, d), x.device())
    }

    /// [`DecoderLayer::forward`] with the cache, for inference, returning the last position's
    /// output only (`batch x 1 x d`); a prompt's prefill into an empty cache computes no more
    /// than that and the cache.
    fn forward_last(
        &self,
        x: &Tensor,
        rotary: &Rotary,
        offset: usize,
        slot: &mut Option<LayerCache>,
        helper: Option<&DecodeHelper>,
    ) -> Result<Tensor> {
        let (b, t, _) = x.dims3()?;
        let cached = slot.as_ref().map_or(0, |c| c.len);
        if self.packed_ready() && cached == 0 && offset == 0 && b == 1 && t > 1 {
            return self.prefill_last(x, rotary, slot, helper);
        }
        let cache = Some(CacheSlot::Buffers(slot));
        self.forward(x, rotary, offset, cache, KernelPath::Inference, helper)?
            .narrow(1, t.saturating_sub(1), 1)
    }

    /// A few new tokens (`1 x t x d`, `t` at most [`llarva_kernels::layer::DECODE_MAX_TOKENS`])
    /// through the layer with the weights read in place, once for all `t`
    /// ([`llarva_kernels::layer::decode_qkv`] and `decode_rest`), their keys and values appended
    /// to the cache.
    fn decode_step(
        &self,
        x: &Tensor,
        rotary: &Rotary,
        offset: usize,
        slot: &mut Option<LayerCache>,
        helper: Option<&DecodeHelper>,
    ) -> Result<Tensor> {
        let dims = self.dims()?;
        let weights = self.weight_tensors();
        let t = x.dim(1)?;
        let (cos, sin) = rotary.values(offset, t)?;
        let xs = x.flatten_all()?.to_vec1::<f32>()?;
        let (q, k, v) =
            llarva_kernels::layer::decode_qkv(&xs, t, &weights, &dims, &cos, &sin, helper)?;
        // Token-major rows to the cache's `1 x kv_heads x t x head_dim`.
        let heads_first = |values: Vec<f32>| {
            Tensor::from_vec(values, (1, t, dims.kv_heads, dims.head_dim), x.device())?
                .transpose(1, 2)
        };
        let (keys, values) = LayerCache::append(slot, &heads_first(k)?, &heads_first(v)?)?;
        let out =
            llarva_kernels::layer::decode_rest(&xs, &q, &weights, &dims, &keys, &values, helper)?;
        Tensor::from_vec(out, x.shape(), x.device())
    }

    /// The layer over `x`; `helper` shares the decoding step's products
    /// ([`DecodeThreads::Two`]).
    fn forward(
        &self,
        x: &Tensor,
        rotary: &Rotary,
        offset: usize,
        cache: Option<CacheSlot>,
        path: KernelPath,
        helper: Option<&DecodeHelper>,
    ) -> Result<Tensor> {
        // The whole-layer op, where the layer allows it: training passes and uncached
        // generation forwards from position 0, a prompt's prefill into an empty cache, and
        // decoding steps of a few tokens after it. Everything else takes the per-op kernels.
        let whole = self.packed_ready();
        match (cache, path) {
            (Some(CacheSlot::Buffers(slot)), KernelPath::Inference) if whole => {
                let cached = slot.as_ref().map_or(0, |c| c.len);
                let (b, t, _) = x.dims3()?;
                if cached > 0 && b == 1 && t <= llarva_kernels::layer::DECODE_MAX_TOKENS {
                    self.decode_step(x, rotary, offset, slot, helper)
                } else if cached == 0 && offset == 0 {
                    self.prefill(x, rotary, slot)
                } else {
                    self.forward_ops(x, rotary, offset, Some(CacheSlot::Buffers(slot)), path)
                }
            }
            (None, KernelPath::Train(Kernels::Layer) | KernelPath::Inference)
                if whole && offset == 0 =>
            {
                let (cos, sin) = rotary.tables(0, x.dim(1)?)?;
                llarva_kernels::layer::decoder_layer(x, &self.packed()?, self.dims()?, &cos, &sin)
            }
            // Training an adapter: the whole-layer op over the folded weights, where they fold.
            (None, KernelPath::Train(Kernels::Layer)) if offset == 0 => {
                match self.packed_folded()? {
                    Some(packed) => {
                        let (cos, sin) = rotary.tables(0, x.dim(1)?)?;
                        llarva_kernels::layer::decoder_layer(x, &packed, self.dims()?, &cos, &sin)
                    }
                    None => self.forward_ops(x, rotary, offset, None, path),
                }
            }
            (cache, path) => self.forward_ops(x, rotary, offset, cache, path),
        }
    }

    /// The layer from one op per norm, rotation, attention and activation.
    fn forward_ops(
        &self,
        x: &Tensor,
        rotary: &Rotary,
        offset: usize,
        cache: Option<CacheSlot>,
        path: KernelPath,
    ) -> Result<Tensor> {
        let norm = |n: &RmsNorm, x: &Tensor| n.forward_path(x, path);
        let attended = self.self_attn.forward_path(
            &norm(&self.input_layernorm, x)?,
            rotary,
            offset,
            cache,
            path,
        )?;
        let h = (x + attended)?;
        &h + self
            .mlp
            .forward_path(&norm(&self.post_attention_layernorm, &h)?, path)?
    }
}

/// The Llama decoder with its language-model head.
///
/// ```
/// use candle_core::{Device, Tensor};
/// use llarva_model::layers::Llama;
/// use llarva_model::{TrainingMode, ParamStore, TextConfig};
///
/// let cfg = TextConfig { vocab_size: 50, hidden_size: 32, intermediate_size: 64,
///     num_hidden_layers: 2, num_attention_heads: 4, num_key_value_heads: Some(2),
///     max_position_embeddings: 64, ..TextConfig::default() };
/// let store = ParamStore::random(0, false);
/// let llama = Llama::new(&cfg, store.var_builder(&Device::Cpu), None, TrainingMode::default())?;
/// let ids = Tensor::new(&[[1u32, 5, 7]], &Device::Cpu)?;
/// let hidden = llama.forward_embeds(&llama.embed(&ids)?, None)?;
/// let logits = llama.logits(&hidden)?;
/// assert_eq!(logits.dims(), &[1, 3, 50]);
/// # Ok::<(), candle_core::Error>(())
/// ```
#[derive(Debug, Clone)]
pub struct Llama {
    embed_tokens: Tensor,
    layers: Vec<DecoderLayer>,
    norm: RmsNorm,
    lm_head: Linear,
    rotary: Rotary,
    cfg: TextConfig,
    kernels: Kernels,
    /// The decoding step's helper thread ([`DecodeThreads::Two`]), shared by clones.
    decode_helper: Option<std::sync::Arc<DecodeHelper>>,
}

impl Llama {
    /// Reads the decoder at `vb` (the root of a Llama checkpoint, or `language_model` inside
    /// llava-hf's), with adapters from `lora` on the targeted Linears.
    ///
    /// # Errors
    /// When a weight is missing or has the wrong shape.
    pub fn new(
        cfg: &TextConfig,
        vb: VarBuilder,
        lora: Option<&LoraSource>,
        mode: TrainingMode,
    ) -> Result<Llama> {
        let model = vb.pp("model");
        let lora_model = child(lora, "model");
        let embed_tokens = model.pp("embed_tokens").get_with_hints(
            (cfg.vocab_size, cfg.hidden_size),
            "weight",
            candle_nn::Init::Randn {
                mean: 0.0,
                stdev: 0.02,
            },
        )?;
        let layers = (0..cfg.num_hidden_layers)
            .map(|i| {
                let path = format!("layers.{i}");
                let lora_layer = lora_model.as_ref().map(|l| LoraSource {
                    config: l.config,
                    vb: l.vb.pp(&path),
                });
                DecoderLayer::new(cfg, model.pp(&path), lora_layer.as_ref(), &mode)
            })
            .collect::<Result<Vec<_>>>()?;
        let norm = RmsNorm::new(cfg.hidden_size, cfg.rms_norm_eps, model.pp("norm"))?;
        let lm_head = if cfg.tie_word_embeddings {
            Linear::from_weights(embed_tokens.clone(), None)
        } else {
            linear(
                cfg.hidden_size,
                cfg.vocab_size,
                false,
                &vb,
                lora,
                "lm_head",
                &mode,
            )?
        };
        Ok(Llama {
            embed_tokens,
            layers,
            norm,
            lm_head,
            rotary: Rotary::new(cfg, vb.device())?,
            cfg: cfg.clone(),
            kernels: Kernels::default(),
            decode_helper: None,
        })
    }

    /// The decoder's configuration.
    pub fn config(&self) -> &TextConfig {
        &self.cfg
    }

    /// Token embeddings of `ids` (any shape), with one more trailing dimension.
    ///
    /// # Errors
    /// When an id is outside the vocabulary.
    pub fn embed(&self, ids: &Tensor) -> Result<Tensor> {
        let mut dims = ids.dims().to_vec();
        let flat = ids.flatten_all()?;
        let rows = self
            .embed_tokens
            .index_select(&flat, 0)?
            .to_dtype(candle_core::DType::F32)?;
        dims.push(self.cfg.hidden_size);
        rows.reshape(dims)
    }

    /// Runs the layers and the final norm over `x` (`batch x seq x hidden`), returning hidden
    /// states of the same shape. With a cache, `x` continues the cached positions and the cache
    /// grows by `seq`. Differentiable throughout, with the kernels of [`Llama::kernels`]
    /// (fused by default).
    ///
    /// # Errors
    /// On shape mismatches or past `max_position_embeddings`.
    pub fn forward_embeds(&self, x: &Tensor, cache: Option<&mut KvCache>) -> Result<Tensor> {
        self.run(x, cache, KernelPath::Train(self.kernels))
    }

    /// [`Llama::forward_embeds`] on the fastest path whatever [`Llama::kernels`] says: the
    /// whole-layer op for layers without adapters or biases (the prompt's prefill, and one
    /// token at a time after it, reading the weights and the cache in place), else candle's
    /// fused RMSNorm and RoPE kernels and the fused attention, where gradients stop. The same
    /// values to about 1e-5. For generation.
    ///
    /// # Errors
    /// As [`Llama::forward_embeds`].
    pub fn forward_embeds_fused(&self, x: &Tensor, cache: Option<&mut KvCache>) -> Result<Tensor> {
        self.run(x, cache, KernelPath::Inference)
    }

    /// [`Llama::forward_embeds_fused`] through a cache, returning the final-normed hidden
    /// state of the last position only (`batch x 1 x d`): what the next token's scores need.
    /// For a prompt's prefill into an empty cache the last layer then computes only the keys
    /// and values of the other positions (with the whole-layer kernels, one sequence).
    ///
    /// ```
    /// use candle_core::{Device, IndexOp, Tensor};
    /// use llarva_model::layers::{KvCache, Llama};
    /// use llarva_model::{TrainingMode, ParamStore, TextConfig};
    ///
    /// let cfg = TextConfig { vocab_size: 50, hidden_size: 32, intermediate_size: 64,
    ///     num_hidden_layers: 2, num_attention_heads: 4, num_key_value_heads: Some(2),
    ///     max_position_embeddings: 64, ..TextConfig::default() };
    /// let llama = Llama::new(&cfg, ParamStore::random(0, false).var_builder(&Device::Cpu),
    ///     None, TrainingMode::default())?;
    /// let x = llama.embed(&Tensor::new(&[[1u32, 5, 7, 9]], &Device::Cpu)?)?;
    /// let all = llama.forward_embeds_fused(&x, Some(&mut KvCache::new()))?;
    /// let mut cache = KvCache::new();
    /// let last = llama.forward_embeds_last(&x, &mut cache)?;
    /// assert_eq!((last.dims(), cache.len()), (&[1, 1, 32][..], 4));
    /// let diff = (last.i((0, 0))? - all.i((0, 3))?)?.abs()?.max(0)?.to_scalar::<f32>()?;
    /// assert!(diff < 1e-4);
    /// # Ok::<(), candle_core::Error>(())
    /// ```
    ///
    /// # Errors
    /// As [`Llama::forward_embeds`].
    pub fn forward_embeds_last(&self, x: &Tensor, cache: &mut KvCache) -> Result<Tensor> {
        let offset = cache.len();
        cache.layers.resize_with(self.layers.len(), || None);
        let mut x = x.clone();
        let last = self.layers.len().saturating_sub(1);
        let helper = self.decode_helper.as_deref();
        for (i, (layer, slot)) in self.layers.iter().zip(cache.layers.iter_mut()).enumerate() {
            x = if i == last {
                layer.forward_last(&x, &self.rotary, offset, slot, helper)?
            } else {
                layer.forward(
                    &x,
                    &self.rotary,
                    offset,
                    Some(CacheSlot::Buffers(slot)),
                    KernelPath::Inference,
                    helper,
                )?
            };
        }
        if self.layers.is_empty() {
            let t = x.dim(1)?;
            x = x.narrow(1, t.saturating_sub(1), 1)?;
        }
        self.norm.forward_path(&x, KernelPath::Inference)
    }

    /// The kernels the differentiable forward pass uses.
    pub fn kernels(&self) -> Kernels {
        self.kernels
    }

    /// Switches the kernels of the differentiable forward pass ([`Llama::forward_embeds`]).
    pub fn set_kernels(&mut self, kernels: Kernels) {
        self.kernels = kernels;
    }

    /// How many threads the decoding step's matrix-vector products use (the default
    /// [`DecodeThreads::One`]).
    pub fn decode_threads(&self) -> DecodeThreads {
        match self.decode_helper {
            Some(_) => DecodeThreads::Two,
            None => DecodeThreads::One,
        }
    }

    /// Sets how many threads the decoding step's matrix-vector products use (see
    /// [`DecodeThreads`]): [`DecodeThreads::Two`] starts a helper thread owned by this decoder
    /// and shared with its clones, unless one runs already; [`DecodeThreads::One`] lets go of
    /// it (the thread stops once no clone holds it). The outputs are the same either way. When
    /// the operating system refuses the thread, decoding stays on one thread and a warning is
    /// logged; [`Llama::decode_threads`] says which is in effect.
    pub fn set_decode_threads(&mut self, threads: DecodeThreads) {
        match threads {
            DecodeThreads::One => self.decode_helper = None,
            DecodeThreads::Two if self.decode_helper.is_some() => {}
            DecodeThreads::Two => match DecodeHelper::start() {
                Ok(helper) => self.decode_helper = Some(std::sync::Arc::new(helper)),
                Err(e) => tracing::warn!("decoding stays on one thread: no helper thread: {e}"),
            },
        }
    }

    /// Shares `other`'s decoding helper (or its lack of one): a model rebuilt from another
    /// keeps its setting without a second thread.
    pub(crate) fn share_decode_threads(&mut self, other: &Llama) {
        self.decode_helper = other.decode_helper.clone();
    }

    fn run(&self, x: &Tensor, cache: Option<&mut KvCache>, path: KernelPath) -> Result<Tensor> {
        let mut x = x.clone();
        match cache {
            Some(cache) => {
                let offset = cache.len();
                cache.layers.resize_with(self.layers.len(), || None);
                for (layer, slot) in self.layers.iter().zip(cache.layers.iter_mut()) {
                    x = layer.forward(
                        &x,
                        &self.rotary,
                        offset,
                        Some(CacheSlot::Buffers(slot)),
                        path,
                        self.decode_helper.as_deref(),
                    )?;
                }
            }
            None => {
                for layer in &self.layers {
                    x = layer.forward(&x, &self.rotary, 0, None, path, None)?;
                }
            }
        }
        self.norm.forward_path(&x, path)
    }

    /// The language-model head over hidden states of any leading shape.
    ///
    /// # Errors
    /// When the last dimension is not the model width.
    pub fn logits(&self, hidden: &Tensor) -> Result<Tensor> {
        self.lm_head.forward(hidden)
    }

    /// The language-model head's scores for one hidden state (`d` values, any shape), without
    /// a backward pass: what a decoding step needs. A head without adapter or bias is read
    /// in place, one pass over its weight.
    ///
    /// # Errors
    /// When `hidden` does not hold `d` values.
    pub(crate) fn step_logits(&self, hidden: &Tensor) -> Result<Vec<f32>> {
        let head = &self.lm_head;
        if !head.is_plain_f32() || !head.weight().device().is_cpu() {
            return self.logits(&hidden.flatten_all()?)?.to_vec1();
        }
        let x: Vec<f32> = hidden.detach().flatten_all()?.to_vec1()?;
        llarva_kernels::layer::linear_rows_in_place(
            head.weight(),
            &x,
            1,
            self.decode_helper.as_deref(),
        )
    }

    /// Every Linear of the decoder with its module path (`model.layers.0.self_attn.q_proj`,
    /// ..., `lm_head`).
    pub fn linears(&self) -> Vec<(String, &Linear)> {
        let mut out = Vec::new();
        for (i, layer) in self.layers.iter().enumerate() {
            let p = format!("model.layers.{i}");
            let a = &layer.self_attn;
            for (name, l) in [
                ("q_proj", &a.q_proj),
                ("k_proj", &a.k_proj),
                ("v_proj", &a.v_proj),
                ("o_proj", &a.o_proj),
            ] {
                out.push((format!("{p}.self_attn.{name}"), l));
            }
            let m = &layer.mlp;
            for (name, l) in [
                ("gate_proj", &m.gate_proj),
                ("up_proj", &m.up_proj),
                ("down_proj", &m.down_proj),
            ] {
                out.push((format!("{p}.mlp.{name}"), l));
            }
        }
        out.push(("lm_head".to_string(), &self.lm_head));
        out
    }

    /// The same decoder with every adapter merged into its base weight.
    ///
    /// # Errors
    /// On a shape mismatch between an adapter and its weight.
    pub fn merged(&self) -> Result<Llama> {
        let mut out = self.clone();
        for layer in &mut out.layers {
            let a = &mut layer.self_attn;
            a.q_proj = a.q_proj.merged()?;
            a.k_proj = a.k_proj.merged()?;
            a.v_proj = a.v_proj.merged()?;
            a.o_proj = a.o_proj.merged()?;
            let m = &mut layer.mlp;
            m.gate_proj = m.gate_proj.merged()?;
            m.up_proj = m.up_proj.merged()?;
            m.down_proj = m.down_proj.merged()?;
        }
        out.lm_head = out.lm_head.merged()?;
        Ok(out)
    }
}
