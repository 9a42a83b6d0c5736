use std::collections::BTreeMap;
use std::path::Path;
use std::sync::Arc;

use candle_core::Device;
use image::RgbImage;
use llarva_nn::{NnError, Result, Trainable};

use crate::readout::{observed_depth, peak};
use crate::*;

pub(crate) fn config() -> KeyframeConfig {
    let mut colours = BTreeMap::new();
    colours.insert("red".to_string(), [250, 50, 50]);
    colours.insert("blue".to_string(), [50, 50, 250]);
    let mut c = KeyframeConfig::new(
        vec!["reach".into(), "push".into()],
        vec!["red".into(), "blue".into(), "top".into()],
        colours,
    );
    c.image_size = 32;
    c.map_size = 16;
    c.width = 16;
    c.keyframes = 4;
    c
}

/// The trainer of the training tests: 600 steps of 8 at a peak learning rate of 5e-3.
pub(crate) fn trainer_of(net: &KeyframeNet) -> Result<llarva_nn::Trainer> {
    llarva_nn::Trainer::new(
        net,
        llarva_nn::TrainConfig {
            schedule: llarva_nn::LrSchedule {
                peak: 5e-3,
                warmup_steps: 5,
                total_steps: 600,
                min_ratio: 0.1,
            },
            max_grad_norm: None,
            batch_size: 8,
            augment: None,
            ..llarva_nn::TrainConfig::default()
        },
    )
}

/// A frame with a red square at `(x, y)` (its top-left corner), the rest grey, and a flat depth.
pub(crate) fn example(x: u32, y: u32, keyframe: usize) -> KeyframeExample {
    let mut rgb = RgbImage::from_pixel(32, 32, image::Rgb([120, 120, 120]));
    for dy in 0..4 {
        for dx in 0..4 {
            rgb.put_pixel(x + dx, y + dy, image::Rgb([240, 40, 40]));
        }
    }
    KeyframeExample {
        rgb: Arc::new(rgb),
        depth_m: Some(Arc::new(vec![1.0; 32 * 32])),
        description: "reach the red target".into(),
        keyframe,
        first: None,
        ray_depths_m: None,
        target: KeyframeTarget {
            pixel: [f64::from(x) + 2.0, f64::from(y) + 2.0],
            depth_m: 1.1,
            yaw: 0.2,
            hold: keyframe == 1,
            gripper_open: true,
        },
    }
}

#[test]
fn the_condition_holds_the_bag_the_index_and_the_slots_in_order() {
    let c = config();
    let v = c.condition("Push the blue button, then push the red one", 9);
    // Bag: reach 0, push 1; index: 9 reads as the last (3); slots: blue then red.
    let mut want = vec![0f32; c.condition_len()];
    want[1] = 1.0;
    want[2 + 3] = 1.0;
    want[2 + 4 + 1] = 1.0;
    want[2 + 4 + 3] = 1.0;
    assert_eq!(v, want);
    assert_eq!(c.slots_of("open the top drawer"), vec![2]);
}

#[test]
fn sizes_that_do_not_fit_are_refused_by_name() {
    let mut c = config();
    c.map_size = 12;
    let err = KeyframeNet::new(c, 0, &Device::Cpu)
        .unwrap_err()
        .to_string();
    assert!(err.contains("map_size 12"), "{err}");
}

#[test]
fn a_frame_of_the_wrong_size_or_without_depth_is_a_clear_error() -> Result<()> {
    let net = KeyframeNet::new(config(), 0, &Device::Cpu)?;
    let e = example(4, 4, 0);
    let small = RgbImage::new(16, 16);
    let q = KeyframeQuery {
        rgb: &small,
        ..e.query()
    };
    let err = net.predict(&q).unwrap_err().to_string();
    assert!(err.contains("32 x 32") && err.contains("16 x 16"), "{err}");
    let q = KeyframeQuery {
        depth_m: None,
        ..e.query()
    };
    let err = net.predict(&q).unwrap_err().to_string();
    assert!(err.contains("depth"), "{err}");
    Ok(())
}

