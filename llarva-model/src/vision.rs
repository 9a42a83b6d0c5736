//! The vision side: a CLIP-style ViT (Dosovitskiy et al., 2021; Radford et al., 2021) and
//! LLaVA-1.5's `mlp2x_gelu` projector (Liu et al., 2024).
//!
//! The encoder follows Hugging Face's `CLIPVisionModel` layout and names
//! (`vision_model.embeddings.patch_embedding`, `pre_layrnorm`, `encoder.layers.{i}.self_attn`,
//! ...), so the same code runs the default model's small ViT trained from scratch and a frozen
//! CLIP ViT-L/14-336 from a llava-hf checkpoint. It is written from differentiable ops
//! (the patch embedding is a reshape and a matmul, LayerNorm from plain ops), so it trains.
use candle_core::{DType, Result, Tensor};
use candle_nn::VarBuilder;

use crate::config::{LlarvaConfig, VisionConfig};
use crate::llama::{child, LoraSource};
use llarva_kernels::Activation;
use llarva_kernels::Kernels;
use llarva_nn::LayerNorm;
use llarva_nn::{Linear, TrainingMode};

fn lin(i: usize, o: usize, vb: VarBuilder, mode: &TrainingMode) -> Result<Linear> {
    Linear::new(i, o, true, vb, None, mode.clone())
}

/// A Linear with a bias at `vb.pp(name)`, with an adapter where `lora` has one for it.
fn adapted(
    i: usize,
    o: usize,
    vb: &VarBuilder,
    lora: Option<&LoraSource>,
    name: &str,
    mode: &TrainingMode,
) -> Result<Linear> {
    crate::llama::linear(i, o, true, vb, lora, name, mode)
}

#[derive(Debug, Clone)]
struct EncoderLayer {
    layer_norm1: LayerNorm,
    q_proj: Linear,
    k_proj: Linear,
    v_proj: Linear,
    out_proj: Linear,
    layer_norm2: LayerNorm,
    fc1: Linear,
    fc2: Linear,
    heads: usize,
    act: Activation,
}

impl EncoderLayer {
    fn new(
        cfg: &VisionConfig,
        vb: VarBuilder,
        lora: Option<&LoraSource>,
        mode: &TrainingMode,
    ) -> Result<EncoderLayer> {
        let d = cfg.hidden_size;
        let attn = vb.pp("self_attn");
        let attn_lora = child(lora, "self_attn");
        let (mlp, mlp_lora) = (vb.pp("mlp"), child(lora, "mlp"));
        let i = cfg.intermediate_size;
        Ok(EncoderLayer {
            layer_norm1: LayerNorm::new(d, cfg.layer_norm_eps, vb.pp("layer_norm1"))?,
            q_proj: adapted(d, d, &attn, attn_lora.as_ref(), "q_proj", mode)?,
            k_proj: adapted(d, d, &attn, attn_lora.as_ref(), "k_proj", mode)?,
            v_proj: adapted(d, d, &attn, attn_lora.as_ref(), "v_proj", mode)?,
            out_proj: adapted(d, d, &attn, attn_lora.as_ref(), "out_proj", mode)?,
            layer_norm2: LayerNorm::new(d, cfg.layer_norm_eps, vb.pp("layer_norm2"))?,
            fc1: adapted(d, i, &mlp, mlp_lora.as_ref(), "fc1", mode)?,
            fc2: adapted(i, d, &mlp, mlp_lora.as_ref(), "fc2", mode)?,
            heads: cfg.num_attention_heads,
            act: cfg.hidden_act,
        })
    }

    fn forward(&self, x: &Tensor, kernels: Kernels) -> Result<Tensor> {
        let (b, t, d) = x.dims3()?;
        let hd = d / self.heads;
        let h = self.layer_norm1.forward(x)?;
        let split = |y: Tensor| {
            y.reshape((b, t, self.heads, hd))?
                .transpose(1, 2)?
                .contiguous()
        };
        let q = split(self.q_proj.forward(&h)?)?;
        let k = split(self.k_proj.forward(&h)?)?;
        let v = split(self.v_proj.forward(&h)?)?;
        let scale = 1.0 / (hd as f64).sqrt();
        let y = match kernels {
            Kernels::Fused | Kernels::Layer => {
                llarva_kernels::fused::attention(&q, &k, &v, scale, false)?
            }
            Kernels::Reference => {
                llarva_kernels::fused::attention_reference(&q, &k, &v, scale, false)?
            }
        };
        let y = y.transpose(1, 2)?.reshape((b, t, d))?;
        let x = (x + self.out_proj.forward(&y)?)?;
        let h = self.layer_norm2.forward(&x)?;
        let h = self.fc1.forward(&h)?;
        let h = match kernels {
            Kernels::Fused | Kernels::Layer => self.act.forward(&h)?,
            Kernels::Reference => self.act.forward_reference(&h)?,
        };
        x + self.fc2.forward(&h)?
    }

