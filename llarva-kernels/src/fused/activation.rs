//! The MLP activations (SiLU, quick GELU, GELU) and Llama's SwiGLU gate as elementwise ops with
//! their backward passes ([`activation`], [`swiglu`]), split over the rayon pool when large.
use candle_core::{CpuStorage, CustomOp1, CustomOp2, CustomOp3, Layout, Result, Shape, Tensor};

use crate::softmax::f32_slice;
use crate::Activation;

/// Inputs up to this many elements run on the calling thread; larger ones are split over the
/// rayon pool (the one candle's matmuls use).
const SMALL_ELEMENTWISE: usize = 1 << 15;

/// Elements per task of a parallel elementwise loop.
const ELEMENTWISE_CHUNK: usize = 1 << 14;

/// `f(i, out)` over `out` in chunks, in parallel when large: `i` is the chunk's first index.
fn for_chunks(out: &mut [f32], f: impl Fn(usize, &mut [f32]) + Sync) {
    use rayon::prelude::*;
    if out.len() <= SMALL_ELEMENTWISE {
        f(0, out);
    } else {
        out.par_chunks_mut(ELEMENTWISE_CHUNK)
            .enumerate()
            .for_each(|(c, chunk)| f(c * ELEMENTWISE_CHUNK, chunk));
    }
}

/// [`for_chunks`] over two outputs of equal length at once, chunk by chunk.
fn for_chunk_pairs(a: &mut [f32], b: &mut [f32], f: impl Fn(usize, &mut [f32], &mut [f32]) + Sync) {
    use rayon::prelude::*;
    if a.len() <= SMALL_ELEMENTWISE {
        f(0, a, b);
    } else {
        a.par_chunks_mut(ELEMENTWISE_CHUNK)
            .zip(b.par_chunks_mut(ELEMENTWISE_CHUNK))
            .enumerate()
            .for_each(|(c, (ca, cb))| f(c * ELEMENTWISE_CHUNK, ca, cb));
    }
}

fn sigmoid(x: f32) -> f32 {
    1.0 / (1.0 + (-x).exp())
}

/// The standard normal distribution function, `P(Z <= x)`.
fn normal_cdf(x: f32) -> f32 {
    0.5 * (1.0 + candle_core::cpu::erf::erf_f32(x * std::f32::consts::FRAC_1_SQRT_2))
}

/// `act` at `x`.
pub fn activate(act: Activation, x: f32) -> f32 {
    match act {
        Activation::Silu => x * sigmoid(x),
        Activation::QuickGelu => x * sigmoid(1.702 * x),
        Activation::Gelu => x * normal_cdf(x),
    }
}

/// The derivative of `act` at `x`.
fn slope(act: Activation, x: f32) -> f32 {
    match act {
        Activation::Silu => {
            let s = sigmoid(x);
            s * (1.0 + x * (1.0 - s))
        }
        Activation::QuickGelu => {
            let s = sigmoid(1.702 * x);
            s * (1.0 + 1.702 * x * (1.0 - s))
        }
        Activation::Gelu => {
            let pdf = (-0.5 * x * x).exp()
                * (0.5 * std::f32::consts::FRAC_2_SQRT_PI * std::f32::consts::FRAC_1_SQRT_2);
            normal_cdf(x) + x * pdf
        }
    }
}

/// `act(x)` elementwise as one op with a backward pass: one pass over `x` forward, one over
/// `x` and the gradient backward (candle's `silu`, `gelu_erf` and the sigmoid built from plain
/// ops make several of each).
///
/// ```
/// use candle_core::{Device, Tensor};
/// use llarva_kernels::Activation;
/// let x = Tensor::new(&[-1f32, 0.0, 2.0], &Device::Cpu)?;
/// let fused = llarva_kernels::fused::activation(&x, Activation::Silu)?.to_vec1::<f32>()?;
/// let plain = x.silu()?.to_vec1::<f32>()?;
/// assert!(fused.iter().zip(&plain).all(|(a, b)| (a - b).abs() < 1e-6));
/// # Ok::<(), candle_core::Error>(())
/// ```
///
/// # Errors
/// When the input is not f32.
pub fn activation(x: &Tensor, act: Activation) -> Result<Tensor> {
    x.contiguous()?.apply_op1(ActivationOp { act })
}

#[derive(Debug, Clone, Copy)]
struct ActivationOp {
    act: Activation,
}

impl CustomOp1 for ActivationOp {
    fn name(&self) -> &'static str {
        "fused-activation"
    }

    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> Result<(CpuStorage, Shape)> {
        let x = f32_slice(storage, layout, self.name())?;
        let mut y = vec![0f32; x.len()];
        for_chunks(&mut y, |at, ys| {
            for (y, &x) in ys.iter_mut().zip(&x[at..]) {
                *y = activate(self.act, x);
            }
        });
        Ok((CpuStorage::F32(y), layout.shape().clone()))
    }

    fn bwd(&self, x: &Tensor, _res: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        Ok(Some(x.apply_op2_no_bwd(
            &grad.contiguous()?,
            &ActivationBackward { act: self.act },
        )?))
    }
}