#[test]
fn training_finds_the_red_square_and_a_saved_model_answers_the_same() -> Result<()> {
    let dev = Device::Cpu;
    let net = KeyframeNet::new(config(), 3, &dev)?;
    let data: Vec<KeyframeExample> = (0..24)
        .map(|i| example(2 + (i * 7) % 26, 2 + (i * 11) % 26, (i % 2) as usize))
        .collect();
    let mut trainer = trainer_of(&net)?;
    // The heat map sits on a plateau near the uniform distribution for the first few hundred
    // steps at this size before it finds the square.
    let first = trainer.step(&net, &data[..8])?.loss;
    // Every trainable tensor gets a gradient (the layers are plain ops; none is cut off).
    net.set_training(0, true);
    let grads = net.loss(&data[..8])?.backward()?;
    net.set_training(0, false);
    for (name, var) in net.named_trainable_vars() {
        let g = grads.get(var.as_tensor()).map(|g| {
            g.sqr()
                .and_then(|s| s.sum_all())
                .and_then(|s| s.to_scalar::<f32>())
        });
        assert!(
            matches!(g, Some(Ok(v)) if v > 0.0),
            "{name} gets no gradient"
        );
    }
    let mut last = first;
    for step in 1..600 {
        let idx = trainer.batch_indices(data.len(), step);
        let batch: Vec<KeyframeExample> = idx.iter().map(|&i| data[i].clone()).collect();
        last = trainer.step(&net, &batch)?.loss;
    }
    assert!(last < first * 0.6, "loss {first} -> {last}");
    let held_out = example(13, 9, 0);
    let r = net.predict(&held_out.query())?;
    let err = ((r.pixel[0] - 15.0).powi(2) + (r.pixel[1] - 11.0).powi(2)).sqrt();
    assert!(err < 4.0, "pixel {:?}, {err} px off", r.pixel);
    assert!((r.depth_m - 1.1).abs() < 0.1, "depth {}", r.depth_m);
    assert!(r.gripper_open > 0.5);

    let dir = tempfile::tempdir().map_err(|e| NnError::io(Path::new("tempdir"), e))?;
    net.save(dir.path())?;
    assert!(KeyframeNet::is_saved_in(dir.path()));
    let back = KeyframeNet::load(dir.path(), false, &dev)?;
    assert_eq!(back.predict(&held_out.query())?, r);
    Ok(())
}

#[test]
fn the_observed_depth_is_the_nearest_surface_in_each_cell() {
    // A 4 x 4 image over a 2 x 2 map: each cell is 2 x 2 pixels.
    let mut depth = vec![2.0f32; 16];
    depth[0] = 1.5; // cell (0, 0)
    depth[7] = f32::INFINITY; // cell (1, 0): a ray that hit nothing
    depth[15] = 9.0; // cell (1, 1), beyond the cap
    let cells = observed_depth(&depth, 4, 2, 3.0);
    assert_eq!(cells, vec![1.5, 2.0, 2.0, 2.0]);
    assert_eq!(observed_depth(&[f32::NAN; 4], 2, 1, 3.0), vec![3.0]);
}

#[test]
fn a_configuration_saved_before_the_residual_depth_and_yaw_vector_reads_as_the_old_layout(
) -> Result<()> {
    let mut old = serde_json::to_value(config()).map_err(|e| NnError::Data(e.to_string()))?;
    let fields = old.as_object_mut().expect("an object");
    fields.remove("depth_residual");
    fields.remove("yaw_vector");
    fields.remove("depth_sigma_cells");
    fields.remove("first_frame");
    let read: KeyframeConfig =
        serde_json::from_value(old).map_err(|e| NnError::Data(e.to_string()))?;
    assert!(!read.depth_residual && !read.yaw_vector && !read.first_frame);
    assert_eq!(read.depth_sigma_cells, None);
    assert_eq!(read.maps(), 3);
    assert_eq!(config().maps(), 6);
    // Both layouts build and answer.
    for c in [read, config()] {
        let net = KeyframeNet::new(c, 0, &Device::Cpu)?;
        let r = net.predict(&example(4, 4, 0).query())?;
        assert!(r.depth_m.is_finite() && r.yaw.abs() <= std::f64::consts::PI);
    }
    Ok(())
}