    /// [`EncoderLayer::forward`] without a backward pass, as one function over the weights in
    /// place ([`llarva_kernels::layer::encoder_layer_inference`]); layers with adapters or
    /// without biases take the per-op path.
    fn forward_inference(&self, x: &Tensor, kernels: Kernels) -> Result<Tensor> {
        let linears = [
            &self.q_proj,
            &self.k_proj,
            &self.v_proj,
            &self.out_proj,
            &self.fc1,
            &self.fc2,
        ];
        let biases: Option<Vec<&Tensor>> = linears.iter().map(|l| l.bias()).collect();
        let plain = linears.iter().all(|l| {
            l.lora().is_none() && l.weight().dtype() == DType::F32 && l.weight().is_contiguous()
        });
        let (Some(bias), true) = (biases, plain && kernels != Kernels::Reference) else {
            return self.forward(x, kernels);
        };
        let (b, t, d) = x.dims3()?;
        let dims = llarva_kernels::layer::EncoderDims {
            d,
            heads: self.heads,
            ffn: self.fc1.weight().dim(0)?,
            eps: self.layer_norm1.eps() as f32,
            act: self.act,
        };
        let weights = [
            self.layer_norm1.weight(),
            self.layer_norm1.bias(),
            self.q_proj.weight(),
            bias[0],
            self.k_proj.weight(),
            bias[1],
            self.v_proj.weight(),
            bias[2],
            self.out_proj.weight(),
            bias[3],
            self.layer_norm2.weight(),
            self.layer_norm2.bias(),
            self.fc1.weight(),
            bias[4],
            self.fc2.weight(),
            bias[5],
        ];
        let xs = x.flatten_all()?.to_vec1::<f32>()?;
        let out = llarva_kernels::layer::encoder_layer_inference(&xs, t, &weights, &dims)?;
        Tensor::from_vec(out, (b, t, d), x.device())
    }
}

/// One 3x3 convolution of stride 2 (padding 1) and its activation: a stage of the optional
/// convolutional stem ([`VisionConfig::stem_channels`]).
#[derive(Debug, Clone)]
struct StemConv {
    weight: Tensor,
    bias: Tensor,
    act: Activation,
}

impl StemConv {
    fn new(c_in: usize, c_out: usize, act: Activation, vb: VarBuilder) -> Result<StemConv> {
        // He initialisation for a convolution followed by a rectifier-like activation.
        let stdev = (2.0 / (c_in * 9) as f64).sqrt();
        let weight = vb.get_with_hints(
            (c_out, c_in, 3, 3),
            "weight",
            candle_nn::Init::Randn { mean: 0.0, stdev },
        )?;
        let bias = vb.get_with_hints(c_out, "bias", candle_nn::Init::Const(0.0))?;
        Ok(StemConv { weight, bias, act })
    }

    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let y = x.conv2d(&self.weight, 1, 2, 1, 1)?;
        let y = y.broadcast_add(&self.bias.reshape((1, (), 1, 1))?)?;
        self.act.forward(&y)
    }
}

/// A CLIP-style vision transformer that returns patch features (class token dropped) from the
/// configured layer.
#[derive(Debug, Clone)]
pub struct VisionTransformer {
    stem: Vec<StemConv>,
    patch_embedding: Tensor,
    class_embedding: Tensor,
    position_embedding: Tensor,
    pre_layrnorm: LayerNorm,
    layers: Vec<EncoderLayer>,
    cfg: VisionConfig,
    kernels: Kernels,
}

impl VisionTransformer {
    /// Reads the encoder at `vb` (`vision_tower` in llava-hf), building the first `layers`
    /// encoder layers (the ones the selected feature layer needs).
    ///
    /// # Errors
    /// When a weight is missing or has the wrong shape.
    pub fn new(
        cfg: &VisionConfig,
        layers: usize,
        vb: VarBuilder,
        mode: &TrainingMode,
    ) -> Result<VisionTransformer> {
        VisionTransformer::with_lora(cfg, layers, vb, None, mode)
    }

