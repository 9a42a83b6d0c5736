//! Normalisations and activations written from plain, differentiable tensor ops.
//!
//! candle 0.11's fused `rms_norm`, `LayerNorm::forward` and `softmax_last_dim` have no backward
//! pass: gradients stop there without an error. Everything here is built from ops that do.
use candle_core::{Result, Tensor, D};
use candle_nn::VarBuilder;
use llarva_kernels::{KernelPath, Kernels};

/// RMSNorm (Zhang & Sennrich, 2019) as in Llama: `x / sqrt(mean(x^2) + eps) * weight`.
#[derive(Debug, Clone)]
pub struct RmsNorm {
    weight: Tensor,
    eps: f64,
}

impl RmsNorm {
    /// Reads `weight` (`dim`) from `vb`.
    ///
    /// # Errors
    /// When the weight is missing or has the wrong shape.
    pub fn new(dim: usize, eps: f64, vb: VarBuilder) -> Result<RmsNorm> {
        let weight = vb.get_with_hints(dim, "weight", candle_nn::init::ONE)?;
        Ok(RmsNorm { weight, eps })
    }

    /// The scale, `dim`.
    pub fn weight(&self) -> &Tensor {
        &self.weight
    }

    /// The epsilon added to the mean square.
    pub fn eps(&self) -> f64 {
        self.eps
    }

    /// Normalises over the last dimension.
    ///
    /// # Errors
    /// When the last dimension is not the weight's size.
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        candle_nn::ops::rms_norm_slow(x, &self.weight, self.eps as f32)
    }

    /// [`RmsNorm::forward`] as one fused op with its own backward pass
    /// ([`llarva_kernels::fused::rms_norm`]).
    ///
    /// # Errors
    /// When the last dimension is not the weight's size.
    pub fn forward_differentiable_fused(&self, x: &Tensor) -> Result<Tensor> {
        llarva_kernels::fused::rms_norm(x, &self.weight, self.eps as f32)
    }

    /// [`RmsNorm::forward`] with the kernels `path` names.
    ///
    /// # Errors
    /// When the last dimension is not the weight's size.
    pub fn forward_path(&self, x: &Tensor, path: KernelPath) -> Result<Tensor> {
        match path {
            KernelPath::Inference => self.forward_fused(x),
            KernelPath::Train(Kernels::Fused | Kernels::Layer) => {
                self.forward_differentiable_fused(x)
            }
            KernelPath::Train(Kernels::Reference) => self.forward(x),
        }
    }

    /// [`RmsNorm::forward`] with candle's fused kernel: faster, but gradients stop here.
    /// For inference only.
    ///
    /// # Errors
    /// When the last dimension is not the weight's size.
    pub fn forward_fused(&self, x: &Tensor) -> Result<Tensor> {
        candle_nn::ops::rms_norm(&x.contiguous()?, &self.weight, self.eps as f32)
    }
}

/// LayerNorm with weight and bias, from plain ops.
#[derive(Debug, Clone)]
pub struct LayerNorm {
    weight: Tensor,
    bias: Tensor,
    eps: f64,
}

impl LayerNorm {
    /// Reads `weight` and `bias` (`dim`) from `vb`.
    ///
    /// # Errors
    /// When a weight is missing or has the wrong shape.
    pub fn new(dim: usize, eps: f64, vb: VarBuilder) -> Result<LayerNorm> {
        let weight = vb.get_with_hints(dim, "weight", candle_nn::init::ONE)?;
        let bias = vb.get_with_hints(dim, "bias", candle_nn::init::ZERO)?;
        Ok(LayerNorm { weight, bias, eps })
    }

    /// The scale.
    pub fn weight(&self) -> &Tensor {
        &self.weight
    }

    /// The shift.
    pub fn bias(&self) -> &Tensor {
        &self.bias
    }

    /// The epsilon added to the variance.
    pub fn eps(&self) -> f64 {
        self.eps
    }

    /// Normalises over the last dimension.
    ///
    /// # Errors
    /// When the last dimension is not the weight's size.
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let mean = x.mean_keepdim(D::Minus1)?;
        let centered = x.broadcast_sub(&mean)?;
        let var = centered.sqr()?.mean_keepdim(D::Minus1)?;
        let normed = centered.broadcast_div(&(var + self.eps)?.sqrt()?)?;
        normed
            .broadcast_mul(&self.weight)?
            .broadcast_add(&self.bias)
    }
}
