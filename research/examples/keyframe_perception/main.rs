//! How well does a small convolutional network find the expert's next keyframe in 3-D, from one
//! rendered frame and the task's words? The question behind a keyframe (next-best-pose)
//! interface: the expert's keyframes executed with 1 cm of noise per axis still solve 95 % of
//! the tasks, so a policy that names the next TCP position to about 1 cm from the camera would
//! be enough.
//!
//! Data. For each task, scenes `Env::reset(task, seed)` with the default configuration (front
//! camera, 128 x 128), training seeds from 0, held-out seeds from 2 000 000 (the evaluation
//! range 1 000 000+ is not touched). The planned [`ExpertPolicy`] plays the episode; before
//! keyframe k the frame is rendered after sum(ticks of keyframes 0..k) control steps, i.e. at
//! the start of segment k, which is what a keyframe policy would see. Only that frame is
//! rendered (`render_images: false` while stepping, then `Env::render_with(env.camera())`,
//! the same pixels `observe` would give). Keyframes that do not move the TCP (gripper-only
//! holds: the same position as the keyframe before, within 1 mm) are skipped: their target is
//! where the TCP already is. Keyframes after an episode ended early (success before the last
//! holds) are counted and dropped.
//!
//! Conditioning, through FiLM (a per-channel scale and shift from a 2-layer MLP) after five of
//! the network's blocks: the task (one-hot of 8), the keyframe's index in the episode
//! (one-hot of 24) and the description's content words in the order they are said: up to
//! three slots, each a one-hot over the 20 palette colours and the drawer names (bottom,
//! middle, top). Order matters for push_buttons, where keyframe k concerns the
//! ⌊(k - 1) / 4⌋-th named button; the MLP's hidden layer can pair the keyframe index with a
//! slot. A bag of words would lose that order.
//!
//! Network: a small U-Net. The 128 x 128 input (RGB, two coordinate channels and, by default,
//! the rendered depth) is cut into 4 x 4 patches (space to depth, 32 x 32 cells of 96 values);
//! a per-cell linear layer and a block at 32 x 32 (64 channels), two stride-2 blocks to 8 x 8,
//! a block there, and nearest-neighbour upsampling with skip sums back to 32 x 32; every block
//! is conv 3x3, BatchNorm, ReLU, all channels-last. The head writes, per 32 x 32 cell, its
//! 2 x 2 sub-cells' heat-map logits and camera depths (depth to space), so the maps are
//! 64 x 64: heat-map logits and the depth z along the optical axis, as `Camera::unproject`
//! takes it. Losses: cross-entropy between the 64 x 64 spatial softmax (built from plain ops,
//! `candle_nn::ops::log_softmax`) and a Gaussian (sigma 2 cells of the map, 4 px of the image)
//! at the keyframe's projected pixel; plus the depth map's L1 error in cm weighted by the same
//! Gaussian and by 0.1. Training samples a task uniformly, then one of its keyframes.
//! Readout: the heat map's peak, refined by the softmax-weighted mean over a (2r+1)^2 window
//! around it (`KP_WINDOW` = r, default 2; 0 is the peak cell's centre; every r from 0 to 4 is
//! printed), the depth map read bilinearly there, lifted with `Camera::unproject`. Step 0
//! checks that every trainable variable gets a non-zero gradient.
//!
//! Speed (1 thread): candle's `conv2d` backward on the CPU goes through `conv_transpose2d`,
//! ten times the forward's time, so the convolutions here are nine shifted views, a concat and
//! one matrix product; BatchNorm is plain ops too. glibc's default of returning large blocks to
//! the system doubles the backward's time in page faults: the commands set `MALLOC_*`.
//!
//! Printed per task on the held-out scenes: median and p90 of the 3-D error (cm), of the pixel
//! error (px of the 128 x 128 image) and of the depth error (cm), and the 3-D error's median
//! with the true pixel and the predicted depth, and with the predicted pixel and the true
//! depth (which part limits).
//!
//! ```sh
//! MALLOC_MMAP_THRESHOLD_=4294967296 MALLOC_TRIM_THRESHOLD_=17179869184 \
//! MALLOC_TOP_PAD_=1073741824 RAYON_NUM_THREADS=1 CANDLE_NUM_THREADS=1 \
//!     cargo run -p llarva-research --example keyframe_perception -- \
//!     TASKS KEYFRAMES_PER_TASK STEPS [BATCH]
//! ```
//!
//! TASKS is `all`, `first4` (reach_target, pick_and_lift, destack, open_drawer) or a comma
//! list of task names; each task gets training scenes from seed 0 until it has
//! KEYFRAMES_PER_TASK keyframes; BATCH defaults to 32. A debug build is the fastest overall
//! here: the simulator, the model crate and candle are optimised in the dev profile (see the
//! workspace's `Cargo.toml`), only this file and llarva-trace are not, and a release build of
//! every dependency takes about 10 minutes on this machine. Options, from the environment:
//! `KP_TEST` held-out scenes per task (default 50), `KP_DEPTH=0` leaves the depth image out
//! of the input, `KP_COLOUR=1` adds one input channel per word slot: how well each pixel
//! matches the named palette colour under shading (`colour_match`), `KP_SHIFT=S` shifts
//! training images by up to S px (default 0), `KP_WINDOW=R` the readout window, `KP_LR`
//! (default 2e-3).
//!
//! Figures (2-core machine shared with another job, 1 thread, debug build; `ENV` stands for
//! the `MALLOC_*`, `RAYON_NUM_THREADS=1 CANDLE_NUM_THREADS=1` settings above, and every run
//! has `KP_TEST=30`, i.e. 1 440 held-out keyframes from 240 scenes; 3-D median / p90 over all
//! of them with the default readout window 2):
//! - `ENV KP_TEST=30 cargo run -p llarva-research --example keyframe_perception -- all 800
//!   900 16`: 2.59 / 12.68 cm, pixel 1.99 / 14.78 px (12.0 min of training, 4.8 of data).
//! - `... -- all 800 1800 16`: 1.80 / 10.13 cm, pixel 1.61 / 10.70 px (22.1 min); with
//!   readout window 4, 1.66 / 10.09 cm. reach_target fails (17.6 cm; the pixel is off by a
//!   median 12 px, p90 58 px, and with the true pixel it would be 1.9 cm), the
//!   first keyframe towards a named object among distractors fails on most tasks, later ones
//!   are 1-2 cm; destack's placing keyframe (k4, 10.7 cm) goes to a random free spot that no
//!   image shows, and stack_blocks' first (k0, 19.7 cm) to whichever of two blocks of the named
//!   colour the expert lists first: both are arbitrary, not perception errors.
//! - `ENV KP_TEST=30 KP_COLOUR=1 ... -- all 800 900 16`: 2.23 / 7.15 cm, pixel 1.74 / 8.51 px
//!   (13.8 min); reach_target 2.63 / 6.68 cm (pixel 1.53 px) where it failed without, the
//!   first two buttons of push_buttons 2.2 and 2.8 cm; the third (k9, 13 examples) and
//!   slide_block's push poses (k0, k2, k4: 6-11 cm) still fail.
//! - `ENV KP_TEST=30 KP_COLOUR=1 KP_DEPTH=0 ... -- all 800 900 16`: 2.28 / 7.33 cm, pixel
//!   1.76 / 7.53 px (13.8 min): the depth image as input changes little overall at this
//!   length, except where the target floats (reach_target 4.79 cm, depth off by 4.5 cm,
//!   against 2.63 cm and 2.24 with it).
#![allow(missing_docs, clippy::unwrap_used, clippy::expect_used)]