#[test]
fn the_depth_error_is_weighted_by_its_own_window() -> Result<()> {
    // The target pixel (7, 7) is the centre of map cell (3, 3).
    let e = example(5, 5, 0);
    let mut wide = config();
    wide.depth_sigma_cells = None;
    let mut sharp = wide.clone();
    sharp.depth_sigma_cells = Some(0.05);
    let (wide, sharp) = (
        KeyframeNet::new(wide, 4, &Device::Cpu)?,
        KeyframeNet::new(sharp, 4, &Device::Cpu)?,
    );
    let (_, w) = wide.loss_parts(std::slice::from_ref(&e))?;
    let (_, s) = sharp.loss_parts(std::slice::from_ref(&e))?;
    // The same weights: the heat map, yaw and heads are scored alike, the depth is not.
    assert_eq!([w[0], w[2], w[3]], [s[0], s[2], s[3]]);
    assert_ne!(w[1], s[1]);
    // A window well inside one cell scores that cell's depth alone.
    let out = sharp.forward(&sharp.inputs(&[e.query()])?)?;
    let depth: Vec<f32> = out.depth.squeeze(0)?.to_vec1()?;
    let at = f64::from(depth[3 * 16 + 3]);
    let want = 100.0 * (at - 1.1).abs();
    assert!((f64::from(s[1]) - want).abs() < 1e-3, "{} vs {want}", s[1]);
    // A window that is not positive is refused by name.
    let mut bad = config();
    bad.depth_sigma_cells = Some(0.0);
    let err = KeyframeNet::new(bad, 0, &Device::Cpu)
        .unwrap_err()
        .to_string();
    assert!(err.contains("depth_sigma_cells"), "{err}");
    Ok(())
}

#[test]
fn an_ensemble_of_one_answers_as_its_model_and_two_alike_as_either() -> Result<()> {
    let dev = Device::Cpu;
    let q = example(9, 13, 0);
    let net = KeyframeNet::new(config(), 5, &dev)?;
    let want = net.predict(&q.query())?;
    let dir = tempfile::tempdir().map_err(|e| NnError::io(Path::new("tempdir"), e))?;
    net.save(dir.path())?;
    // A folder with one model loads as an ensemble of one.
    let one = KeyframeEnsemble::load(dir.path(), &dev)?;
    assert_eq!(one.members().len(), 1);
    assert_eq!(one.predict(&q.query())?, want);
    // The same model twice: the mean maps are its maps.
    net.save(dir.path().join("again"))?;
    KeyframeEnsemble::write_manifest(dir.path(), &[".".into(), "again".into()])?;
    assert!(KeyframeEnsemble::is_saved_in(dir.path()));
    let two = KeyframeEnsemble::load(dir.path(), &dev)?;
    assert_eq!(two.members().len(), 2);
    let r = two.predict(&q.query())?;
    let dp = (r.pixel[0] - want.pixel[0]).hypot(r.pixel[1] - want.pixel[1]);
    assert!(dp < 1e-4, "{:?} vs {:?}", r.pixel, want.pixel);
    assert!((r.depth_m - want.depth_m).abs() < 1e-5);
    assert!((r.yaw - want.yaw).abs() < 1e-5 && (r.hold - want.hold).abs() < 1e-9);
    let heat = two.heat_map(&q.query())?;
    assert!((heat.iter().sum::<f32>() - 1.0).abs() < 1e-4);
    Ok(())
}

#[test]
fn the_default_readout_finds_a_gaussian_between_cells() {
    // A heat map shaped like the training target (a Gaussian of sigma_cells), centred 0.3 and
    // 0.4 cells off its peak cell's centre: the default window reads its centre back to 0.04
    // and 0.06 cells, a window of one sigma is pulled 0.18 and 0.23 cells towards the centre
    // of the peak cell.
    let c = KeyframeConfig::new(Vec::new(), Vec::new(), BTreeMap::new());
    let (map, (cx, cy)) = (64, (20.8, 41.1));
    let s2 = 2.0 * c.sigma_cells * c.sigma_cells;
    let logits: Vec<f32> = (0..map * map)
        .map(|i| {
            let (x, y) = ((i % map) as f64 + 0.5, (i / map) as f64 + 0.5);
            (-((x - cx).powi(2) + (y - cy).powi(2)) / s2) as f32
        })
        .collect();
    let (x, y) = peak(&logits, map, c.readout_radius);
    assert!((x - cx).abs() < 0.05 && (y - cy).abs() < 0.07, "{x},{y}");
    let (x, y) = peak(&logits, map, 2);
    assert!((x - cx).abs() > 0.15 && (y - cy).abs() > 0.2, "{x},{y}");
}

