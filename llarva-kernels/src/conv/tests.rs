//! The fused ops against plain candle ops (values and autograd's gradients) and against
//! finite differences.
use candle_core::{Device, Result, Tensor, Var};

use super::*;

thread_local! {
    /// Each test's own sequence of draws (tests run on threads of their own).
    static DRAWS: std::cell::Cell<u64> = const { std::cell::Cell::new(0) };
}

/// Deterministic values in about [-1.7, 1.7] (candle's CPU generator cannot be seeded, and a
/// random draw that puts a ReLU's kink inside a finite difference's step fails the test).
fn noise(shape: impl Into<candle_core::Shape>, dev: &Device) -> Result<Tensor> {
    let shape = shape.into();
    let seed = DRAWS.with(|d| {
        d.set(d.get() + 1);
        d.get()
    });
    let mut state = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
    let v: Vec<f32> = (0..shape.elem_count())
        .map(|_| {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            ((state >> 40) as f32 / (1u64 << 24) as f32 - 0.5) * 3.4
        })
        .collect();
    Tensor::from_vec(v, shape, dev)
}

/// `Σ f(inputs) · r` for a fixed random `r`: its gradients check every output element.
fn loss_and_grads(
    inputs: &[Var],
    r: &Tensor,
    f: impl FnOnce(&[Tensor]) -> Result<Tensor>,
) -> Result<(Tensor, f32, Vec<Tensor>)> {
    let ts: Vec<Tensor> = inputs.iter().map(|v| v.as_tensor().clone()).collect();
    let y = f(&ts)?;
    let loss = (&y * r)?.sum_all()?;
    let grads = loss.backward()?;
    let g = inputs
        .iter()
        .map(|v| {
            grads
                .get(v.as_tensor())
                .cloned()
                .ok_or_else(|| candle_core::Error::Msg("no gradient".into()))
        })
        .collect::<Result<_>>()?;
    Ok((y, loss.to_scalar()?, g))
}

fn max_diff(a: &Tensor, b: &Tensor) -> Result<f32> {
    (a - b)?.abs()?.flatten_all()?.max(0)?.to_scalar()
}

fn assert_close(what: &str, a: &Tensor, b: &Tensor, tol: f32) -> Result<()> {
    let d = max_diff(a, b)?;
    assert!(d < tol, "{what}: differs by {d}");
    Ok(())
}

/// The reference convolution: candle's `conv2d` (NCHW) on the same weights.
fn conv_reference(x: &Tensor, w: &Tensor, b: &Tensor, stride: usize) -> Result<Tensor> {
    let (cout, k) = w.dims2()?;
    let cin = k / 9;
    let kernel = w.reshape((cout, 3, 3, cin))?.permute((0, 3, 1, 2))?;
    let y = x
        .permute((0, 3, 1, 2))?
        .conv2d(&kernel.contiguous()?, 1, stride, 1, 1)?
        .broadcast_add(&b.reshape((1, cout, 1, 1))?)?;
    y.permute((0, 2, 3, 1))
}

fn vars(dev: &Device, shapes: &[&[usize]], seed: f64) -> Result<Vec<Var>> {
    shapes
        .iter()
        .enumerate()
        .map(|(i, s)| {
            let t = noise(*s, dev)?;
            Var::from_tensor(&((t * (0.5 + 0.1 * (i as f64 + seed)))?))
        })
        .collect()
}

#[test]
fn the_convolution_matches_candles_conv2d_with_its_gradients() -> Result<()> {
    let dev = Device::Cpu;
    for stride in [1, 2] {
        let (b, h, w, cin, cout) = (2, 6, 4, 3, 5);
        let v = vars(&dev, &[&[b, h, w, cin], &[cout, 9 * cin], &[cout]], 0.0)?;
        let r = noise((b, h / stride, w / stride, cout), &dev)?;
        let (ours, _, g1) = loss_and_grads(&v, &r, |t| conv3x3(&t[0], &t[1], &t[2], stride))?;
        let (theirs, _, g2) =
            loss_and_grads(&v, &r, |t| conv_reference(&t[0], &t[1], &t[2], stride))?;
        assert_close("conv values", &ours, &theirs, 1e-4)?;
        for (i, (a, b)) in g1.iter().zip(&g2).enumerate() {
            assert_close(&format!("stride {stride}, gradient {i}"), a, b, 1e-3)?;
        }
    }
    Ok(())
}

