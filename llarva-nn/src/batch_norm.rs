//! BatchNorm over the channels of channels-last maps `(batch, height, width, channels)`, with
//! its running statistics beside the weights: the convolutional networks' norm (the keyframe
//! U-Net's and the LLaVA-style model's convolutional vision tower).

use std::sync::{Mutex, MutexGuard};

use candle_core::{DType, Tensor};
use candle_nn::VarBuilder;
use llarva_kernels::conv::{batch_norm_relu, BnStatistics};

/// BatchNormNhwc over the channels. The running statistics are not variables: they are saved
/// beside the weights as `<name>.running_mean` and `<name>.running_var`.
pub struct BatchNormNhwc {
    weight: Tensor,
    bias: Tensor,
    running: Mutex<(Tensor, Tensor)>,
}

/// Momentum of the running statistics.
const BN_MOMENTUM: f64 = 0.1;
/// BatchNorm's epsilon, as the fused op's.
const BN_EPS: f64 = llarva_kernels::conv::BN_EPS as f64;

impl BatchNormNhwc {
    /// BatchNorm over `c` channels: weight 1, bias 0, running mean 0 and variance 1.
    ///
    /// # Errors
    /// As the weights' creation.
    pub fn new(vb: VarBuilder, c: usize) -> candle_core::Result<Self> {
        let dev = vb.device().clone();
        Ok(Self {
            weight: vb.get_with_hints(c, "weight", candle_nn::Init::Const(1.0))?,
            bias: vb.get_with_hints(c, "bias", candle_nn::Init::Const(0.0))?,
            running: Mutex::new((
                Tensor::zeros(c, DType::F32, &dev)?,
                Tensor::ones(c, DType::F32, &dev)?,
            )),
        })
    }

    /// A BatchNorm of `weight` and `bias` (`[weight, bias]`, as [`BatchNormNhwc::affine`]
    /// gives them) with these running statistics.
    pub fn from_parts([weight, bias]: [Tensor; 2], mean: Tensor, var: Tensor) -> Self {
        Self {
            weight,
            bias,
            running: Mutex::new((mean, var)),
        }
    }

    /// The weight and the bias.
    pub fn affine(&self) -> [&Tensor; 2] {
        [&self.weight, &self.bias]
    }

    /// The running statistics as vectors (for the fused ops).
    pub fn running_values(&self) -> candle_core::Result<(Vec<f32>, Vec<f32>)> {
        let running = self.running();
        Ok((running.0.to_vec1()?, running.1.to_vec1()?))
    }

    /// The running statistics' update by a batch's mean and biased variance, as vectors.
    pub fn update_running_from(&self, mean: Vec<f32>, var: Vec<f32>) -> candle_core::Result<()> {
        let (dev, c) = (self.weight.device(), mean.len());
        self.update_running(
            &Tensor::from_vec(mean, c, dev)?,
            &Tensor::from_vec(var, c, dev)?,
        )
    }

    /// The running mean and variance (updated by every training-mode forward).
    pub fn running(&self) -> MutexGuard<'_, (Tensor, Tensor)> {
        // A poisoned lock only means a panic mid-update elsewhere; the pair is still whole.
        self.running.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// Normalises by the batch's statistics (`train`, which also updates the running ones) or
    /// by the running ones.
    ///
    /// # Errors
    /// A shape that does not fit.
    pub fn forward(&self, x: &Tensor, train: bool) -> candle_core::Result<Tensor> {
        let shape = x.dims().to_vec();
        let c = shape[3];
        let flat = x.reshape(((), c))?;
        let normed = if train {
            let mean = flat.mean_keepdim(0)?;
            let centred = flat.broadcast_sub(&mean)?;
            let var = centred.sqr()?.mean_keepdim(0)?;
            self.update_running(&mean.detach().squeeze(0)?, &var.detach().squeeze(0)?)?;
            centred.broadcast_div(&(var + BN_EPS)?.sqrt()?)?
        } else {
            let running = self.running();
            flat.broadcast_sub(&running.0)?
                .broadcast_div(&(&running.1 + BN_EPS)?.sqrt()?)?
        };
        normed
            .broadcast_mul(&self.weight)?
            .broadcast_add(&self.bias)?
            .reshape(shape)
    }

    /// The running statistics' update by a batch's mean and biased variance.
    fn update_running(&self, mean: &Tensor, var: &Tensor) -> candle_core::Result<()> {
        let mut running = self.running();
        let m = ((&running.0 * (1.0 - BN_MOMENTUM))? + (mean * BN_MOMENTUM)?)?;
        let v = ((&running.1 * (1.0 - BN_MOMENTUM))? + (var * BN_MOMENTUM)?)?;
        *running = (m, v);
        Ok(())
    }

    /// BatchNorm, ReLU and, with `film` `(b, 2c)` (each image's scale minus one, then its
    /// shift), FiLM: `relu(bn(x)) * (1 + scale) + shift`. `fused` runs llarva-kernels'
    /// [`batch_norm_relu`] (one op each way), otherwise plain candle ops (the reference).
    ///
    /// # Errors
    /// A shape that does not fit.
    pub fn forward_relu(
        &self,
        x: &Tensor,
        train: bool,
        film: Option<&Tensor>,
        fused: bool,
    ) -> candle_core::Result<Tensor> {
        if !fused {
            let y = self.forward(x, train)?.relu()?;
            return match film {
                Some(f) => {
                    let (b, c) = f.dims2()?;
                    let gamma = (f.narrow(1, 0, c / 2)?.reshape((b, 1, 1, c / 2))? + 1.0)?;
                    let beta = f.narrow(1, c / 2, c / 2)?.reshape((b, 1, 1, c / 2))?;
                    y.broadcast_mul(&gamma)?.broadcast_add(&beta)
                }
                None => Ok(y),
            };
        }
        let wb = Tensor::cat(&[&self.weight, &self.bias], 0)?;
        if train {
            let (y, stats) = batch_norm_relu(x, &wb, film, BnStatistics::Batch)?;
            if let Some((mean, var)) = stats {
                self.update_running_from(mean, var)?;
            }
            Ok(y)
        } else {
            let (mean, var) = self.running_values()?;
            let stats = BnStatistics::Running {
                mean: &mean,
                var: &var,
            };
            Ok(batch_norm_relu(x, &wb, film, stats)?.0)
        }
    }
}
