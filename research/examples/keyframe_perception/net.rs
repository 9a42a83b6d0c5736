//! The network of the keyframe perception probe: a small U-Net over 4 x 4 patches with FiLM,
//! whose convolutions and BatchNorm are built from plain candle ops (see the probe's header for
//! why), writing a 64 x 64 heat map and a 64 x 64 depth map.

use super::*;
/// A 3x3 convolution (padding 1, stride 1 or 2) on channels-last tensors `(b, h, w, c)`, as
/// nine shifted views concatenated and one matrix product. candle's `conv2d` has a backward
/// pass, but on the CPU it goes through `conv_transpose2d` and a conv whose kernel is the whole
/// gradient map: ten times the forward's time here (3.5 s against 0.32 s for a batch of 8).
/// Narrow, cat and matmul are all differentiable and fast.
pub(crate) struct Conv3 {
    lin: Linear,
    stride: usize,
    cout: usize,
}

impl Conv3 {
    pub(crate) fn new(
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

    pub(crate) fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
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
            // Row 2i + dy of the padded input is (i + dy / 2, dy % 2) of its pairs of rows.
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

/// BatchNorm over the channels of a channels-last tensor, from plain ops.
pub(crate) struct Bn {
    weight: Tensor,
    bias: Tensor,
    running: std::cell::RefCell<(Tensor, Tensor)>,
}

impl Bn {
    pub(crate) fn new(vb: VarBuilder, c: usize) -> candle_core::Result<Self> {
        let dev = vb.device().clone();
        Ok(Self {
            weight: vb.get_with_hints(c, "weight", candle_nn::Init::Const(1.0))?,
            bias: vb.get_with_hints(c, "bias", candle_nn::Init::Const(0.0))?,
            running: std::cell::RefCell::new((
                Tensor::zeros(c, DType::F32, &dev)?,
                Tensor::ones(c, DType::F32, &dev)?,
            )),
        })
    }

    pub(crate) fn forward(&self, x: &Tensor, train: bool) -> candle_core::Result<Tensor> {
        let shape = x.dims().to_vec();
        let c = shape[3];
        let flat = x.reshape(((), c))?;
        let normed = if train {
            let mean = flat.mean_keepdim(0)?;
            let centred = flat.broadcast_sub(&mean)?;
            let var = centred.sqr()?.mean_keepdim(0)?;
            let mut running = self.running.borrow_mut();
            let m = ((&running.0 * 0.9)? + (mean.detach().squeeze(0)? * 0.1)?)?;
            let v = ((&running.1 * 0.9)? + (var.detach().squeeze(0)? * 0.1)?)?;
            *running = (m, v);
            centred.broadcast_div(&(var + 1e-5)?.sqrt()?)?
        } else {
            let running = self.running.borrow();
            flat.broadcast_sub(&running.0)?
                .broadcast_div(&(&running.1 + 1e-5)?.sqrt()?)?
        };
        normed
            .broadcast_mul(&self.weight)?
            .broadcast_add(&self.bias)?
            .reshape(shape)
    }
}

/// Conv 3x3, BatchNorm, ReLU.
pub(crate) struct Block {
    conv: Conv3,
    bn: Bn,
}

impl Block {
    pub(crate) fn new(
        vb: VarBuilder,
        cin: usize,
        cout: usize,
        stride: usize,
    ) -> candle_core::Result<Self> {
        Ok(Self {
            conv: Conv3::new(vb.pp("conv"), cin, cout, stride)?,
            bn: Bn::new(vb.pp("bn"), cout)?,
        })
    }

    pub(crate) fn forward(&self, x: &Tensor, train: bool) -> candle_core::Result<Tensor> {
        self.bn.forward(&self.conv.forward(x)?, train)?.relu()
    }
}

/// A 1x1 convolution on a channels-last tensor.
pub(crate) fn pointwise(lin: &Linear, x: &Tensor) -> candle_core::Result<Tensor> {
    let (b, h, w, c) = x.dims4()?;
    let y = lin.forward(&x.reshape((b * h * w, c))?)?;
    let cout = y.dim(1)?;
    y.reshape((b, h, w, cout))
}

/// Nearest-neighbour upsampling by 2 of a channels-last tensor.
pub(crate) fn up2(x: &Tensor) -> candle_core::Result<Tensor> {
    let (b, h, w, c) = x.dims4()?;
    x.reshape((b, h, 1, w, 1, c))?
        .broadcast_as((b, h, 2, w, 2, c))?
        .contiguous()?
        .reshape((b, 2 * h, 2 * w, c))
}

/// Channels of the FiLM'd blocks, in order.
pub(crate) const FILM: [usize; 5] = [64, 64, 64, 64, 64];
/// The input is cut into 4 x 4 pixel patches (space to depth), so that the network runs at
/// 32 x 32 and the heat map's 2 x 2 sub-cells come out of each cell's features (depth to space).
pub(crate) const PATCH: usize = 4;
pub(crate) const GRID: usize = SIZE / PATCH;

pub(crate) struct Net {
    e1: Linear,
    e1_bn: Bn,
    e2: Block,
    d2: Block,
    d3: Block,
    d4: Block,
    u16: Block,
    u32: Block,
    head: Linear,
    film1: Linear,
    film2: Linear,
}

impl Net {
    pub(crate) fn new(vb: VarBuilder, cin: usize) -> candle_core::Result<Self> {
        let film_out = 2 * FILM.iter().sum::<usize>();
        let sub = MAP / GRID;
        Ok(Self {
            e1: linear(PATCH * PATCH * cin, 64, vb.pp("e1"))?,
            e1_bn: Bn::new(vb.pp("e1_bn"), 64)?,
            e2: Block::new(vb.pp("e2"), 64, 64, 1)?,
            d2: Block::new(vb.pp("d2"), 64, 64, 2)?,
            d3: Block::new(vb.pp("d3"), 64, 64, 2)?,
            d4: Block::new(vb.pp("d4"), 64, 64, 1)?,
            u16: Block::new(vb.pp("u16"), 64, 64, 1)?,
            u32: Block::new(vb.pp("u32"), 64, 64, 1)?,
            head: linear(64, 2 * sub * sub, vb.pp("head"))?,
            film1: linear(COND, 128, vb.pp("film1"))?,
            film2: linear(128, film_out, vb.pp("film2"))?,
        })
    }

    /// Heat-map logits and depth (metres), each `(batch, MAP * MAP)`, from patch features
    /// `(batch, GRID, GRID, PATCH * PATCH * channels)`.
    pub(crate) fn forward(
        &self,
        x: &Tensor,
        cond: &Tensor,
        train: bool,
    ) -> candle_core::Result<(Tensor, Tensor)> {
        let b = x.dim(0)?;
        let f = self.film2.forward(&self.film1.forward(cond)?.relu()?)?;
        let mut offset = 0;
        let mut film = |x: Tensor, c: usize| -> candle_core::Result<Tensor> {
            let gamma = (f.narrow(1, offset, c)?.reshape((b, 1, 1, c))? + 1.0)?;
            let beta = f.narrow(1, offset + c, c)?.reshape((b, 1, 1, c))?;
            offset += 2 * c;
            x.broadcast_mul(&gamma)?.broadcast_add(&beta)
        };
        let h = self
            .e1_bn
            .forward(&pointwise(&self.e1, x)?, train)?
            .relu()?;
        let h = film(h, FILM[0])?;
        let h32 = film(self.e2.forward(&h, train)?, FILM[1])?;
        let h16 = film(self.d2.forward(&h32, train)?, FILM[2])?;
        let h8 = self.d3.forward(&h16, train)?;
        let h8 = film(self.d4.forward(&h8, train)?, FILM[3])?;
        let u = self.u16.forward(&(up2(&h8)? + &h16)?, train)?;
        let u = film(self.u32.forward(&(up2(&u)? + &h32)?, train)?, FILM[4])?;
        let out = pointwise(&self.head, &u)?;
        // Depth to space: cell (i, j)'s sub-cell (a, c) is map cell (sub i + a, sub j + c).
        let sub = MAP / GRID;
        let to_map = |t: Tensor| -> candle_core::Result<Tensor> {
            t.reshape((b, GRID, GRID, sub, sub))?
                .permute((0, 1, 3, 2, 4))?
                .contiguous()?
                .reshape((b, MAP * MAP))
        };
        let logits = to_map(out.narrow(3, 0, sub * sub)?)?;
        let depth = to_map(out.narrow(3, sub * sub, sub * sub)?)?;
        let depth = ((depth * DEPTH_SCALE)? + DEPTH_MID)?;
        Ok((logits, depth))
    }
}