/// The reference BatchNorm + ReLU + FiLM from plain ops; `None` statistics: the batch's.
fn bn_reference(
    x: &Tensor,
    wb: &Tensor,
    film: Option<&Tensor>,
    running: Option<(&Tensor, &Tensor)>,
) -> Result<Tensor> {
    let (b, h, w, c) = x.dims4()?;
    let flat = x.reshape((b * h * w, c))?;
    let (mean, var) = match running {
        Some((m, v)) => (m.reshape((1, c))?, v.reshape((1, c))?),
        None => {
            let mean = flat.mean_keepdim(0)?;
            let var = flat.broadcast_sub(&mean)?.sqr()?.mean_keepdim(0)?;
            (mean, var)
        }
    };
    let normed = flat
        .broadcast_sub(&mean)?
        .broadcast_div(&(var + f64::from(BN_EPS))?.sqrt()?)?
        .broadcast_mul(&wb.narrow(0, 0, c)?)?
        .broadcast_add(&wb.narrow(0, c, c)?)?
        .relu()?
        .reshape((b, h, w, c))?;
    match film {
        Some(f) => {
            let g = (f.narrow(1, 0, c)?.reshape((b, 1, 1, c))? + 1.0)?;
            let s = f.narrow(1, c, c)?.reshape((b, 1, 1, c))?;
            normed.broadcast_mul(&g)?.broadcast_add(&s)
        }
        None => Ok(normed),
    }
}

#[test]
fn batch_norm_relu_and_film_match_plain_ops_with_their_gradients() -> Result<()> {
    let dev = Device::Cpu;
    let (b, h, w, c) = (3, 4, 5, 6);
    let rm = (noise(c, &dev)? * 0.3)?;
    let rv = (noise(c, &dev)?.abs()? + 0.5)?;
    let (rmv, rvv): (Vec<f32>, Vec<f32>) = (rm.to_vec1()?, rv.to_vec1()?);
    for filmed in [false, true] {
        for batch in [true, false] {
            let v = vars(&dev, &[&[b, h, w, c], &[2 * c], &[b, 2 * c]], 1.0)?;
            // Shift the input off zero so that the mean terms matter.
            let r = noise((b, h, w, c), &dev)?;
            let stats = if batch {
                BnStatistics::Batch
            } else {
                BnStatistics::Running {
                    mean: &rmv,
                    var: &rvv,
                }
            };
            let v = &v[..if filmed { 3 } else { 2 }];
            let (ours, _, g1) = loss_and_grads(v, &r, |t| {
                let film = t.get(2);
                let x = (&t[0] + 0.7)?;
                let (y, s) = batch_norm_relu(&x, &t[1], film, stats)?;
                if let Some((mean, var)) = s {
                    let flat = x.reshape(((), c))?;
                    let m = flat.mean(0)?;
                    let vr = flat.broadcast_sub(&m)?.sqr()?.mean(0)?;
                    assert_close("mean", &Tensor::new(mean, &dev)?, &m, 1e-5)?;
                    assert_close("var", &Tensor::new(var, &dev)?, &vr, 1e-5)?;
                }
                Ok(y)
            })?;
            let (theirs, _, g2) = loss_and_grads(v, &r, |t| {
                let running = (!batch).then_some((&rm, &rv));
                bn_reference(&(&t[0] + 0.7)?, &t[1], t.get(2), running)
            })?;
            let what = format!("film {filmed}, batch {batch}");
            assert_close(&what, &ours, &theirs, 1e-4)?;
            for (i, (a, b)) in g1.iter().zip(&g2).enumerate() {
                assert_close(&format!("{what}, gradient {i}"), a, b, 1e-3)?;
            }
        }
    }
    Ok(())
}

