//! The activations of LLaVA's parts, as an enum that picks the fused op or its plain-op
//! reference.
use candle_core::{Result, Tensor};

/// The activations that LLaVA's parts use.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Activation {
    /// GELU, erf form (the projector's `gelu`).
    Gelu,
    /// CLIP's `x * sigmoid(1.702 x)`.
    QuickGelu,
    /// `x * sigmoid(x)` (Llama's MLP).
    Silu,
}

impl Activation {
    /// Applies the activation, as one fused op with its own backward pass
    /// ([`crate::fused::activation`]).
    ///
    /// # Errors
    /// Only on backend failure.
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        crate::fused::activation(x, *self)
    }

    /// [`Activation::forward`] from candle's plain ops: the reference of the fused op.
    ///
    /// # Errors
    /// Only on backend failure.
    pub fn forward_reference(&self, x: &Tensor) -> Result<Tensor> {
        match self {
            Activation::Gelu => x.gelu_erf(),
            Activation::QuickGelu => x * sigmoid(&(x * 1.702)?)?,
            Activation::Silu => x.silu(),
        }
    }
}

/// `1 / (1 + exp(-x))` from plain ops.
fn sigmoid(x: &Tensor) -> Result<Tensor> {
    (x.neg()?.exp()? + 1.0)?.recip()
}