use std::time::Instant;

use candle_core::{DType, Device, Tensor, D};
use candle_nn::{linear, AdamW, Linear, Module, Optimizer, ParamsAdamW, VarBuilder, VarMap};
use llarva_sim::{Camera, Env, EnvConfig, ExpertPolicy, Policy, SimRng, Task, PALETTE};
use llarva_trace::Pixel;

mod net;

use net::*;

type Res<T> = Result<T, Box<dyn std::error::Error>>;

/// Image side, pixels.
const SIZE: usize = 128;
/// Heat-map side, cells (2 image pixels each).
const MAP: usize = 64;
/// Keyframe indices the conditioning has room for.
const KEYFRAMES: usize = 24;
const DRAWERS: [&str; 3] = ["bottom", "middle", "top"];
/// Words a slot can hold: the palette's colours and the drawer names.
const WORDS: usize = PALETTE.len() + DRAWERS.len();
const SLOTS: usize = 3;
const COND: usize = Task::ALL.len() + KEYFRAMES + SLOTS * WORDS;
/// Heat-map target's standard deviation, cells of the map.
const SIGMA: f64 = 2.0;
/// Depth maps are `DEPTH_MID + DEPTH_SCALE * raw`, metres.
const DEPTH_MID: f64 = 1.2;
const DEPTH_SCALE: f64 = 0.3;
/// Depth input where a ray hits nothing, metres.
const DEPTH_FAR: f32 = 3.0;
/// Weight of the depth loss (per cm) against the heat map's cross-entropy.
const DEPTH_WEIGHT: f64 = 0.1;

