//! The layers of the [`KeyframeNet`](super::KeyframeNet), on channels-last tensors
//! `(batch, height, width, channels)`: each runs either llarva-kernels' fused ops
//! ([`ConvKernels::Fused`], the default: one op with its own backward pass per convolution,
//! per BatchNorm + ReLU + FiLM and per upsampling with its skip sum) or the same maths from
//! plain candle ops ([`ConvKernels::Reference`], which the fused path is tested against).
//!
//! The reference path:
//! candle's `conv2d` has a backward pass, but on the CPU it goes through `conv_transpose2d`
//! and a convolution whose kernel is the whole gradient map: ten times the forward's time at
//! these sizes (3.5 s against 0.32 s for a batch of 8). Nine shifted views, one concatenation
//! and one matrix product compute the same 3 x 3 convolution, and all of them are
//! differentiable and fast. BatchNormNhwc is plain ops for the same reason.

use candle_core::{DType, Module, Tensor};
use candle_nn::{linear, Linear, VarBuilder};
use llarva_kernels::conv::{conv3x3, upsample2_add};
pub use llarva_nn::BatchNormNhwc;

/// Which implementation the layers run. Both are differentiable and give the same values to
/// float rounding.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum ConvKernels {
    /// The whole trunk (embedding, blocks, head) as llarva-kernels' one op
    /// ([`llarva_kernels::conv::keyframe_unet`]).
    #[default]
    Fused,
    /// llarva-kernels' fused op per layer ([`llarva_kernels::conv::conv3x3`],
    /// [`batch_norm_relu`](llarva_kernels::conv::batch_norm_relu), [`upsample2_add`]), joined by candle's autograd.
    Layers,
    /// Plain candle ops: nine shifted views and a Linear, BatchNorm as elementwise ops.
    Reference,
}

/// A 3 x 3 convolution with padding 1 and stride 1 or 2, as a matrix product over the nine
/// shifted views of its input.
pub struct Conv3x3 {
    lin: Linear,
    stride: usize,
    cout: usize,
}

impl Conv3x3 {
    /// A convolution from `cin` to `cout` channels, weights from `vb` (one Linear of
    /// `9 cin` inputs, ordered (dy, dx, channel)).
    ///
    /// # Errors
    /// As the weights' creation.
    pub fn new(
        vb: VarBuilder,
        cin: usize,
        cout: usize,
        stride: usize,
    ) -> candle_core::Result<Self> {
        Ok(Self {
            lin: linear(9 * cin, cout, vb)?,
            stride,
            cout,
        })
    }

    /// `(b, h, w, cin)` to `(b, h / stride, w / stride, cout)`.
    ///
    /// # Errors
    /// A shape that does not fit.
    pub fn forward(&self, x: &Tensor, kernels: ConvKernels) -> candle_core::Result<Tensor> {
        if kernels != ConvKernels::Reference {
            let bias = match self.lin.bias() {
                Some(b) => b.clone(),
                None => Tensor::zeros(self.cout, DType::F32, x.device())?,
            };
            return conv3x3(x, self.lin.weight(), &bias, self.stride);
        }
        let (b, h, w, c) = x.dims4()?;
        let p = x.pad_with_zeros(1, 1, 1)?.pad_with_zeros(2, 1, 1)?;
        let (oh, ow) = (h / self.stride, w / self.stride);
        let mut cols = Vec::with_capacity(9);
        if self.stride == 1 {
            for dy in 0..3 {
                for dx in 0..3 {
                    cols.push(p.narrow(1, dy, h)?.narrow(2, dx, w)?.contiguous()?);
                }
            }
        } else {
            // Row 2i + dy of the padded input is row (i + dy / 2, dy % 2) of its row pairs.
            let q = p.reshape((b, (h + 2) / 2, 2, (w + 2) / 2, 2, c))?;
            for dy in 0..3 {
                for dx in 0..3 {
                    cols.push(
                        q.narrow(1, dy / 2, oh)?
                            .narrow(2, dy % 2, 1)?
                            .narrow(3, dx / 2, ow)?
                            .narrow(4, dx % 2, 1)?
                            .reshape((b, oh, ow, c))?,
                    );
                }
            }
        }
        let cols = Tensor::cat(&cols, 3)?.reshape((b * oh * ow, 9 * c))?;
        self.lin.forward(&cols)?.reshape((b, oh, ow, self.cout))
    }
}

/// Convolution 3 x 3, BatchNormNhwc, ReLU.
pub struct ConvBlock {
    conv: Conv3x3,
    bn: BatchNormNhwc,
}

impl ConvBlock {
    /// The block's BatchNorm.
    pub fn batch_norm(&self) -> &BatchNormNhwc {
        &self.bn
    }