    /// [`VisionTransformer::new`] with LoRA adapters on the encoder's Linears that `lora`
    /// (rooted where `vb` is) targets.
    ///
    /// # Errors
    /// As [`VisionTransformer::new`].
    pub fn with_lora(
        cfg: &VisionConfig,
        layers: usize,
        vb: VarBuilder,
        lora: Option<&LoraSource>,
        mode: &TrainingMode,
    ) -> Result<VisionTransformer> {
        let vm = vb.pp("vision_model");
        let lora = child(lora, "vision_model");
        let lora_layers = child(child(lora.as_ref(), "encoder").as_ref(), "layers");
        let emb = vm.pp("embeddings");
        let d = cfg.hidden_size;
        let p = cfg.patch_size / cfg.stem_stride().max(1);
        let randn = candle_nn::Init::Randn {
            mean: 0.0,
            stdev: 0.02,
        };
        let mut c = 3;
        let mut stem = Vec::with_capacity(cfg.stem_channels.len());
        for (i, &c_out) in cfg.stem_channels.iter().enumerate() {
            stem.push(StemConv::new(
                c,
                c_out,
                cfg.hidden_act,
                emb.pp("stem").pp(i),
            )?);
            c = c_out;
        }
        let patch_embedding =
            emb.pp("patch_embedding")
                .get_with_hints((d, c, p, p), "weight", randn)?;
        let class_embedding = emb.get_with_hints(d, "class_embedding", randn)?;
        // The position table is a matrix, which an f16 load keeps in f16; it is small, and
        // added, not multiplied: widened here.
        let position_embedding = emb
            .pp("position_embedding")
            .get_with_hints((cfg.num_patches() + 1, d), "weight", randn)?
            .to_dtype(DType::F32)?;
        let pre_layrnorm = LayerNorm::new(d, cfg.layer_norm_eps, vm.pp("pre_layrnorm"))?;
        let layers = (0..layers.min(cfg.num_hidden_layers))
            .map(|i| {
                let layer_lora = child(lora_layers.as_ref(), &i.to_string());
                EncoderLayer::new(
                    cfg,
                    vm.pp("encoder").pp("layers").pp(i),
                    layer_lora.as_ref(),
                    mode,
                )
            })
            .collect::<Result<Vec<_>>>()?;
        Ok(VisionTransformer {
            stem,
            patch_embedding,
            class_embedding,
            position_embedding,
            pre_layrnorm,
            layers,
            cfg: cfg.clone(),
            kernels: Kernels::default(),
        })
    }

    /// The attention kernels the encoder uses.
    pub fn kernels(&self) -> Kernels {
        self.kernels
    }

    /// Switches the attention kernels (fused by default).
    pub fn set_kernels(&mut self, kernels: Kernels) {
        self.kernels = kernels;
    }

    /// Patch features of `images` (`batch x 3 x size x size`, normalised): `batch x patches x
    /// hidden`.
    ///
    /// # Errors
    /// When the images are not `3 x image_size x image_size`.
    pub fn forward(&self, images: &Tensor) -> Result<Tensor> {
        self.run(images, false)
    }

    /// [`VisionTransformer::forward`] for inference: the encoder layers run without a
    /// backward pass, each as one function over its weights.
    ///
    /// # Errors
    /// As [`VisionTransformer::forward`].
    pub fn forward_inference(&self, images: &Tensor) -> Result<Tensor> {
        self.run(images, true)
    }

    fn run(&self, images: &Tensor, inference: bool) -> Result<Tensor> {
        let (b, c, h, w) = images.dims4()?;
        let (s, d) = (self.cfg.image_size, self.cfg.hidden_size);
        if c != 3 || h != s || w != s {
            candle_core::bail!("the vision encoder expects 3x{s}x{s} images, got {c}x{h}x{w}");
        }
        let n = s / self.cfg.patch_size;
        let mut maps = images.clone();
        for conv in &self.stem {
            maps = conv.forward(&maps)?;
        }
        let (c, p) = (maps.dim(1)?, maps.dim(2)? / n);
        // Patchify: b,c,n,p,n,p -> b,n,n,c,p,p -> b,n*n,c*p*p; the conv is then one matmul.
        let patches = maps
            .reshape((b, c, n, p, n, p))?
            .permute((0, 2, 4, 1, 3, 5))?
            .reshape((b, n * n, c * p * p))?;
        let kernel = self.patch_embedding.reshape((d, c * p * p))?;
        let x = patches
            .reshape((b * n * n, c * p * p))?
            .matmul(&kernel.t()?)?
            .reshape((b, n * n, d))?;
        let cls = self.class_embedding.reshape((1, 1, d))?.repeat((b, 1, 1))?;
        let x =
            Tensor::cat(&[&cls, &x], 1)?.broadcast_add(&self.position_embedding.unsqueeze(0)?)?;
        let mut x = self.pre_layrnorm.forward(&x)?;
        for layer in &self.layers {
            x = match inference {
                true => layer.forward_inference(&x, self.kernels)?,
                false => layer.forward(&x, self.kernels)?,
            };
        }
        x.narrow(1, 1, n * n)
    }
}

/// LLaVA-1.5's `mlp2x_gelu` projector: `linear_2(gelu(linear_1(x)))`, from the vision width to
/// the decoder width.
#[derive(Debug, Clone)]
pub struct Projector {
    linear_1: Linear,
    linear_2: Linear,
    act: Activation,
}

impl Projector {
    /// Reads `linear_1` and `linear_2` at `vb` (`multi_modal_projector` in llava-hf).
    ///
    /// # Errors
    /// When a weight is missing or has the wrong shape.
    pub fn new(cfg: &LlarvaConfig, vb: VarBuilder, mode: &TrainingMode) -> Result<Projector> {
        let (v, t) = (cfg.vision_width(), cfg.text_config.hidden_size);
        Ok(Projector {
            linear_1: lin(v, t, vb.pp("linear_1"), mode)?,
            linear_2: lin(t, t, vb.pp("linear_2"), mode)?,
            act: cfg.projector_hidden_act,
        })
    }

    /// Projects features to the decoder width.
    ///
    /// # Errors
    /// When the last dimension is not the vision width.
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        self.linear_2
            .forward(&self.act.forward(&self.linear_1.forward(x)?)?)
    }
}