/// One keyframe to find: the frame at the start of its segment and where it is.
struct Sample {
    task: usize,
    /// The keyframe's index in its episode.
    keyframe: usize,
    /// The description's content words, as slot indices (see [`slots`]).
    words: Vec<usize>,
    cond: Vec<f32>,
    rgb: Vec<u8>,
    depth_mm: Vec<u16>,
    /// The keyframe's projected pixel, 128 x 128 image coordinates.
    pixel: [f64; 2],
    /// Its camera depth, metres.
    z: f64,
    /// Its position, world frame, metres.
    position: [f64; 3],
}

#[derive(Default)]
struct DataStats {
    scenes: usize,
    holds: usize,
    cut: usize,
    out_of_frame: usize,
}

fn env_or<T: std::str::FromStr>(name: &str, default: T) -> T {
    std::env::var(name)
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(default)
}

/// The content words of a description in the order said, as slot indices.
fn slots(description: &str) -> Vec<usize> {
    description
        .split(|c: char| !c.is_alphanumeric())
        .filter_map(|w| {
            PALETTE.iter().position(|(n, _)| *n == w).or_else(|| {
                DRAWERS
                    .iter()
                    .position(|d| *d == w)
                    .map(|i| PALETTE.len() + i)
            })
        })
        .take(SLOTS)
        .collect()
}

fn condition(task: Task, keyframe: usize, description: &str) -> Vec<f32> {
    let mut out = vec![0f32; COND];
    let t = Task::ALL.iter().position(|&x| x == task).unwrap();
    out[t] = 1.0;
    out[Task::ALL.len() + keyframe.min(KEYFRAMES - 1)] = 1.0;
    for (s, w) in slots(description).into_iter().enumerate() {
        out[Task::ALL.len() + KEYFRAMES + s * WORDS + w] = 1.0;
    }
    out
}

/// The moving keyframes of the scenes of `task` from seed `first` on: `scenes` scenes, or as
/// many as it takes to reach `keyframes` keyframes when that is given.
fn build(
    task: Task,
    first: u64,
    scenes: u64,
    keyframes: Option<usize>,
    stats: &mut DataStats,
) -> Res<Vec<Sample>> {
    let mut env = Env::new(EnvConfig {
        render_images: false,
        ..EnvConfig::default()
    })?;
    let t = Task::ALL.iter().position(|&x| x == task).unwrap();
    let mut out = Vec::new();
    for seed in first.. {
        let enough = match keyframes {
            Some(n) => out.len() >= n,
            None => seed >= first + scenes,
        };
        if enough {
            break;
        }
        let mut obs = env.reset(task, seed)?;
        let scene = env.scene().unwrap();
        let keyframes = scene.keyframes().to_vec();
        let description = scene.description().to_owned();
        let mut policy = ExpertPolicy::new();
        policy.reset(&env)?;
        stats.scenes += 1;
        let mut from = obs.tcp.translation;
        for (k, kf) in keyframes.iter().enumerate() {
            let to = kf.pose.translation;
            let moves = (to - from).length() > 1e-3;
            from = to;
            if !moves {
                stats.holds += 1;
            } else if env.is_done() {
                stats.cut += 1;
            } else {
                let camera = env.camera();
                let frame = env.render_with(camera)?;
                let position = [to.x, to.y, to.z];
                let z = camera.world_to_camera(position)[2];
                let p = camera
                    .project(position)
                    .ok_or("a keyframe behind the camera")?;
                if !camera.in_frame(p) {
                    stats.out_of_frame += 1;
                }
                let depth_mm = frame
                    .depth_m
                    .iter()
                    .map(|d| (d.min(DEPTH_FAR) * 1000.0).round() as u16)
                    .collect();
                out.push(Sample {
                    task: t,
                    keyframe: k,
                    words: slots(&description),
                    cond: condition(task, k, &description),
                    rgb: frame.rgb.into_raw(),
                    depth_mm,
                    pixel: [p.x, p.y],
                    z,
                    position,
                });
            }
            for _ in 0..kf.ticks {
                if env.is_done() {
                    break;
                }
                let actions = policy.act(&obs)?;
                obs = env.step(&actions[0])?.observation;
            }
        }
    }
    Ok(out)
}

