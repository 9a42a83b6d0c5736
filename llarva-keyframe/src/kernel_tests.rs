//! The fused layers ([`ConvKernels::Fused`]) against the plain-op reference: the shipped
//! models' answers, a whole loss's gradients, and a few training steps.
use std::path::Path;

use candle_core::{Device, Tensor};
use llarva_nn::{NnError, Result, Trainable};

use crate::layers::ConvKernels;
use crate::tests::{config, example, trainer_of};
use crate::*;

fn shipped(name: &str) -> std::path::PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join(format!("../models/llarva-tiny/adapters/keyframe/{name}"))
}

fn max_diff(a: &[f32], b: &[f32]) -> f32 {
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f32::max)
}

#[test]
fn the_shipped_models_answer_the_sample_frame_as_the_reference_layers_do() -> Result<()> {
    let repo = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let rgb = image::open(repo.join("samples/open_drawer.png"))
        .map_err(|e| NnError::Data(e.to_string()))?
        .to_rgb8();
    let depth: Vec<f32> = image::open(repo.join("samples/open_drawer_depth.png"))
        .map_err(|e| NnError::Data(e.to_string()))?
        .to_luma16()
        .pixels()
        .map(|p| {
            if p.0[0] == 0 {
                f32::INFINITY
            } else {
                f32::from(p.0[0]) / 1000.0
            }
        })
        .collect();
    for name in ["height", "height3"] {
        let dir = shipped(name);
        if !KeyframeNet::is_saved_in(&dir) {
            continue;
        }
        let net = KeyframeNet::load(&dir, false, &Device::Cpu)?;
        let map = net.config().map_size;
        // The heat map does not read the rays; any plane will do for the depth's comparison.
        let mut rays = vec![1.2f32; map * map];
        rays.extend(vec![-0.9f32; map * map]);
        let q = KeyframeQuery {
            rgb: &rgb,
            depth_m: Some(&depth),
            description: "open the bottom drawer",
            keyframe: 0,
            first_rgb: Some(&rgb),
            first_depth_m: Some(&depth),
            ray_depths_m: Some(&rays),
        };
        assert_eq!(net.kernels(), ConvKernels::Fused);
        let fused = net.heat_map(&q)?;
        let fused_readout = net.predict(&q)?;
        net.set_kernels(ConvKernels::Reference);
        let reference = net.heat_map(&q)?;
        let reference_readout = net.predict(&q)?;
        let d = max_diff(&fused, &reference);
        assert!(d < 1e-4, "{name}: the heat maps differ by {d}");
        for (a, b) in fused_readout.pixel.iter().zip(reference_readout.pixel) {
            assert!((a - b).abs() < 1e-3, "{name}: pixel {a} against {b}");
        }
        assert!(
            (fused_readout.depth_m - reference_readout.depth_m).abs() < 1e-4,
            "{name}"
        );
        assert!(
            (fused_readout.yaw - reference_readout.yaw).abs() < 1e-3,
            "{name}"
        );
    }
    Ok(())
}

fn batch() -> Vec<KeyframeExample> {
    (0..6u32)
        .map(|i| example(3 * i + 1, 20 - 2 * i, (i % 4) as usize))
        .collect()
}

#[test]
fn a_loss_has_the_reference_layers_gradients() -> Result<()> {
    let net = KeyframeNet::new(config(), 5, &Device::Cpu)?;
    net.set_training(0, true);
    let vars = net.named_trainable_vars();
    let mut grads = Vec::new();
    for kernels in [
        ConvKernels::Reference,
        ConvKernels::Fused,
        ConvKernels::Layers,
    ] {
        net.set_kernels(kernels);
        let (loss, _) = net.loss_parts(&batch())?;
        let g = loss.backward()?;
        let per_var: Vec<Option<Tensor>> = vars.iter().map(|(_, v)| g.get(v).cloned()).collect();
        grads.push((loss.to_scalar::<f32>()?, per_var));
    }
    let (lf, gf) = &grads[0];
    let (lr, gr) = &grads[1];
    assert!(
        (lf - lr).abs() < 1e-4 * lr.abs().max(1.0),
        "loss {lf} against {lr}"
    );
    for ((name, _), (a, b)) in vars.iter().zip(gf.iter().zip(gr)) {
        let (Some(a), Some(b)) = (a, b) else {
            assert!(
                a.is_none() && b.is_none(),
                "{name}: a gradient on one path only"
            );
            continue;
        };
        let scale = b.abs()?.max_all()?.to_scalar::<f32>()?.max(1e-3);
        let d = (a - b)?.abs()?.max_all()?.to_scalar::<f32>()?;
        // An absolute floor too: a bias before a BatchNorm has a gradient of zero but for
        // rounding (embed.bias's is 1e-6 on either path).
        assert!(
            d < 2e-3 * scale + 1e-5,
            "{name}: gradients differ by {d} (largest {scale})"
        );
    }
    Ok(())
}

#[test]
fn training_with_the_fused_layers_follows_the_reference() -> Result<()> {
    let dev = Device::Cpu;
    let data = batch();
    let mut losses = Vec::new();
    let mut running = Vec::new();
    let all = [
        ConvKernels::Reference,
        ConvKernels::Fused,
        ConvKernels::Layers,
    ];
    for kernels in all {
        let net = KeyframeNet::new(config(), 9, &dev)?;
        net.set_kernels(kernels);
        let mut trainer = trainer_of(&net)?;
        let l: Vec<f32> = (0..4)
            .map(|_| trainer.step(&net, &data).map(|r| r.loss))
            .collect::<Result<_>>()?;
        losses.push(l);
        let t = net.tensors()?;
        running.push(t["e2.bn.running_var"].to_vec1::<f32>()?);
    }
    for (a, b) in losses[0].iter().zip(&losses[1]) {
        assert!(
            (a - b).abs() < 1e-3 * b.abs().max(1.0),
            "losses {:?} against {:?}",
            losses[0],
            losses[1]
        );
    }
    let d = max_diff(&running[0], &running[1]);
    assert!(d < 1e-4, "running variances differ by {d}");
    Ok(())
}