#[test]
fn an_ensemble_takes_the_stronger_peak_of_its_mean_map() -> Result<()> {
    // Two models that disagree: the mean probability map is their average, and the readout
    // is that map's peak, not a point between their answers.
    let dev = Device::Cpu;
    let q = example(3, 3, 0);
    let (a, b) = (
        KeyframeNet::new(config(), 1, &dev)?,
        KeyframeNet::new(config(), 2, &dev)?,
    );
    let (ha, hb) = (a.heat_map(&q.query())?, b.heat_map(&q.query())?);
    let ensemble = KeyframeEnsemble::new(vec![a, b])?;
    let mean = ensemble.heat_map(&q.query())?;
    for i in 0..mean.len() {
        assert!((mean[i] - 0.5 * (ha[i] + hb[i])).abs() < 1e-6);
    }
    let best = (0..mean.len())
        .max_by(|&i, &j| mean[i].total_cmp(&mean[j]))
        .unwrap_or(0);
    let r = ensemble.predict(&q.query())?;
    // The readout's cell (map 16 over a 32-pixel frame: 2 pixels a cell) is within the
    // refinement window of the mean map's peak.
    let (cx, cy) = (r.pixel[0] / 2.0, r.pixel[1] / 2.0);
    let (px, py) = ((best % 16) as f64 + 0.5, (best / 16) as f64 + 0.5);
    let radius = config().readout_radius as f64;
    assert!(
        (cx - px).abs() <= radius && (cy - py).abs() <= radius,
        "{cx},{cy} vs {px},{py}"
    );
    Ok(())
}