/// `(x, dy)` to `dx`.
#[derive(Debug, Clone, Copy)]
struct ActivationBackward {
    act: Activation,
}

impl CustomOp2 for ActivationBackward {
    fn name(&self) -> &'static str {
        "fused-activation-backward"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let x = f32_slice(s1, l1, self.name())?;
        let dy = f32_slice(s2, l2, self.name())?;
        if dy.len() != x.len() {
            candle_core::bail!("{}: gradient of {} for {}", self.name(), dy.len(), x.len());
        }
        let mut dx = vec![0f32; x.len()];
        for_chunks(&mut dx, |at, out| {
            for ((d, &x), &g) in out.iter_mut().zip(&x[at..]).zip(&dy[at..]) {
                *d = g * slope(self.act, x);
            }
        });
        Ok((CpuStorage::F32(dx), l1.shape().clone()))
    }
}

/// Llama's gated MLP activation, `silu(gate) * up`, as one op with a backward pass for both
/// inputs (three plain ops forward, about a dozen backward).
///
/// ```
/// use candle_core::{Device, Tensor};
/// let gate = Tensor::new(&[[-1f32, 0.5, 2.0]], &Device::Cpu)?;
/// let up = Tensor::new(&[[3f32, -2.0, 0.25]], &Device::Cpu)?;
/// let fused = llarva_kernels::fused::swiglu(&gate, &up)?.to_vec2::<f32>()?;
/// let plain = (gate.silu()? * &up)?.to_vec2::<f32>()?;
/// assert!(fused[0].iter().zip(&plain[0]).all(|(a, b)| (a - b).abs() < 1e-6));
/// # Ok::<(), candle_core::Error>(())
/// ```
///
/// # Errors
/// When the inputs are not f32 or their shapes differ.
pub fn swiglu(gate: &Tensor, up: &Tensor) -> Result<Tensor> {
    if gate.dims() != up.dims() {
        candle_core::bail!(
            "swiglu: gate {:?} and up {:?} differ",
            gate.dims(),
            up.dims()
        );
    }
    gate.contiguous()?.apply_op2(&up.contiguous()?, SwigluOp)
}

#[derive(Debug, Clone, Copy)]
struct SwigluOp;

impl CustomOp2 for SwigluOp {
    fn name(&self) -> &'static str {
        "fused-swiglu"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let g = f32_slice(s1, l1, self.name())?;
        let u = f32_slice(s2, l2, self.name())?;
        let mut y = vec![0f32; g.len()];
        for_chunks(&mut y, |at, ys| {
            for ((y, &g), &u) in ys.iter_mut().zip(&g[at..]).zip(&u[at..]) {
                *y = g * sigmoid(g) * u;
            }
        });
        Ok((CpuStorage::F32(y), l1.shape().clone()))
    }

    fn bwd(
        &self,
        gate: &Tensor,
        up: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let n = gate.elem_count();
        let packed = gate.apply_op3_no_bwd(up, &grad.contiguous()?, &SwigluBackward)?;
        let dgate = packed.narrow(0, 0, n)?.reshape(gate.shape())?;
        let dup = packed.narrow(0, n, n)?.reshape(up.shape())?;
        Ok((Some(dgate), Some(dup)))
    }
}

/// `(gate, up, dy)` to `[dgate, dup]` (both flattened) in one buffer.
#[derive(Debug, Clone, Copy)]
struct SwigluBackward;

impl CustomOp3 for SwigluBackward {
    fn name(&self) -> &'static str {
        "fused-swiglu-backward"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let g = f32_slice(s1, l1, self.name())?;
        let u = f32_slice(s2, l2, self.name())?;
        let dy = f32_slice(s3, l3, self.name())?;
        let n = g.len();
        if u.len() != n || dy.len() != n {
            candle_core::bail!(
                "{}: inputs of {n}, {} and {}",
                self.name(),
                u.len(),
                dy.len()
            );
        }
        let mut out = vec![0f32; 2 * n];
        let (dg, du) = out.split_at_mut(n);
        // One sigmoid per element for both gradients.
        for_chunk_pairs(dg, du, |at, dgs, dus| {
            for ((dg, du), ((&g, &u), &dy)) in dgs
                .iter_mut()
                .zip(dus.iter_mut())
                .zip(g[at..].iter().zip(&u[at..]).zip(&dy[at..]))
            {
                let s = sigmoid(g);
                *dg = dy * u * s * (1.0 + g * (1.0 - s));
                *du = dy * g * s;
            }
        });
        Ok((CpuStorage::F32(out), Shape::from(2 * n)))
    }
}
