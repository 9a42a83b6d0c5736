//! LoRA (Hu et al., ICLR 2022) on every Linear: `y = W x + b + (alpha / r) B A x`.
//!
//! `A` (`r x in`) starts Kaiming-uniform as in PEFT, `B` (`out x r`) starts at zero, so a fresh
//! adapter leaves the model unchanged. The base weight is whatever the base store holds (frozen
//! plain tensors for LoRA training); `A` and `B` come from their own trainable store, under
//! PEFT's names `<module path>.lora_A.weight` and `<module path>.lora_B.weight`.
use std::collections::BTreeSet;
use std::sync::{Arc, Mutex};

use candle_core::{Module, Tensor, D};
use candle_nn::{Init, VarBuilder};
use serde::{Deserialize, Serialize};

use crate::params::SplitMix64;

/// A LoRA adapter's hyper-parameters, as PEFT's `adapter_config.json` writes them.
///
/// ```
/// use llarva_nn::LoraConfig;
/// let lora = LoraConfig::paper();
/// assert_eq!((lora.r, lora.lora_alpha), (128, 256.0));
/// assert!(lora.targets("q_proj"));
/// assert!(!lora.targets("lm_head"));
/// ```
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LoraConfig {
    /// The rank r.
    pub r: usize,
    /// The scale numerator: the update is multiplied by `lora_alpha / r`.
    pub lora_alpha: f64,
    /// Dropout on the adapter's input during training.
    #[serde(default)]
    pub lora_dropout: f32,
    /// The Linear modules that carry an adapter, as PEFT matches a list: a module whose path
    /// is an entry or ends with `.` and an entry (`q_proj`, or `layers.0.self_attn.q_proj`).
    pub target_modules: Vec<String>,
    /// The exact modules that carry an adapter (paths as this crate names them:
    /// `language_model.model.layers.0.self_attn.q_proj`,
    /// `vision_tower.vision_model.encoder.layers.0.mlp.fc1`), for an adapter read from a
    /// file: the modules the file has weights for (what peft selected with a list or a
    /// pattern). Only such an adapter reaches the vision encoder. `None` (a fresh adapter):
    /// [`LoraConfig::target_modules`] decides, on the decoder.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub modules: Option<BTreeSet<String>>,
}

impl LoraConfig {
    /// Every decoder Linear: the attention and MLP projections.
    pub const ALL_DECODER_LINEARS: [&'static str; 7] = [
        "q_proj",
        "k_proj",
        "v_proj",
        "o_proj",
        "gate_proj",
        "up_proj",
        "down_proj",
    ];

    /// The paper's adapter: r = 128, alpha = 256, dropout 0.05 on every decoder Linear.
    pub fn paper() -> LoraConfig {
        LoraConfig::new(128, 256.0)
    }

    /// An adapter of rank `r` and scale numerator `alpha` on every decoder Linear, no dropout.
    pub fn new(r: usize, alpha: f64) -> LoraConfig {
        LoraConfig {
            r,
            lora_alpha: alpha,
            lora_dropout: if r == 128 { 0.05 } else { 0.0 },
            target_modules: LoraConfig::ALL_DECODER_LINEARS
                .iter()
                .map(|s| s.to_string())
                .collect(),
            modules: None,
        }
    }

    /// Whether a Linear named `module` (its last path component) is in
    /// [`LoraConfig::target_modules`].
    pub fn targets(&self, module: &str) -> bool {
        self.target_modules.iter().any(|t| t == module)
    }

    /// Whether the Linear at `path` (this crate's module path) carries an adapter.
    ///
    /// ```
    /// use llarva_nn::LoraConfig;
    /// let mut lora = LoraConfig::new(4, 8.0);
    /// assert!(lora.targets_path("language_model.model.layers.1.self_attn.q_proj"));
    /// lora.target_modules = vec!["layers.0.self_attn.q_proj".into()];
    /// assert!(lora.targets_path("language_model.model.layers.0.self_attn.q_proj"));
    /// assert!(!lora.targets_path("language_model.model.layers.1.self_attn.q_proj"));
    /// // A module whose path only ends in the same letters is not targeted.
    /// assert!(!lora.targets_path("language_model.model.xlayers.0.self_attn.q_proj"));
    /// ```
    pub fn targets_path(&self, path: &str) -> bool {
        match &self.modules {
            Some(modules) => modules.contains(path),
            None => self.target_modules.iter().any(|t| {
                path == t
                    || path
                        .strip_suffix(t.as_str())
                        .is_some_and(|rest| rest.ends_with('.'))
            }),
        }
    }

    /// `lora_alpha / r`.
    pub fn scale(&self) -> f64 {
        self.lora_alpha / self.r.max(1) as f64
    }