#[test]
fn a_bad_ensemble_is_refused_by_name() -> Result<()> {
    let dev = Device::Cpu;
    let err = KeyframeEnsemble::new(Vec::new()).unwrap_err().to_string();
    assert!(err.contains("at least one member"), "{err}");
    let mut other = config();
    other.map_size = 8;
    let err = KeyframeEnsemble::new(vec![
        KeyframeNet::new(config(), 0, &dev)?,
        KeyframeNet::new(other, 0, &dev)?,
    ])
    .unwrap_err()
    .to_string();
    assert!(
        err.contains("member 1") && err.contains("map 8 / 16"),
        "{err}"
    );
    let dir = tempfile::tempdir().map_err(|e| NnError::io(Path::new("tempdir"), e))?;
    let manifest = dir.path().join(KEYFRAME_ENSEMBLE);
    KeyframeNet::new(config(), 0, &dev)?.save(dir.path())?;
    let many = format!(r#"{{"members": {:?}}}"#, vec!["."; 3000]);
    for (text, want) in [
        (r#"{"members": ["../elsewhere"]}"#, "not a folder inside"),
        (r#"{"members": ["missing"]}"#, "holds no keyframe model"),
        (r#"{"members": []}"#, "names no members"),
        (r#"{"members": "a"}"#, KEYFRAME_ENSEMBLE),
        // Issue 42: one member named 3 000 times loaded 5 GB.
        (many.as_str(), "more than the 16 accepted"),
        (r#"{"members": [".", "./"]}"#, "named twice"),
    ] {
        std::fs::write(&manifest, text).map_err(|e| NnError::io(&manifest, e))?;
        let err = KeyframeEnsemble::load(dir.path(), &dev)
            .unwrap_err()
            .to_string();
        assert!(err.contains(want), "{text}: {err}");
    }
    Ok(())
}

/// An ensemble folder (`keyframe_ensemble.json` naming `m`) and, beside it, a saved model.
fn ensemble_and_outside() -> Result<(tempfile::TempDir, std::path::PathBuf, std::path::PathBuf)> {
    let root = tempfile::tempdir().map_err(|e| NnError::io(Path::new("tempdir"), e))?;
    let (ensemble, outside) = (root.path().join("ensemble"), root.path().join("outside"));
    KeyframeNet::new(config(), 0, &Device::Cpu)?.save(&outside)?;
    std::fs::create_dir_all(&ensemble).map_err(|e| NnError::io(&ensemble, e))?;
    let manifest = ensemble.join(KEYFRAME_ENSEMBLE);
    std::fs::write(&manifest, r#"{"members": ["m"]}"#).map_err(|e| NnError::io(&manifest, e))?;
    Ok((root, ensemble, outside))
}

/// Issue 42: a member that is a symlink leading out of the ensemble's folder is refused.
#[test]
fn an_ensemble_member_that_is_a_symlink_out_of_the_folder_is_refused() -> Result<()> {
    let (_root, ensemble, outside) = ensemble_and_outside()?;
    let member = ensemble.join("m");
    std::os::unix::fs::symlink(&outside, &member).map_err(|e| NnError::io(&member, e))?;
    let err = KeyframeEnsemble::load(&ensemble, &Device::Cpu)
        .err()
        .map(|e| e.to_string())
        .unwrap_or_default();
    assert!(
        err.contains("member \"m\"") && err.contains("symlink"),
        "loaded, or: {err}"
    );
    // A symlink inside the folder is a member like any other.
    std::fs::remove_file(&member).map_err(|e| NnError::io(&member, e))?;
    KeyframeNet::new(config(), 1, &Device::Cpu)?.save(ensemble.join("real"))?;
    std::os::unix::fs::symlink("real", &member).map_err(|e| NnError::io(&member, e))?;
    assert_eq!(
        KeyframeEnsemble::load(&ensemble, &Device::Cpu)?
            .members()
            .len(),
        1
    );
    Ok(())
}

/// Issue 42: a member whose weights are a FIFO is refused at once (it blocked for ever), and
/// so is a FIFO as its config or the manifest.
#[test]
fn a_fifo_in_an_ensemble_is_refused_without_blocking() -> Result<()> {
    let (_root, ensemble, _outside) = ensemble_and_outside()?;
    let member = ensemble.join("m");
    KeyframeNet::new(config(), 0, &Device::Cpu)?.save(&member)?;
    for name in [KEYFRAME_WEIGHTS, KEYFRAME_CONFIG] {
        let fifo = member.join(name);
        std::fs::rename(&fifo, member.join("aside")).map_err(|e| NnError::io(&fifo, e))?;
        let status = std::process::Command::new("mkfifo")
            .arg(&fifo)
            .status()
            .map_err(|e| NnError::io(&fifo, e))?;
        assert!(status.success());
        let (send, receive) = std::sync::mpsc::channel();
        let dir = ensemble.clone();
        std::thread::spawn(move || {
            let _ = send.send(
                KeyframeEnsemble::load(&dir, &Device::Cpu)
                    .err()
                    .map(|e| e.to_string()),
            );
        });
        let err = receive
            .recv_timeout(std::time::Duration::from_secs(5))
            .unwrap_or_else(|_| panic!("{name}: still blocked after 5 s"))
            .unwrap_or_default();
        // A FIFO config makes the member hold no model (its config is not a file).
        assert!(
            err.contains(name)
                && (err.contains("not a regular file") || err.contains("holds no keyframe model")),
            "{name}: loaded, or: {err}"
        );
        std::fs::remove_file(&fifo).map_err(|e| NnError::io(&fifo, e))?;
        std::fs::rename(member.join("aside"), &fifo).map_err(|e| NnError::io(&fifo, e))?;
    }
    Ok(())
}

#[test]
fn a_model_that_reads_the_first_frame_finds_what_only_that_frame_shows() -> Result<()> {
    let dev = Device::Cpu;
    let mut c = config();
    c.first_frame = true;
    // RGB, x, y, depth, a colour match per slot; then the first frame's RGB, depth and matches.
    assert_eq!(c.channels(), 2 + 2 * (3 + 1 + c.slots));
    let net = KeyframeNet::new(c, 3, &dev)?;
    // The square is in the first frame only; the current frame is all grey.
    let hidden = |x: u32, y: u32| {
        let mut e = example(x, y, 0);
        e.first = Some(EpisodeFrame {
            rgb: e.rgb.clone(),
            depth_m: e.depth_m.clone(),
        });
        e.rgb = Arc::new(RgbImage::from_pixel(32, 32, image::Rgb([120, 120, 120])));
        e
    };
    let no_first = example(4, 4, 0);
    let err = net.predict(&no_first.query()).unwrap_err().to_string();
    assert!(err.contains("first frame"), "{err}");
    let data: Vec<KeyframeExample> = (0..24)
        .map(|i| hidden(2 + (i * 7) % 26, 2 + (i * 11) % 26))
        .collect();
    let mut trainer = trainer_of(&net)?;
    for step in 0..600 {
        let idx = trainer.batch_indices(data.len(), step);
        let batch: Vec<KeyframeExample> = idx.iter().map(|&i| data[i].clone()).collect();
        trainer.step(&net, &batch)?;
    }
    let held_out = hidden(13, 9);
    let r = net.predict(&held_out.query())?;
    let err = ((r.pixel[0] - 15.0).powi(2) + (r.pixel[1] - 11.0).powi(2)).sqrt();
    assert!(err < 4.0, "pixel {:?}, {err} px off", r.pixel);
    // A first frame of the wrong size is refused by name.
    let small = RgbImage::new(16, 16);
    let q = KeyframeQuery {
        first_rgb: Some(&small),
        ..held_out.query()
    };
    let err = net.predict(&q).unwrap_err().to_string();
    assert!(err.contains("first frame is 16 x 16"), "{err}");
    Ok(())
}

/// Rays whose plane depth is `plane` in every cell and which come `per_m` nearer per metre up.
fn rays(c: &KeyframeConfig, plane: f32, per_m: f32) -> Arc<Vec<f32>> {
    let cells = c.map_size * c.map_size;
    let mut r = vec![plane; cells];
    r.extend(std::iter::repeat_n(per_m, cells));
    Arc::new(r)
}

#[test]
fn a_height_reading_carries_a_fixed_height_to_each_scenes_depth() -> Result<()> {
    // The keyframe is always 0.12 m above the table, but the table's depth along the ray
    // changes from scene to scene, and nothing in the image shows it (the depth image is flat):
    // only the reading along the rays can answer each scene's depth.
    let mut c = config();
    c.height_reading = Some(HeightReading::default());
    let dev = Device::Cpu;
    let net = KeyframeNet::new(c.clone(), 5, &dev)?;
    let scene = |i: usize| {
        let plane = 1.0 + 0.05 * (i % 17) as f32;
        let mut e = example(4 + (i % 5) as u32 * 4, 8, 0);
        e.ray_depths_m = Some(rays(&c, plane, -1.5));
        e.target.depth_m = f64::from(plane) - 1.5 * 0.12;
        e
    };
    let data: Vec<KeyframeExample> = (0..34).map(scene).collect();
    let mut trainer = trainer_of(&net)?;
    for step in 0..300 {
        let idx = trainer.batch_indices(data.len(), step);
        let batch: Vec<KeyframeExample> = idx.iter().map(|&i| data[i].clone()).collect();
        trainer.step(&net, &batch)?;
    }
    for i in [40, 47, 53] {
        let e = scene(i);
        let r = net.predict(&e.query())?;
        let err_cm = 100.0 * (r.depth_m - e.target.depth_m).abs();
        assert!(
            err_cm < 3.0,
            "scene {i}: depth {} against {}",
            r.depth_m,
            e.target.depth_m
        );
    }
    // Without the rays, or with rays of another map's size, the query is refused by name.
    let e = scene(0);
    let q = KeyframeQuery {
        ray_depths_m: None,
        ..e.query()
    };
    let err = net.predict(&q).unwrap_err().to_string();
    assert!(err.contains("ray depths"), "{err}");
    let short = vec![1.0f32; 10];
    let q = KeyframeQuery {
        ray_depths_m: Some(&short),
        ..e.query()
    };
    let err = net.predict(&q).unwrap_err().to_string();
    assert!(
        err.contains("10 values") && err.contains("16 x 16"),
        "{err}"
    );
    Ok(())
}

/// A size past its bound is refused naming it, before anything computes with it (the
/// ensemble fuzz found `keyframes: 2^64-1` overflowing `condition_len`, a panic).
#[test]
fn config_sizes_past_their_bounds_are_refused_by_name() {
    assert!(config().validate().is_ok());
    type Change = fn(&mut KeyframeConfig);
    let cases: [(&str, Change); 5] = [
        ("keyframes", |c| c.keyframes = usize::MAX),
        ("width", |c| c.width = MAX_WIDTH + 1),
        ("slots", |c| c.slots = usize::MAX),
        ("image_size", |c| c.image_size = 1 << 40),
        ("readout_radius", |c| c.readout_radius = usize::MAX),
    ];
    for (name, change) in cases {
        let mut c = config();
        change(&mut c);
        let refused = c
            .validate()
            .err()
            .map(|e| e.to_string())
            .unwrap_or_default();
        assert!(refused.contains(name), "{name}: {refused:?}");
    }
}