/// The Gaussian heat-map target (sums to 1) at a 128 x 128 image pixel, clamped into the map.
fn gaussian(pixel: [f64; 2]) -> Vec<f32> {
    let cx = (pixel[0] / 2.0).clamp(0.0, MAP as f64);
    let cy = (pixel[1] / 2.0).clamp(0.0, MAP as f64);
    let mut w = vec![0f32; MAP * MAP];
    let mut sum = 0.0;
    for y in 0..MAP {
        for x in 0..MAP {
            let dx = x as f64 + 0.5 - cx;
            let dy = y as f64 + 0.5 - cy;
            let v = (-(dx * dx + dy * dy) / (2.0 * SIGMA * SIGMA)).exp();
            w[y * MAP + x] = v as f32;
            sum += v;
        }
    }
    for v in &mut w {
        *v /= sum as f32;
    }
    w
}

/// What the network is given besides RGB and pixel coordinates.
#[derive(Clone, Copy)]
struct Inputs {
    /// The rendered depth image.
    depth: bool,
    /// Per word slot, how well each pixel matches the named palette colour.
    colour: bool,
}

impl Inputs {
    fn channels(self) -> usize {
        5 + usize::from(self.depth) + if self.colour { SLOTS } else { 0 }
    }
}

/// How well a rendered pixel matches a palette colour under some shading
/// ([`llarva_keyframe::colour_match`]).
fn colour_match(pixel: &[u8], colour: [u8; 3]) -> f32 {
    llarva_keyframe::colour_match([pixel[0], pixel[1], pixel[2]], colour)
}

struct Batch {
    images: Tensor,
    cond: Tensor,
    weights: Tensor,
    z: Tensor,
}

/// The network's input for samples `idx`, each shifted by `shifts[i]` pixels.
fn batch(
    data: &[Sample],
    idx: &[usize],
    shifts: &[(i64, i64)],
    inputs: Inputs,
    dev: &Device,
) -> Res<Batch> {
    let channels = inputs.channels();
    let plane = SIZE * SIZE;
    let mut images = vec![0f32; idx.len() * channels * plane];
    let (mut cond, mut weights, mut z) = (Vec::new(), Vec::new(), Vec::new());
    for (b, (&i, &(dx, dy))) in idx.iter().zip(shifts).enumerate() {
        let s = &data[i];
        let base = b * channels * plane;
        for y in 0..SIZE {
            let sy = (y as i64 - dy).clamp(0, SIZE as i64 - 1) as usize;
            for x in 0..SIZE {
                let sx = (x as i64 - dx).clamp(0, SIZE as i64 - 1) as usize;
                let src = sy * SIZE + sx;
                // Patch-major: grid cell (y / PATCH, x / PATCH), then the pixel in the patch.
                let cell = (y / PATCH) * GRID + x / PATCH;
                let within = (y % PATCH) * PATCH + x % PATCH;
                let o = base + (cell * PATCH * PATCH + within) * channels;
                for c in 0..3 {
                    images[o + c] = f32::from(s.rgb[3 * src + c]) / 255.0 - 0.5;
                }
                images[o + 3] = 2.0 * (x as f32 + 0.5) / SIZE as f32 - 1.0;
                images[o + 4] = 2.0 * (y as f32 + 0.5) / SIZE as f32 - 1.0;
                let mut next = 5;
                if inputs.depth {
                    let d = f64::from(s.depth_mm[src]) / 1000.0;
                    images[o + next] = ((d - DEPTH_MID) / DEPTH_SCALE) as f32;
                    next += 1;
                }
                if inputs.colour {
                    for slot in 0..SLOTS {
                        if let Some((_, c)) = s.words.get(slot).and_then(|&w| PALETTE.get(w)) {
                            images[o + next + slot] =
                                colour_match(&s.rgb[3 * src..3 * src + 3], *c);
                        }
                    }
                }
            }
        }
        cond.extend_from_slice(&s.cond);
        weights.extend(gaussian([s.pixel[0] + dx as f64, s.pixel[1] + dy as f64]));
        z.push(s.z as f32);
    }
    let n = idx.len();
    Ok(Batch {
        images: Tensor::from_vec(images, (n, GRID, GRID, PATCH * PATCH * channels), dev)?,
        cond: Tensor::from_vec(cond, (n, COND), dev)?,
        weights: Tensor::from_vec(weights, (n, MAP * MAP), dev)?,
        z: Tensor::from_vec(z, (n, 1), dev)?,
    })
}