    /// Checks the values that have a domain: `r` at least 1, `lora_alpha` a finite number
    /// above 0 whose scale `lora_alpha / r` is at most [`MAX_LORA_SCALE`] (an `adapter_config.json`
    /// with `lora_alpha` 1e308 answered with actions in the hundreds), and `lora_dropout` in
    /// `[0, 1)`.
    ///
    /// ```
    /// use llarva_nn::LoraConfig;
    /// assert!(LoraConfig::new(16, 32.0).check().is_ok());
    /// for alpha in [0.0, -1.0, f64::NAN, f64::INFINITY, 1e308] {
    ///     let err = LoraConfig::new(16, alpha).check().unwrap_err();
    ///     assert!(err.contains("lora_alpha"), "{err}");
    /// }
    /// ```
    ///
    /// # Errors
    /// A message naming the value at fault.
    pub fn check(&self) -> std::result::Result<(), String> {
        let alpha = self.lora_alpha;
        if self.r == 0 {
            Err("LoRA rank r must be at least 1".into())
        } else if !(alpha.is_finite() && alpha > 0.0) {
            Err(format!(
                "lora_alpha {alpha} must be a finite number above 0"
            ))
        } else if self.scale() > MAX_LORA_SCALE {
            Err(format!(
                "lora_alpha {alpha} with r {} scales the update by {}, above the {MAX_LORA_SCALE} accepted",
                self.r,
                self.scale()
            ))
        } else if !(0.0..1.0).contains(&self.lora_dropout) {
            Err(format!(
                "lora_dropout {} must be in [0, 1)",
                self.lora_dropout
            ))
        } else {
            Ok(())
        }
    }
}

/// The largest LoRA scale `lora_alpha / r` [`LoraConfig::check`] accepts (PEFT's defaults
/// are 1 to 2; the paper's 2).
pub const MAX_LORA_SCALE: f64 = 1e3;

/// Training-time switches shared by every layer of one model: whether dropout is on, and the
/// generator that draws its masks (so a seeded run is reproducible).
#[derive(Debug, Clone)]
pub struct TrainingMode {
    inner: Arc<Mutex<(bool, SplitMix64)>>,
}

impl Default for TrainingMode {
    fn default() -> Self {
        TrainingMode::new(0)
    }
}

impl TrainingMode {
    /// Inference mode, with a dropout generator seeded by `seed`.
    pub fn new(seed: u64) -> TrainingMode {
        TrainingMode {
            inner: Arc::new(Mutex::new((false, SplitMix64::new(seed)))),
        }
    }

    /// Restarts the dropout generator from `seed`.
    pub fn reseed(&self, seed: u64) {
        self.inner.lock().unwrap_or_else(|e| e.into_inner()).1 = SplitMix64::new(seed);
    }

    /// Turns training behaviour (dropout) on or off.
    pub fn set_training(&self, training: bool) {
        self.inner.lock().unwrap_or_else(|e| e.into_inner()).0 = training;
    }

    /// Whether training behaviour is on.
    pub fn is_training(&self) -> bool {
        self.inner.lock().unwrap_or_else(|e| e.into_inner()).0
    }

    /// Inverted dropout with probability `p` when training; `x` unchanged otherwise.
    pub(crate) fn dropout(&self, x: &Tensor, p: f32) -> candle_core::Result<Tensor> {
        if p <= 0.0 || !self.is_training() {
            return Ok(x.clone());
        }
        let keep = 1.0 - f64::from(p);
        let mask: Vec<f32> = {
            let mut guard = self.inner.lock().unwrap_or_else(|e| e.into_inner());
            (0..x.elem_count())
                .map(|_| {
                    if guard.1.next_f64() < keep {
                        (1.0 / keep) as f32
                    } else {
                        0.0
                    }
                })
                .collect()
        };
        let mask = Tensor::from_vec(mask, x.shape(), x.device())?;
        x * mask
    }
}

/// Below this many rows, a product with an f16 weight runs row by row.
const F16_ROW_BY_ROW: usize = 8;

/// The adapter of one Linear.
#[derive(Debug, Clone)]
pub struct LoraAdapter {
    /// `r x in`.
    pub a: Tensor,
    /// `out x r`.
    pub b: Tensor,
    /// `alpha / r`.
    pub scale: f64,
    /// Dropout on the adapter's input.
    pub dropout: f32,
}