#[test]
fn upsampling_with_the_skip_sum_matches_plain_ops() -> Result<()> {
    let dev = Device::Cpu;
    let (b, h, w, c) = (2, 3, 2, 4);
    let v = vars(&dev, &[&[b, h, w, c], &[b, 2 * h, 2 * w, c]], 0.0)?;
    let r = noise((b, 2 * h, 2 * w, c), &dev)?;
    let (ours, _, g1) = loss_and_grads(&v, &r, |t| upsample2_add(&t[0], &t[1]))?;
    let (theirs, _, g2) = loss_and_grads(&v, &r, |t| {
        t[0].reshape((b, h, 1, w, 1, c))?
            .broadcast_as((b, h, 2, w, 2, c))?
            .reshape((b, 2 * h, 2 * w, c))?
            + &t[1]
    })?;
    assert_close("values", &ours, &theirs, 1e-6)?;
    for (a, b) in g1.iter().zip(&g2) {
        assert_close("gradient", a, b, 1e-5)?;
    }
    Ok(())
}

/// Central differences of `Σ f · r` along a few coordinates of each input, against the op's
/// own gradient.
fn check_finite_differences(
    v: &[Var],
    r: &Tensor,
    f: impl Fn(&[Tensor]) -> Result<Tensor> + Copy,
) -> Result<()> {
    let (_, _, grads) = loss_and_grads(v, r, f)?;
    let eps = 1e-2f32;
    for (i, var) in v.iter().enumerate() {
        let base: Vec<f32> = var.flatten_all()?.to_vec1()?;
        let g: Vec<f32> = grads[i].flatten_all()?.to_vec1()?;
        for j in [0, base.len() / 3, base.len() - 1] {
            let at = |d: f32| -> Result<f32> {
                let mut p = base.clone();
                p[j] += d;
                let t = Tensor::from_vec(p, var.shape(), var.device())?;
                let mut ts: Vec<Tensor> = v.iter().map(|v| v.as_tensor().detach()).collect();
                ts[i] = t;
                (f(&ts)? * r)?.sum_all()?.to_scalar::<f32>()
            };
            let fd = (at(eps)? - at(-eps)?) / (2.0 * eps);
            let tol = 2e-2 * (1.0 + fd.abs());
            assert!(
                (fd - g[j]).abs() < tol,
                "input {i}[{j}]: {fd} by differences, {} by the op",
                g[j]
            );
        }
    }
    Ok(())
}

#[test]
fn the_gradients_match_finite_differences() -> Result<()> {
    let dev = Device::Cpu;
    let v = vars(&dev, &[&[2, 4, 4, 3], &[4, 27], &[4]], 0.0)?;
    let r = noise((2, 2, 2, 4), &dev)?;
    check_finite_differences(&v, &r, |t| conv3x3(&t[0], &t[1], &t[2], 2))?;
    let v = vars(&dev, &[&[2, 3, 3, 4], &[8], &[2, 8]], 2.0)?;
    let r = noise((2, 3, 3, 4), &dev)?;
    check_finite_differences(&v, &r, |t| {
        Ok(batch_norm_relu(&t[0], &t[1], Some(&t[2]), BnStatistics::Batch)?.0)
    })
}