    /// The convolution's weight `(cout, 9 cin)` and bias and the BatchNorm's weight and bias,
    /// flattened, in the order of [`llarva_kernels::conv::UnetDims::sizes`].
    pub(crate) fn parameters(&self) -> candle_core::Result<Vec<Tensor>> {
        let lin = &self.conv.lin;
        let bias = match lin.bias() {
            Some(b) => b.clone(),
            None => Tensor::zeros(self.conv.cout, DType::F32, lin.weight().device())?,
        };
        let [w, b] = self.bn.affine();
        Ok(vec![
            lin.weight().flatten_all()?,
            bias,
            w.clone(),
            b.clone(),
        ])
    }

    /// A block from `cin` to `cout` channels (`conv.*` and `bn.*` under `vb`).
    ///
    /// # Errors
    /// As the weights' creation.
    pub fn new(
        vb: VarBuilder,
        cin: usize,
        cout: usize,
        stride: usize,
    ) -> candle_core::Result<Self> {
        Ok(Self {
            conv: Conv3x3::new(vb.pp("conv"), cin, cout, stride)?,
            bn: BatchNormNhwc::new(vb.pp("bn"), cout)?,
        })
    }

    /// Convolution, BatchNorm (batch statistics when `train`), ReLU and, with `film`, FiLM
    /// (as [`BatchNormNhwc::forward_relu`]).
    ///
    /// # Errors
    /// A shape that does not fit.
    pub fn forward(
        &self,
        x: &Tensor,
        train: bool,
        film: Option<&Tensor>,
        kernels: ConvKernels,
    ) -> candle_core::Result<Tensor> {
        self.bn.forward_relu(
            &self.conv.forward(x, kernels)?,
            train,
            film,
            kernels != ConvKernels::Reference,
        )
    }
}

/// A 1 x 1 convolution: `lin` applied to every pixel.
///
/// # Errors
/// A shape that does not fit.
pub fn pointwise(lin: &Linear, x: &Tensor) -> candle_core::Result<Tensor> {
    let (b, h, w, c) = x.dims4()?;
    let y = lin.forward(&x.reshape((b * h * w, c))?)?;
    let cout = y.dim(1)?;
    y.reshape((b, h, w, cout))
}

/// Nearest-neighbour upsampling of `x` by 2 plus `skip` (the U-Net's skip sum).
///
/// # Errors
/// Shapes that do not fit.
pub fn upsample2_plus(
    x: &Tensor,
    skip: &Tensor,
    kernels: ConvKernels,
) -> candle_core::Result<Tensor> {
    match kernels {
        ConvKernels::Reference => upsample2(x)? + skip,
        ConvKernels::Fused | ConvKernels::Layers => upsample2_add(x, skip),
    }
}

/// Nearest-neighbour upsampling by 2.
///
/// # Errors
/// A tensor that is not 4-D.
pub fn upsample2(x: &Tensor) -> candle_core::Result<Tensor> {
    let (b, h, w, c) = x.dims4()?;
    x.reshape((b, h, 1, w, 1, c))?
        .broadcast_as((b, h, 2, w, 2, c))?
        .contiguous()?
        .reshape((b, 2 * h, 2 * w, c))
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    #[test]
    fn the_shifted_view_convolution_matches_candles_conv2d() -> candle_core::Result<()> {
        let dev = Device::Cpu;
        let varmap = candle_nn::VarMap::new();
        let vb = VarBuilder::from_varmap(&varmap, DType::F32, &dev);
        let (cin, cout) = (3, 5);
        for stride in [1, 2] {
            let conv = Conv3x3::new(vb.pp(format!("s{stride}")), cin, cout, stride)?;
            let x = Tensor::randn(0f32, 1.0, (2, 8, 8, cin), &dev)?;
            let ours = conv.forward(&x, ConvKernels::Reference)?;
            // The linear's weight (cout, 9 cin) is ordered (dy, dx, c): as a conv kernel
            // (cout, cin, 3, 3).
            let kernel = conv
                .lin
                .weight()
                .reshape((cout, 3, 3, cin))?
                .permute((0, 3, 1, 2))?
                .contiguous()?;
            let bias = conv.lin.bias().cloned();
            let nchw = x.permute((0, 3, 1, 2))?.contiguous()?;
            let mut theirs = nchw.conv2d(&kernel, 1, stride, 1, 1)?;
            if let Some(bias) = bias {
                theirs = theirs.broadcast_add(&bias.reshape((1, cout, 1, 1))?)?;
            }
            let theirs = theirs.permute((0, 2, 3, 1))?;
            let diff = (ours - theirs)?.abs()?.max_all()?.to_scalar::<f32>()?;
            assert!(diff < 1e-4, "stride {stride}: {diff}");
        }
        Ok(())
    }

    #[test]
    fn upsampling_repeats_each_cell_in_a_two_by_two_block() -> candle_core::Result<()> {
        let x = Tensor::arange(0f32, 4.0, &Device::Cpu)?.reshape((1, 2, 2, 1))?;
        let y: Vec<f32> = upsample2(&x)?.flatten_all()?.to_vec1()?;
        assert_eq!(
            y,
            [0., 0., 1., 1., 0., 0., 1., 1., 2., 2., 3., 3., 2., 2., 3., 3.]
        );
        Ok(())
    }
}