/// The training loss and its two parts (cross-entropy, depth error in cm).
fn loss(net: &Net, batch: &Batch) -> candle_core::Result<(Tensor, f32, f32)> {
    let (logits, depth) = net.forward(&batch.images, &batch.cond, true)?;
    let logp = candle_nn::ops::log_softmax(&logits, D::Minus1)?;
    let ce = (logp * &batch.weights)?.sum(1)?.mean(0)?.neg()?;
    let dz = (depth.broadcast_sub(&batch.z)?.abs()? * &batch.weights)?
        .sum(1)?
        .mean(0)?;
    let dz_cm = (dz * 100.0)?;
    let total = (&ce + (&dz_cm * DEPTH_WEIGHT)?)?;
    Ok((total, ce.to_scalar::<f32>()?, dz_cm.to_scalar::<f32>()?))
}

fn quantile(values: &[f64], q: f64) -> f64 {
    let mut v = values.to_vec();
    v.sort_by(f64::total_cmp);
    if v.is_empty() {
        return f64::NAN;
    }
    v[((v.len() - 1) as f64 * q).round() as usize]
}

/// Bilinear read of a map at continuous map coordinates (cell centres at i + 0.5).
fn bilinear(map: &[f32], x: f64, y: f64) -> f64 {
    let fx = (x - 0.5).clamp(0.0, (MAP - 1) as f64);
    let fy = (y - 0.5).clamp(0.0, (MAP - 1) as f64);
    let (x0, y0) = (fx.floor() as usize, fy.floor() as usize);
    let (x1, y1) = ((x0 + 1).min(MAP - 1), (y0 + 1).min(MAP - 1));
    let (ax, ay) = (fx - x0 as f64, fy - y0 as f64);
    let at = |x: usize, y: usize| f64::from(map[y * MAP + x]);
    (1.0 - ay) * ((1.0 - ax) * at(x0, y0) + ax * at(x1, y0))
        + ay * ((1.0 - ax) * at(x0, y1) + ax * at(x1, y1))
}

/// The readout: peak of the logits, then the softmax-weighted mean over a window; map coords.
fn readout(logits: &[f32], radius: usize) -> (f64, f64) {
    let (mut best, mut bi) = (f32::NEG_INFINITY, 0);
    for (i, &v) in logits.iter().enumerate() {
        if v > best {
            best = v;
            bi = i;
        }
    }
    let (px, py) = (bi % MAP, bi / MAP);
    let r = radius as i64;
    let (mut sw, mut sx, mut sy) = (0.0, 0.0, 0.0);
    for y in (py as i64 - r).max(0)..=(py as i64 + r).min(MAP as i64 - 1) {
        for x in (px as i64 - r).max(0)..=(px as i64 + r).min(MAP as i64 - 1) {
            let w = f64::from(logits[y as usize * MAP + x as usize] - best).exp();
            sw += w;
            sx += w * (x as f64 + 0.5);
            sy += w * (y as f64 + 0.5);
        }
    }
    (sx / sw, sy / sw)
}

#[derive(Default)]
struct Errors {
    cm: Vec<f64>,
    px: Vec<f64>,
    depth_cm: Vec<f64>,
    true_pixel_cm: Vec<f64>,
    true_depth_cm: Vec<f64>,
    /// The 3-D errors by keyframe index.
    by_keyframe: Vec<Vec<f64>>,
}

fn distance(a: [f64; 3], b: [f64; 3]) -> f64 {
    (0..3).map(|i| (a[i] - b[i]).powi(2)).sum::<f64>().sqrt()
}