/// A Linear layer `y = x W^T + b`, optionally with a LoRA adapter.
///
/// ```
/// use candle_core::{Device, Tensor};
/// use llarva_nn::Linear;
/// use llarva_nn::{LoraConfig, TrainingMode, ParamStore};
///
/// let base = ParamStore::random(1, false);
/// let lora = ParamStore::random(2, true);
/// let dev = Device::Cpu;
/// let layer = Linear::new(4, 3, true, base.var_builder(&dev).pp("q_proj"),
///     Some((&LoraConfig::new(2, 4.0), lora.var_builder(&dev).pp("q_proj"))), TrainingMode::default())?;
/// let y = layer.forward(&Tensor::ones((2, 5, 4), candle_core::DType::F32, &dev)?)?;
/// assert_eq!(y.dims(), &[2, 5, 3]);
/// // B starts at zero, so merging changes nothing.
/// let merged = layer.merged()?;
/// assert_eq!(merged.weight().to_vec2::<f32>()?, layer.weight().to_vec2::<f32>()?);
/// # Ok::<(), candle_core::Error>(())
/// ```
#[derive(Debug, Clone)]
pub struct Linear {
    weight: Tensor,
    bias: Option<Tensor>,
    lora: Option<LoraAdapter>,
    mode: TrainingMode,
}

impl Linear {
    /// A Linear of `in_dim -> out_dim` reading `weight` (and `bias`) from `vb`; with an adapter
    /// from `lora`'s builder when given.
    ///
    /// # Errors
    /// When a weight is missing or has the wrong shape.
    pub fn new(
        in_dim: usize,
        out_dim: usize,
        bias: bool,
        vb: VarBuilder,
        lora: Option<(&LoraConfig, VarBuilder)>,
        mode: TrainingMode,
    ) -> candle_core::Result<Linear> {
        let weight = vb.get_with_hints(
            (out_dim, in_dim),
            "weight",
            Init::Randn {
                mean: 0.0,
                stdev: 0.02,
            },
        )?;
        let bias = if bias {
            Some(vb.get_with_hints(out_dim, "bias", candle_nn::init::ZERO)?)
        } else {
            None
        };
        let lora = match lora {
            Some((cfg, lvb)) => Some(LoraAdapter {
                a: lvb.pp("lora_A").get_with_hints(
                    (cfg.r, in_dim),
                    "weight",
                    // PEFT: kaiming_uniform_(a = sqrt(5)), a bound of 1 / sqrt(in).
                    Init::Uniform {
                        lo: -1.0 / (in_dim as f64).sqrt(),
                        up: 1.0 / (in_dim as f64).sqrt(),
                    },
                )?,
                b: lvb.pp("lora_B").get_with_hints(
                    (out_dim, cfg.r),
                    "weight",
                    candle_nn::init::ZERO,
                )?,
                scale: cfg.scale(),
                dropout: cfg.lora_dropout,
            }),
            None => None,
        };
        Ok(Linear {
            weight,
            bias,
            lora,
            mode,
        })
    }

    /// A Linear from explicit tensors, without adapter.
    pub fn from_weights(weight: Tensor, bias: Option<Tensor>) -> Linear {
        Linear {
            weight,
            bias,
            lora: None,
            mode: TrainingMode::default(),
        }
    }

    /// The base weight, `out x in`: f32, or f16 in a model loaded with
    /// [`crate::Precision::F16`].
    pub fn weight(&self) -> &Tensor {
        &self.weight
    }

    /// Whether the layer is a plain f32 product (no adapter, no bias, a contiguous f32
    /// weight): what the hand-written whole-layer kernels read in place.
    pub fn is_plain_f32(&self) -> bool {
        self.lora.is_none()
            && self.bias.is_none()
            && self.weight.dtype() == candle_core::DType::F32
            && self.weight.is_contiguous()
    }

    /// The weight with the adapter folded in, `W + (alpha / r) B A`, as tensor ops (so that a
    /// whole-layer kernel reading one matrix trains `A` and `B` through it); the weight itself
    /// without adapter. `None` where the product must run as ops: a bias, a weight that is not
    /// a contiguous f32 matrix, or adapter dropout while training.
    ///
    /// # Errors
    /// On backend failure.
    pub fn folded_weight(&self) -> candle_core::Result<Option<Tensor>> {
        let plain = self.bias.is_none()
            && self.weight.dtype() == candle_core::DType::F32
            && self.weight.is_contiguous();
        match &self.lora {
            _ if !plain => Ok(None),
            None => Ok(Some(self.weight.clone())),
            Some(l) if l.dropout > 0.0 && self.mode.is_training() => Ok(None),
            Some(l) => Ok(Some((&self.weight + (l.b.matmul(&l.a)? * l.scale)?)?)),
        }
    }

    /// The bias, if any.
    pub fn bias(&self) -> Option<&Tensor> {
        self.bias.as_ref()
    }

    /// The adapter, if any.
    pub fn lora(&self) -> Option<&LoraAdapter> {
        self.lora.as_ref()
    }

