//! The convolutional vision tower ([`ConvTower`]): the image, with two coordinate channels,
//! through stages that each halve it (a 3 x 3 convolution of stride 2 and one of stride 1, each
//! with BatchNorm and ReLU), to one image token per cell of the last map. At 128 x 128 with
//! three stages that is 16 x 16 tokens of 8 x 8 pixels, fine enough for the decoder's
//! pointing head to name a cell that holds a small object, and with a cell's own feature
//! saying what is in it: the tower a keyframe model reads (the keyframe U-Net's trunk without
//! its FiLM and its colour channels).
//!
//! It runs on llarva-kernels' fused convolution and BatchNorm ops, channels-last. The
//! BatchNorms normalise by the batch's statistics while the model trains and by their running
//! statistics otherwise; those are saved beside the weights (`<name>.running_mean`,
//! `<name>.running_var`) and are never trained ([`is_running_statistic`]).
use std::collections::BTreeMap;

use candle_core::{DType, Result, Tensor};
use candle_nn::VarBuilder;
use llarva_kernels::conv::conv3x3;
use llarva_nn::BatchNormNhwc;
use serde::{Deserialize, Serialize};

/// The convolutional tower's settings ([`crate::LlarvaConfig::conv_tower`]).
///
/// ```
/// let tower = llarva_model::ConvTowerConfig::default();
/// assert_eq!(tower.channels, [32, 64, 128]);
/// assert_eq!(tower.tokens_per_side(128), 16);
/// ```
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct ConvTowerConfig {
    /// Channels of each stage; each stage halves the image, and the last one's channels are
    /// the width of an image token before the projector.
    pub channels: Vec<usize>,
    /// Whether two coordinate channels (x and y from -1 to 1) join the three colour channels,
    /// so that a token's feature knows where in the image it is.
    #[serde(default = "yes")]
    pub coordinates: bool,
}

fn yes() -> bool {
    true
}

impl Default for ConvTowerConfig {
    fn default() -> Self {
        ConvTowerConfig {
            channels: vec![32, 64, 128],
            coordinates: true,
        }
    }
}

impl ConvTowerConfig {
    /// Image tokens per side for an `image_size` image (one per cell of the last map).
    pub fn tokens_per_side(&self, image_size: usize) -> usize {
        image_size
            .checked_shr(self.channels.len() as u32)
            .unwrap_or(0)
    }

    /// The width of an image token (the last stage's channels).
    pub fn width(&self) -> usize {
        self.channels.last().copied().unwrap_or(0)
    }

    /// Checks the tower fits an `image_size` image.
    ///
    /// # Errors
    /// A message naming the field at fault.
    pub fn check(&self, image_size: usize) -> std::result::Result<(), String> {
        if self.channels.is_empty() || self.channels.contains(&0) {
            return Err(format!(
                "conv_tower.channels {:?} must name at least one stage, each with channels",
                self.channels
            ));
        }
        let stride = 1usize.checked_shl(self.channels.len() as u32).unwrap_or(0);
        if stride == 0 || !image_size.is_multiple_of(stride) || image_size < stride {
            return Err(format!(
                "vision_config.image_size {image_size} is not a multiple of 2^{} (one halving \
                 per conv_tower.channels entry)",
                self.channels.len()
            ));
        }
        Ok(())
    }
}

/// Whether a weight name is a BatchNorm's running statistic, which training never changes
/// by gradient.
pub fn is_running_statistic(name: &str) -> bool {
    name.ends_with(".running_mean") || name.ends_with(".running_var")
}

/// One convolution and its BatchNorm (ReLU after).
struct ConvNorm {
    weight: Tensor,
    bias: Tensor,
    stride: usize,
    norm: BatchNormNhwc,
    /// The norm's weight path, for its running statistics.
    name: String,
}

/// The convolutional vision tower: the image with two coordinate channels, through stages that
/// each halve it (a 3 x 3 convolution of stride 2 and one of stride 1, each with BatchNorm and
/// ReLU, on llarva-kernels' fused ops), to one image token per cell of the last map. The
/// BatchNorms normalise by the batch's statistics in training and by their running statistics
/// otherwise; those are saved beside the weights and never trained.
pub struct ConvTower {
    layers: Vec<ConvNorm>,
    config: ConvTowerConfig,
    image_size: usize,
}