/// Held-out errors per task.
fn evaluate(
    net: &Net,
    data: &[Sample],
    camera: &Camera,
    inputs: Inputs,
    radii: &[usize],
    dev: &Device,
) -> Res<Vec<Vec<Errors>>> {
    let mut by_radius: Vec<Vec<Errors>> = radii
        .iter()
        .map(|_| (0..Task::ALL.len()).map(|_| Errors::default()).collect())
        .collect();
    let idx: Vec<usize> = (0..data.len()).collect();
    for chunk in idx.chunks(64) {
        let b = batch(data, chunk, &vec![(0, 0); chunk.len()], inputs, dev)?;
        let (logits, depth) = net.forward(&b.images, &b.cond, false)?;
        let logits: Vec<Vec<f32>> = logits.to_vec2()?;
        let depth: Vec<Vec<f32>> = depth.to_vec2()?;
        for ((&i, l), d) in chunk.iter().zip(&logits).zip(&depth) {
            for (&radius, errors) in radii.iter().zip(by_radius.iter_mut()) {
                let s = &data[i];
                let (mx, my) = readout(l, radius);
                let pixel = Pixel::new(2.0 * mx, 2.0 * my);
                let z = bilinear(d, mx, my);
                let z_at_truth = bilinear(d, s.pixel[0] / 2.0, s.pixel[1] / 2.0);
                let truth = Pixel::new(s.pixel[0], s.pixel[1]);
                let e = &mut errors[s.task];
                let lift = |p: Pixel, z: f64| camera.unproject(p, z.max(0.05));
                let cm = 100.0 * distance(lift(pixel, z)?, s.position);
                e.cm.push(cm);
                if e.by_keyframe.len() <= s.keyframe {
                    e.by_keyframe.resize(s.keyframe + 1, Vec::new());
                }
                e.by_keyframe[s.keyframe].push(cm);
                e.true_pixel_cm
                    .push(100.0 * distance(lift(truth, z_at_truth)?, s.position));
                e.true_depth_cm
                    .push(100.0 * distance(lift(pixel, s.z)?, s.position));
                e.px.push(((pixel.x - truth.x).powi(2) + (pixel.y - truth.y).powi(2)).sqrt());
                e.depth_cm.push(100.0 * (z - s.z).abs());
            }
        }
    }
    Ok(by_radius)
}

/// Checks once that every trainable variable gets a non-zero gradient.
fn check_gradients(vars: &[(String, candle_core::Var)], grads: &candle_core::backprop::GradStore) {
    let mut dead = Vec::new();
    for (name, var) in vars {
        let norm = grads
            .get(var.as_tensor())
            .and_then(|g| g.sqr().ok()?.sum_all().ok()?.to_scalar::<f32>().ok())
            .unwrap_or(0.0);
        if norm.is_nan() || norm <= 0.0 {
            dead.push(name.clone());
        }
    }
    if dead.is_empty() {
        println!(
            "gradient check: all {} trainable tensors get a non-zero gradient",
            vars.len()
        );
    } else {
        println!("gradient check: NO gradient for {dead:?}");
    }
}

