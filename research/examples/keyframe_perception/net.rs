//! The network of the keyframe perception probe: a small U-Net over 4 x 4 patches with FiLM,
//! whose convolutions and BatchNorm are built from plain candle ops (see the probe's header for
//! why), writing a 64 x 64 heat map and a 64 x 64 depth map. The shipped keyframe model
//! (`llarva_keyframe::KeyframeNet`) is this network with a yaw map and hold and gripper heads.

use super::*;
// The layers are the library's (`llarva_keyframe::layers`): the shifted-view 3 x 3
// convolution, BatchNorm from plain ops, the block, the 1 x 1 convolution and the upsampling,
// which `KeyframeNet` grew out of this probe with.
pub(crate) use llarva_keyframe::layers::{
    pointwise, upsample2 as up2, BatchNormNhwc as Bn, ConvBlock as Block, ConvKernels,
};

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
        let h32 = film(
            self.e2.forward(&h, train, None, ConvKernels::Layers)?,
            FILM[1],
        )?;
        let h16 = film(
            self.d2.forward(&h32, train, None, ConvKernels::Layers)?,
            FILM[2],
        )?;
        let h8 = self.d3.forward(&h16, train, None, ConvKernels::Layers)?;
        let h8 = film(
            self.d4.forward(&h8, train, None, ConvKernels::Layers)?,
            FILM[3],
        )?;
        let u = self
            .u16
            .forward(&(up2(&h8)? + &h16)?, train, None, ConvKernels::Layers)?;
        let u = film(
            self.u32
                .forward(&(up2(&u)? + &h32)?, train, None, ConvKernels::Layers)?,
            FILM[4],
        )?;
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