    /// The same layer with the adapter folded into the weight: `W + (alpha/r) B A`.
    ///
    /// # Errors
    /// On a shape mismatch between the adapter and the weight.
    pub fn merged(&self) -> candle_core::Result<Linear> {
        let weight = match &self.lora {
            Some(l) => {
                let update = (l.b.matmul(&l.a)? * l.scale)?;
                (self.weight.to_dtype(update.dtype())? + update)?
                    .to_dtype(self.weight.dtype())?
                    .detach()
            }
            None => self.weight.clone(),
        };
        Ok(Linear {
            weight,
            bias: self.bias.clone(),
            lora: None,
            mode: self.mode.clone(),
        })
    }

    /// `x W^T + b (+ scale · dropout(x) A^T B^T)` over the last dimension of `x`.
    ///
    /// # Errors
    /// When the last dimension of `x` is not the layer's input size.
    pub fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        let dims = x.dims().to_vec();
        let Some(&in_dim) = dims.last() else {
            candle_core::bail!("Linear::forward needs an input of rank 1 or more")
        };
        let rows = x.elem_count() / in_dim.max(1);
        let flat = x.reshape((rows, in_dim))?;
        let mut y = if self.weight.dtype() == flat.dtype() {
            flat.matmul(&self.weight.t()?)?
        } else {
            // An f16 matrix ([`crate::Precision::F16`]): the input rounded to its dtype, the
            // product accumulated in f32 by gemm, the result back in the input's dtype.
            let x = flat.to_dtype(self.weight.dtype())?;
            let w = self.weight.t()?;
            // gemm's f16 kernel takes 8 times as long for 2 rows as for 1 (a 4096 x 11008
            // weight: 48 against 6 ms, `research/examples/half_matmul`): a decoding step's few
            // rows go one at a time.
            let y = if (2..F16_ROW_BY_ROW).contains(&rows) {
                let each = (0..rows)
                    .map(|r| x.narrow(0, r, 1)?.matmul(&w))
                    .collect::<candle_core::Result<Vec<_>>>()?;
                Tensor::cat(&each, 0)?
            } else {
                x.matmul(&w)?
            };
            y.to_dtype(flat.dtype())?
        };
        if let Some(bias) = &self.bias {
            y = y.broadcast_add(bias)?;
        }
        if let Some(l) = &self.lora {
            let input = self.mode.dropout(&flat, l.dropout)?;
            let update = input.matmul(&l.a.t()?)?.matmul(&l.b.t()?)?;
            y = (y + (update * l.scale)?)?;
        }
        let mut out_dims = dims;
        let last = out_dims.len() - 1;
        out_dims[last] = y.dim(D::Minus1)?;
        y.reshape(out_dims)
    }
}

impl Module for Linear {
    fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        Linear::forward(self, x)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{DType, Device};

    fn max_diff(a: &Tensor, b: &Tensor) -> f32 {
        (a - b)
            .and_then(|d| d.abs())
            .and_then(|d| d.max_all())
            .and_then(|d| d.to_scalar::<f32>())
            .unwrap_or(f32::INFINITY)
    }

    #[test]
    fn an_f16_weight_gives_the_f32_product_to_f16_rounding_for_any_row_count() {
        let dev = Device::Cpu;
        let w = Tensor::randn(0f32, 0.05, (24, 40), &dev).unwrap();
        let bias = Tensor::randn(0f32, 0.1, 24, &dev).unwrap();
        let full = Linear::from_weights(w.clone(), Some(bias.clone()));
        let half = Linear::from_weights(w.to_dtype(DType::F16).unwrap(), Some(bias));
        // 1 row, the row-by-row range, and the plain product beyond it.
        for rows in [1, 3, F16_ROW_BY_ROW - 1, F16_ROW_BY_ROW, 20] {
            let x = Tensor::randn(0f32, 1.0, (1, rows, 40), &dev).unwrap();
            let (a, b) = (full.forward(&x).unwrap(), half.forward(&x).unwrap());
            assert_eq!((b.dims(), b.dtype()), (a.dims(), DType::F32));
            let diff = max_diff(&a, &b);
            assert!(diff < 5e-3, "{rows} rows: {diff}");
            // Each row as it would be alone.
            let last = half.forward(&x.narrow(1, rows - 1, 1).unwrap()).unwrap();
            let same = max_diff(&last, &b.narrow(1, rows - 1, 1).unwrap());
            assert!(same < 1e-6, "{rows} rows: the last row moved by {same}");
        }
        // Merging an adapter keeps the weight's precision.
        assert_eq!(half.merged().unwrap().weight().dtype(), DType::F16);
    }
}