impl std::fmt::Debug for ConvTower {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ConvTower")
            .field("config", &self.config)
            .field("image_size", &self.image_size)
            .finish_non_exhaustive()
    }
}

impl Clone for ConvTower {
    fn clone(&self) -> Self {
        // The running statistics are copied, so the clone's training moves only its own.
        let layers = self
            .layers
            .iter()
            .map(|l| {
                let (mean, var) = l.norm.running().clone();
                let norm = BatchNormNhwc::from_parts(l.norm.affine().map(Tensor::clone), mean, var);
                ConvNorm {
                    weight: l.weight.clone(),
                    bias: l.bias.clone(),
                    stride: l.stride,
                    norm,
                    name: l.name.clone(),
                }
            })
            .collect();
        ConvTower {
            layers,
            config: self.config.clone(),
            image_size: self.image_size,
        }
    }
}

impl ConvTower {
    /// Reads the tower at `vb` (`vision_tower` in a checkpoint; `conv.{stage}.{0,1}.weight`,
    /// `.bias` and `.norm.*`), with `prefix` the weight path of `vb` for the running
    /// statistics' names.
    ///
    /// # Errors
    /// A missing or misshapen weight; a tower that does not fit `image_size`.
    pub fn new(
        config: &ConvTowerConfig,
        image_size: usize,
        vb: VarBuilder,
        prefix: &str,
    ) -> Result<ConvTower> {
        config.check(image_size).map_err(candle_core::Error::msg)?;
        let mut c_in = if config.coordinates { 5 } else { 3 };
        let mut layers = Vec::with_capacity(2 * config.channels.len());
        for (stage, &c_out) in config.channels.iter().enumerate() {
            for (k, stride) in [(0, 2), (1, 1)] {
                let at = vb.pp("conv").pp(stage).pp(k);
                let stdev = (2.0 / (9 * c_in) as f64).sqrt();
                let weight = at.get_with_hints(
                    (c_out, 9 * c_in),
                    "weight",
                    candle_nn::Init::Randn { mean: 0.0, stdev },
                )?;
                let bias = at.get_with_hints(c_out, "bias", candle_nn::Init::Const(0.0))?;
                let nb = at.pp("norm");
                let norm = BatchNormNhwc::new(nb.clone(), c_out)?;
                let mean = nb
                    .get_with_hints(c_out, "running_mean", candle_nn::Init::Const(0.0))?
                    .to_dtype(DType::F32)?;
                let var = nb
                    .get_with_hints(c_out, "running_var", candle_nn::Init::Const(1.0))?
                    .to_dtype(DType::F32)?;
                *norm.running() = (mean.detach(), var.detach());
                layers.push(ConvNorm {
                    weight: weight.to_dtype(DType::F32)?,
                    bias: bias.to_dtype(DType::F32)?,
                    stride,
                    norm,
                    name: format!("{prefix}.conv.{stage}.{k}.norm"),
                });
                c_in = c_out;
            }
        }
        Ok(ConvTower {
            layers,
            config: config.clone(),
            image_size,
        })
    }

    /// Image tokens of `images` (`batch x 3 x size x size`, normalised): `batch x tokens x
    /// width`, row-major over the last map. `train` normalises by the batch's statistics and
    /// moves the running ones; otherwise the running ones normalise.
    ///
    /// # Errors
    /// Images of another size.
    pub fn forward(&self, images: &Tensor, train: bool) -> Result<Tensor> {
        let (b, c, h, w) = images.dims4()?;
        let s = self.image_size;
        if c != 3 || h != s || w != s {
            candle_core::bail!("the convolutional tower expects 3x{s}x{s} images, got {c}x{h}x{w}");
        }
        let mut x = images.permute((0, 2, 3, 1))?.contiguous()?;
        if self.config.coordinates {
            let coords = coordinate_channels(s, images.device())?.repeat((b, 1, 1, 1))?;
            x = Tensor::cat(&[&x, &coords], 3)?;
        }
        for layer in &self.layers {
            let y = conv3x3(&x, &layer.weight, &layer.bias, layer.stride)?;
            x = layer.norm.forward_relu(&y, train, None, true)?;
        }
        let (b, n, m, c) = x.dims4()?;
        x.reshape((b, n * m, c))
    }