fn main() -> Res<()> {
    let args: Vec<String> = std::env::args().collect();
    if args.len() < 4 {
        return Err(
            "usage: keyframe_perception TASKS|all|first4 KEYFRAMES_PER_TASK STEPS [BATCH]".into(),
        );
    }
    let tasks: Vec<Task> = match args[1].as_str() {
        "all" => Task::ALL.to_vec(),
        "first4" => vec![
            Task::ReachTarget,
            Task::PickAndLift,
            Task::Destack,
            Task::OpenDrawer,
        ],
        list => list.split(',').map(str::parse).collect::<Result<_, _>>()?,
    };
    let per_task: usize = args[2].parse()?;
    let steps: usize = args[3].parse()?;
    let batch_size: usize = args.get(4).map_or(Ok(32), |s| s.parse())?;
    let test_scenes: u64 = env_or("KP_TEST", 50);
    let inputs = Inputs {
        depth: env_or("KP_DEPTH", 1) != 0,
        colour: env_or("KP_COLOUR", 0) != 0,
    };
    let shift: i64 = env_or("KP_SHIFT", 0);
    let radius: usize = env_or("KP_WINDOW", 2);
    let lr: f64 = env_or("KP_LR", 2e-3);
    println!(
        "tasks {:?}, {per_task} training keyframes per task, {steps} steps of batch {batch_size}, \
         {test_scenes} held-out scenes per task; depth input {}, colour-match input {}, shift {shift} px, \
         readout window {radius}, lr {lr}",
        tasks.iter().map(|t| t.name()).collect::<Vec<_>>(),
        inputs.depth,
        inputs.colour
    );

    let started = Instant::now();
    let (mut train, mut test) = (Vec::new(), Vec::new());
    let (mut train_stats, mut test_stats) = (DataStats::default(), DataStats::default());
    for &task in &tasks {
        let t0 = Instant::now();
        let n0 = train.len();
        let scenes0 = train_stats.scenes;
        train.extend(build(task, 0, 0, Some(per_task), &mut train_stats)?);
        let used = train_stats.scenes - scenes0;
        let m0 = test.len();
        test.extend(build(task, 2_000_000, test_scenes, None, &mut test_stats)?);
        println!(
            "{}: {} training keyframes from {used} scenes and {} held-out keyframes in {:.1} s",
            task.name(),
            train.len() - n0,
            test.len() - m0,
            t0.elapsed().as_secs_f64()
        );
    }
    for (what, s) in [("training", &train_stats), ("held-out", &test_stats)] {
        println!(
            "{what}: {} scenes, {} hold keyframes skipped, {} keyframes after an early end \
             dropped, {} keyframes outside the frame (kept, target clamped)",
            s.scenes, s.holds, s.cut, s.out_of_frame
        );
    }
    let data_s = started.elapsed().as_secs_f64();
    println!("data: {data_s:.1} s");

    if inputs.colour {
        // Does the colour-match channel find the named object? The centroid of the pixels that
        // match the first named colour (> 0.5), against keyframe 0's pixel.
        for (t, task) in Task::ALL.iter().enumerate() {
            let mut d = Vec::new();
            for s in test.iter().filter(|s| s.task == t && s.keyframe == 0) {
                let Some((_, c)) = s.words.first().and_then(|&w| PALETTE.get(w)) else {
                    continue;
                };
                let (mut n, mut sx, mut sy) = (0.0, 0.0, 0.0);
                for (i, px) in s.rgb.chunks(3).enumerate() {
                    if colour_match(px, *c) > 0.5 {
                        n += 1.0;
                        sx += (i % SIZE) as f64 + 0.5;
                        sy += (i / SIZE) as f64 + 0.5;
                    }
                }
                if n > 0.0 {
                    d.push(((sx / n - s.pixel[0]).powi(2) + (sy / n - s.pixel[1]).powi(2)).sqrt());
                }
            }
            if !d.is_empty() {
                println!(
                    "{}: the first named colour's matching pixels centre {:.1} px (median, {} \
                     frames) from keyframe 0's pixel",
                    task.name(),
                    quantile(&d, 0.5),
                    d.len()
                );
            }
        }
    }
    let by_task: Vec<Vec<usize>> = (0..Task::ALL.len())
        .map(|t| (0..train.len()).filter(|&i| train[i].task == t).collect())
        .filter(|v: &Vec<usize>| !v.is_empty())
        .collect();
    let dev = Device::Cpu;
    let camera = *Env::new(EnvConfig::default())?.camera();
    let varmap = VarMap::new();
    let vb = VarBuilder::from_varmap(&varmap, DType::F32, &dev);
    let net = Net::new(vb, inputs.channels())?;
    let mut trainable: Vec<(String, candle_core::Var)> = varmap
        .data()
        .lock()
        .unwrap()
        .iter()
        .map(|(n, v)| (n.clone(), v.clone()))
        .collect();
    trainable.sort_by(|a, b| a.0.cmp(&b.0));
    let parameters: usize = trainable.iter().map(|(_, v)| v.elem_count()).sum();
    println!("{parameters} parameters in {} tensors", trainable.len());
    let mut opt = AdamW::new(
        trainable.iter().map(|(_, v)| v.clone()).collect(),
        ParamsAdamW {
            lr,
            weight_decay: 1e-4,
            ..ParamsAdamW::default()
        },
    )?;
    let mut rng = SimRng::new(7);
    let t_train = Instant::now();
    let (mut ce_sum, mut dz_sum, mut n_sum) = (0.0, 0.0, 0);
    for step in 0..steps {
        let warm = 50.min(steps / 10).max(1);
        let rate = if step < warm {
            lr * (step + 1) as f64 / warm as f64
        } else {
            let p = (step - warm) as f64 / (steps - warm).max(1) as f64;
            lr * (0.02 + 0.98 * 0.5 * (1.0 + (std::f64::consts::PI * p).cos()))
        };
        opt.set_learning_rate(rate);
        // Task-balanced: a task, then one of its keyframes.
        let idx: Vec<usize> = (0..batch_size)
            .map(|_| {
                let of_task = &by_task[rng.below(by_task.len())];
                of_task[rng.below(of_task.len())]
            })
            .collect();
        let shifts: Vec<(i64, i64)> = (0..batch_size)
            .map(|_| {
                if shift == 0 {
                    (0, 0)
                } else {
                    let span = (2 * shift + 1) as usize;
                    (
                        rng.below(span) as i64 - shift,
                        rng.below(span) as i64 - shift,
                    )
                }
            })
            .collect();
        let b = batch(&train, &idx, &shifts, inputs, &dev)?;
        let (total, ce, dz) = loss(&net, &b)?;
        let grads = total.backward()?;
        if step == 0 {
            check_gradients(&trainable, &grads);
        }
        opt.step(&grads)?;
        ce_sum += f64::from(ce);
        dz_sum += f64::from(dz);
        n_sum += 1;
        if (step + 1) % 100 == 0 || step + 1 == steps {
            println!(
                "step {}: cross-entropy {:.3}, depth error {:.2} cm (means over the last {n_sum} \
                 steps), {:.0} s",
                step + 1,
                ce_sum / f64::from(n_sum),
                dz_sum / f64::from(n_sum),
                t_train.elapsed().as_secs_f64()
            );
            (ce_sum, dz_sum, n_sum) = (0.0, 0.0, 0);
        }
    }
    let train_s = t_train.elapsed().as_secs_f64();
    let radii = [0, 1, 2, 3, 4];
    let by_radius = evaluate(&net, &test, &camera, inputs, &radii, &dev)?;
    println!("\nreadout windows, all held-out keyframes:");
    for (r, errors) in radii.iter().zip(&by_radius) {
        let cm: Vec<f64> = errors.iter().flat_map(|e| e.cm.iter().copied()).collect();
        let px: Vec<f64> = errors.iter().flat_map(|e| e.px.iter().copied()).collect();
        println!(
            "radius {r}: 3-D median {:.2} cm, p90 {:.2} cm; pixel median {:.2} px, p90 {:.2} px",
            quantile(&cm, 0.5),
            quantile(&cm, 0.9),
            quantile(&px, 0.5),
            quantile(&px, 0.9)
        );
    }
    let errors = &by_radius[radii.iter().position(|&r| r == radius).unwrap_or(2)];
    println!(
        "\nheld-out keyframes (seeds from 2 000 000), after {steps} steps of batch {batch_size} \
         ({:.1} min of training, {:.1} min of data):",
        train_s / 60.0,
        data_s / 60.0
    );
    println!(
        "| task | keyframes | 3-D median cm | 3-D p90 cm | pixel median px | pixel p90 px | \
         depth median cm | 3-D median, true pixel | 3-D median, true depth |"
    );
    println!("| --- | --- | --- | --- | --- | --- | --- | --- | --- |");
    let mut all = Errors::default();
    for (t, e) in errors.iter().enumerate() {
        if e.cm.is_empty() {
            continue;
        }
        print_row(Task::ALL[t].name(), e);
        all.cm.extend(&e.cm);
        all.px.extend(&e.px);
        all.depth_cm.extend(&e.depth_cm);
        all.true_pixel_cm.extend(&e.true_pixel_cm);
        all.true_depth_cm.extend(&e.true_depth_cm);
    }
    print_row("all", &all);
    println!("\n3-D error by keyframe index (median cm, keyframes):");
    for (t, e) in errors.iter().enumerate() {
        let parts: Vec<String> = e
            .by_keyframe
            .iter()
            .enumerate()
            .filter(|(_, v)| !v.is_empty())
            .map(|(k, v)| format!("k{k} {:.1} ({})", quantile(v, 0.5), v.len()))
            .collect();
        if !parts.is_empty() {
            println!("{}: {}", Task::ALL[t].name(), parts.join(", "));
        }
    }
    Ok(())
}

fn print_row(name: &str, e: &Errors) {
    println!(
        "| {name} | {} | {:.2} | {:.2} | {:.2} | {:.2} | {:.2} | {:.2} | {:.2} |",
        e.cm.len(),
        quantile(&e.cm, 0.5),
        quantile(&e.cm, 0.9),
        quantile(&e.px, 0.5),
        quantile(&e.px, 0.9),
        quantile(&e.depth_cm, 0.5),
        quantile(&e.true_pixel_cm, 0.5),
        quantile(&e.true_depth_cm, 0.5),
    );
}