/// The U-Net trunk from the per-layer ops and candle's matmuls, reading `packed` as
/// [`UnetDims::sizes`] lays it out.
fn unet_from_layers(
    x: &Tensor,
    packed: &Tensor,
    film: &Tensor,
    dims: UnetDims,
    running: Option<&[BatchStatistics]>,
) -> Result<(Tensor, Vec<BatchStatistics>)> {
    let (b, g, _, inputs) = x.dims4()?;
    let w = dims.width;
    let mut parts = Vec::new();
    let mut at = 0;
    for s in dims.sizes() {
        parts.push(packed.narrow(0, at, s)?);
        at += s;
    }
    let mut stats = Vec::new();
    let mut norm = |t: &Tensor, wb: Tensor, f: Option<usize>, k: usize| -> Result<Tensor> {
        let f = match f {
            Some(i) => Some(film.narrow(1, 2 * w * i, 2 * w)?),
            None => None,
        };
        let st = match running {
            Some(r) => BnStatistics::Running {
                mean: &r[k].0,
                var: &r[k].1,
            },
            None => BnStatistics::Batch,
        };
        let (y, s) = batch_norm_relu(t, &wb, f.as_ref(), st)?;
        stats.extend(s);
        Ok(y)
    };
    let e = x
        .reshape((b * g * g, inputs))?
        .matmul(&parts[0].reshape((w, inputs))?.t()?)?
        .broadcast_add(&parts[1])?
        .reshape((b, g, g, w))?;
    let cat = |i: usize, j: usize| Tensor::cat(&[&parts[i], &parts[j]], 0);
    let h0 = norm(&e, cat(2, 3)?, Some(0), 0)?;
    let block = |k: usize, t: &Tensor, stride: usize| -> Result<Tensor> {
        let at = 4 + 4 * k;
        conv3x3(t, &parts[at].reshape((w, 9 * w))?, &parts[at + 1], stride)
    };
    let h32 = norm(&block(0, &h0, 1)?, cat(6, 7)?, Some(1), 1)?;
    let h16 = norm(&block(1, &h32, 2)?, cat(10, 11)?, Some(2), 2)?;
    let h8 = norm(&block(2, &h16, 2)?, cat(14, 15)?, None, 3)?;
    let h8 = norm(&block(3, &h8, 1)?, cat(18, 19)?, Some(3), 4)?;
    let u = norm(
        &block(4, &upsample2_add(&h8, &h16)?, 1)?,
        cat(22, 23)?,
        None,
        5,
    )?;
    let u = norm(
        &block(5, &upsample2_add(&u, &h32)?, 1)?,
        cat(26, 27)?,
        Some(4),
        6,
    )?;
    let out = u
        .reshape((b * g * g, w))?
        .matmul(&parts[28].reshape((dims.outputs, w))?.t()?)?
        .broadcast_add(&parts[29])?
        .reshape((b, g, g, dims.outputs))?;
    Ok((out, stats))
}

#[test]
fn the_whole_unet_op_matches_its_layers_with_their_gradients() -> Result<()> {
    let dev = Device::Cpu;
    let dims = UnetDims {
        grid: 8,
        inputs: 6,
        width: 4,
        outputs: 3,
    };
    let b = 2;
    let total: usize = dims.sizes().iter().sum();
    let x = noise((b, 8, 8, 6), &dev)?;
    let v = vars(&dev, &[&[total], &[b, UNET_FILMS * 2 * dims.width]], 0.0)?;
    let r = noise((b, 8, 8, 3), &dev)?;
    let running: Vec<BatchStatistics> = (0..UNET_NORMS)
        .map(|k| {
            let m = (0..4).map(|i| 0.1 * (i + k) as f32 - 0.2).collect();
            let s = (0..4).map(|i| 0.5 + 0.1 * (i * k) as f32).collect();
            (m, s)
        })
        .collect();
    for running in [None, Some(running.as_slice())] {
        let mut ours_stats = None;
        let (ours, _, g1) = loss_and_grads(&v, &r, |t| {
            let (y, s) = keyframe_unet(&x, &t[0], &t[1], dims, running)?;
            ours_stats = s;
            Ok(y)
        })?;
        let mut their_stats = Vec::new();
        let (theirs, _, g2) = loss_and_grads(&v, &r, |t| {
            let (y, s) = unet_from_layers(&x, &t[0], &t[1], dims, running)?;
            their_stats = s;
            Ok(y)
        })?;
        let what = if running.is_some() {
            "running"
        } else {
            "batch"
        };
        assert_close(what, &ours, &theirs, 1e-4)?;
        assert_close(&format!("{what}: packed gradient"), &g1[0], &g2[0], 1e-3)?;
        assert_close(&format!("{what}: FiLM gradient"), &g1[1], &g2[1], 1e-3)?;
        match ours_stats {
            Some(s) => {
                assert_eq!(s.len(), UNET_NORMS);
                for ((m1, v1), (m2, v2)) in s.iter().zip(&their_stats) {
                    let d = m1.iter().chain(v1).zip(m2.iter().chain(v2));
                    assert!(d.map(|(a, b)| (a - b).abs()).fold(0.0, f32::max) < 1e-5);
                }
            }
            None => assert!(running.is_some() && their_stats.is_empty()),
        }
    }
    Ok(())
}