    /// The running statistics under their weight names, current values.
    ///
    /// # Errors
    /// Only on backend failure.
    pub fn running_tensors(&self) -> Result<BTreeMap<String, Tensor>> {
        let mut out = BTreeMap::new();
        for layer in &self.layers {
            let (mean, var) = layer.norm.running().clone();
            out.insert(format!("{}.running_mean", layer.name), mean.copy()?);
            out.insert(format!("{}.running_var", layer.name), var.copy()?);
        }
        Ok(out)
    }

    /// Sets the running statistics from `tensors` (under the names of
    /// [`ConvTower::running_tensors`]), as a checkpoint or another model holds them; returns
    /// how many norms were set.
    ///
    /// # Errors
    /// A statistic of another width.
    pub fn load_running(&self, tensors: &BTreeMap<String, Tensor>) -> Result<usize> {
        let mut set = 0;
        for layer in &self.layers {
            let get = |what: &str| tensors.get(&format!("{}.{what}", layer.name));
            if let (Some(mean), Some(var)) = (get("running_mean"), get("running_var")) {
                let c = layer.bias.dim(0)?;
                if mean.dims() != [c] || var.dims() != [c] {
                    candle_core::bail!("{}'s running statistics are not {c} wide", layer.name);
                }
                *layer.norm.running() = (mean.to_dtype(DType::F32)?, var.to_dtype(DType::F32)?);
                set += 1;
            }
        }
        Ok(set)
    }

    /// The tower's settings.
    pub fn config(&self) -> &ConvTowerConfig {
        &self.config
    }
}

/// The x and y coordinate channels of an `s x s` image, from -1 to 1 at the pixel centres:
/// `1 x s x s x 2`.
fn coordinate_channels(s: usize, device: &candle_core::Device) -> Result<Tensor> {
    let at = |i: usize| ((2 * i + 1) as f32 / s as f32) - 1.0;
    let mut values = Vec::with_capacity(2 * s * s);
    for y in 0..s {
        for x in 0..s {
            values.extend([at(x), at(y)]);
        }
    }
    Tensor::from_vec(values, (1, s, s, 2), device)
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;
    use llarva_nn::ParamStore;

    #[test]
    fn sixteen_by_sixteen_tokens_from_a_128_pixel_image_and_their_gradients() -> Result<()> {
        let store = ParamStore::random(3, true);
        let vb = store.var_builder(&Device::Cpu);
        let config = ConvTowerConfig {
            channels: vec![4, 8, 8],
            coordinates: true,
        };
        let tower = ConvTower::new(&config, 32, vb.pp("vision_tower"), "vision_tower")?;
        let images = Tensor::randn(0f32, 1.0, (2, 3, 32, 32), &Device::Cpu)?;
        let tokens = tower.forward(&images, true)?;
        assert_eq!(tokens.dims(), [2, 16, 8]);
        let grads = tokens.sqr()?.sum_all()?.backward()?;
        let vars = store.named_vars();
        let mut trained = 0;
        for (name, var) in &vars {
            if is_running_statistic(name) {
                continue;
            }
            let g = grads
                .get(var.as_tensor())
                .unwrap_or_else(|| panic!("{name} has no gradient"));
            assert!(g.abs()?.sum_all()?.to_scalar::<f32>()? > 0.0, "{name}");
            trained += 1;
        }
        // Six convolutions with a weight and a bias, six norms with a weight and a bias.
        assert_eq!(trained, 24);
        // Training moved the running statistics; they are saved under the norms' names.
        let running = tower.running_tensors()?;
        assert_eq!(running.len(), 12);
        let mean = &running["vision_tower.conv.0.0.norm.running_mean"];
        assert!(mean.abs()?.sum_all()?.to_scalar::<f32>()? > 0.0);
        // Evaluation normalises by them: another batch's tokens do not change a first image's.
        let first = images.narrow(0, 0, 1)?;
        let alone = tower.forward(&first, false)?;
        let with_other = tower.forward(&Tensor::cat(&[&first, &first.neg()?], 0)?, false)?;
        let diff = (alone - with_other.narrow(0, 0, 1)?)?.abs()?.max_all()?;
        assert!(diff.to_scalar::<f32>()? < 1e-5);
        Ok(())
    }
}
