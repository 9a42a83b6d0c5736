//! The keyframe network: the U-Net, its inputs, its loss, and its files.
use std::collections::BTreeMap;
use std::path::Path;
use std::sync::atomic::{AtomicBool, Ordering};

use candle_core::{Device, Module, Tensor, Var, D};
use candle_nn::{linear, Linear};
use rayon::prelude::*;

use llarva_nn::{
    read_safetensors, safetensors_bytes, write_atomic, write_json, ParamStore, Trainable,
};
use llarva_nn::{NnError, Result};

use llarva_kernels::conv::{keyframe_unet, UnetDims};

use crate::layers::{pointwise, upsample2_plus, BatchNormNhwc, ConvBlock, ConvKernels};
use crate::readout::{observed_depth, only, read_out, sigmoid, Inputs, QueryMaps};
use crate::*;

/// The maps and logits of one forward pass.
pub(crate) struct Outputs {
    /// `(batch, map * map)` each.
    logits: Tensor,
    pub(crate) depth: Tensor,
    /// The angle, or with [`KeyframeConfig::yaw_vector`] cos 2ψ.
    yaw: Tensor,
    /// sin 2ψ, with [`KeyframeConfig::yaw_vector`].
    yaw_sin: Option<Tensor>,
    /// `(batch, 2)`: hold, gripper open.
    heads: Tensor,
}

/// The keyframe model: where the tool should go next, found in one camera frame.
///
/// In keyframe (next-best-pose) control a policy names the next pose of the tool centre point
/// and the gripper, and the simulator's planner moves the arm there. An episode is then a
/// handful of decisions, and success rests on perception: the expert's own keyframes executed
/// with 1 cm of noise per axis still solve 95 % of the simulator's tasks. This model is
/// built for that measure. It reads the frame (colour, pixel coordinates and, by default, the
/// rendered depth), the task's words and the keyframe's index in the episode, and writes dense
/// maps over a 64 x 64 grid of the image:
///
/// - a **heat map** whose peak is the pixel the keyframe's TCP position projects to (trained by
///   cross-entropy between its spatial softmax and a Gaussian at the true pixel: a dense
///   target that binds the colour word within minutes, where regressing 3-D positions learnt
///   nothing in this project's experiments);
/// - a **depth map**: the keyframe's depth along the camera's optical axis, read where the heat
///   map peaks, so that the pixel lifts to 3-D (`Camera::unproject` in llarva-trace);
/// - a **yaw map**: the grasp's turn about the vertical at that place;
///
/// and two logits from the conditioning alone: whether the keyframe *holds* the TCP where it is
/// (the gripper closes or opens in place) and whether the gripper is open during it.
///
/// The network is a small U-Net over 4 x 4 pixel patches (space to depth: 32 x 32 cells), two
/// stride-2 blocks down to 8 x 8 and back up with skip sums, every block a 3 x 3 convolution,
/// BatchNormNhwc and ReLU; FiLM (a per-channel scale and shift from a two-layer MLP of the
/// conditioning) after five of them; each cell writes its 2 x 2 sub-cells of every map (depth
/// to space). The conditioning is a bag of the task's words ([`KeyframeConfig::task_words`]),
/// the keyframe's index (one-hot), and the description's *slot words* (colours, drawer names)
/// in the order they are said, so that "push the red button, then the blue one" tells the
/// first button from the second. Where [`KeyframeConfig::word_colours`] gives a slot word's
/// colour, an input channel per slot says how well each pixel matches it under shading: the
/// measured difference between finding a target sphere among distractors (2.6 cm) and not
/// (17.6 cm) in the project's perception probe.
///
/// This model has no camera: it answers in pixels and depth, and the caller (llarva-bridge,
/// which knows the simulator's camera) lifts them to a pose.
///
/// A saved model is a folder: [`KEYFRAME_CONFIG`] and [`KEYFRAME_WEIGHTS`] (the weights and
/// the BatchNormNhwc running statistics).
pub struct KeyframeNet {
    config: KeyframeConfig,
    store: ParamStore,
    device: Device,
    training: AtomicBool,
    /// Whether the layers run the plain-op reference ([`ConvKernels::Reference`]).
    reference: AtomicBool,
    embed: Linear,
    embed_bn: BatchNormNhwc,
    e2: ConvBlock,
    d2: ConvBlock,
    d3: ConvBlock,
    d4: ConvBlock,
    u16: ConvBlock,
    u32: ConvBlock,
    head: Linear,
    film1: Linear,
    film2: Linear,
    cond_head: Linear,
}

impl std::fmt::Debug for KeyframeNet {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("KeyframeNet")
            .field("config", &self.config)
            .finish_non_exhaustive()
    }
}

impl KeyframeNet {
    /// A new model with weights drawn from `seed`.
    ///
    /// # Errors
    /// [`NnError::Config`] for sizes that do not fit together.
    pub fn new(config: KeyframeConfig, seed: u64, device: &Device) -> Result<KeyframeNet> {
        KeyframeNet::build(config, ParamStore::random(seed, true), device)
    }

    fn build(config: KeyframeConfig, store: ParamStore, device: &Device) -> Result<KeyframeNet> {
        config.validate()?;
        let vb = store.var_builder(device);
        let w = config.width;
        let sub = config.map_size / config.grid();
        let inputs = config.patch * config.patch * config.channels();
        Ok(KeyframeNet {
            embed: linear(inputs, w, vb.pp("embed"))?,
            embed_bn: BatchNormNhwc::new(vb.pp("embed_bn"), w)?,
            e2: ConvBlock::new(vb.pp("e2"), w, w, 1)?,
            d2: ConvBlock::new(vb.pp("d2"), w, w, 2)?,
            d3: ConvBlock::new(vb.pp("d3"), w, w, 2)?,
            d4: ConvBlock::new(vb.pp("d4"), w, w, 1)?,
            u16: ConvBlock::new(vb.pp("u16"), w, w, 1)?,
            u32: ConvBlock::new(vb.pp("u32"), w, w, 1)?,
            head: linear(w, config.maps() * sub * sub, vb.pp("head"))?,
            film1: linear(config.condition_len(), COND_HIDDEN, vb.pp("film1"))?,
            film2: linear(COND_HIDDEN, 2 * FILMED * w, vb.pp("film2"))?,
            cond_head: linear(COND_HIDDEN, 2, vb.pp("cond_head"))?,
            config,
            store,
            device: device.clone(),
            training: AtomicBool::new(false),
            reference: AtomicBool::new(false),
        })
    }

    /// The configuration.
    pub fn config(&self) -> &KeyframeConfig {
        &self.config
    }

    /// Which implementation the layers run (the fused ops unless set otherwise).
    pub fn kernels(&self) -> ConvKernels {
        if self.reference.load(Ordering::Relaxed) {
            ConvKernels::Reference
        } else {
            ConvKernels::Fused
        }
    }

    /// Makes the layers run `kernels` from the next forward pass on.
    pub fn set_kernels(&self, kernels: ConvKernels) {
        self.reference
            .store(kernels == ConvKernels::Reference, Ordering::Relaxed);
    }

    /// Trainable parameters.
    pub fn parameter_count(&self) -> usize {
        self.store.vars().iter().map(|v| v.elem_count()).sum()
    }

    fn batch_norms(&self) -> [(&'static str, &BatchNormNhwc); 7] {
        [
            ("embed_bn", &self.embed_bn),
            ("e2.bn", self.e2.batch_norm()),
            ("d2.bn", self.d2.batch_norm()),
            ("d3.bn", self.d3.batch_norm()),
            ("d4.bn", self.d4.batch_norm()),
            ("u16.bn", self.u16.batch_norm()),
            ("u32.bn", self.u32.batch_norm()),
        ]
    }

    /// Every weight and running statistic, current values.
    ///
    /// # Errors
    /// Only on backend failure.
    pub fn tensors(&self) -> Result<BTreeMap<String, Tensor>> {
        let mut out = self.store.tensors()?;
        for (name, bn) in self.batch_norms() {
            let running = bn.running();
            out.insert(format!("{name}.running_mean"), running.0.copy()?);
            out.insert(format!("{name}.running_var"), running.1.copy()?);
        }
        Ok(out)
    }

    /// Saves the model to `dir` ([`KEYFRAME_CONFIG`], [`KEYFRAME_WEIGHTS`]), each file
    /// atomically.
    ///
    /// # Errors
    /// [`NnError::Io`] naming the file.
    pub fn save(&self, dir: impl AsRef<Path>) -> Result<()> {
        let dir = dir.as_ref();
        std::fs::create_dir_all(dir).map_err(|e| NnError::io(dir, e))?;
        write_json(&dir.join(KEYFRAME_CONFIG), &self.config)?;
        let path = dir.join(KEYFRAME_WEIGHTS);
        write_atomic(&path, &safetensors_bytes(&self.tensors()?, &path)?)
    }

    /// Whether `dir` holds a saved keyframe model.
    pub fn is_saved_in(dir: &Path) -> bool {
        dir.join(KEYFRAME_CONFIG).is_file()
    }

    /// Loads a model saved by [`KeyframeNet::save`]; `trainable` makes its weights variables.
    ///
    /// # Errors
    /// [`NnError::Io`] or [`NnError::Json`] naming the file, or its refusal
    /// ([`llarva_nn::inside_folder`], [`llarva_nn::read_text_capped`]) when it leads out of the
    /// folder, is not a regular file or is too large; a missing or misshapen weight as a tensor
    /// error naming it.
    pub fn load(dir: impl AsRef<Path>, trainable: bool, device: &Device) -> Result<KeyframeNet> {
        let dir = dir.as_ref();
        // Both files inside the folder, regular, the config read under a cap (issue 42).
        let path = dir.join(KEYFRAME_CONFIG);
        let text = llarva_nn::read_folder_text(dir, KEYFRAME_CONFIG, llarva_nn::MAX_JSON_BYTES)?;
        let config: KeyframeConfig =
            serde_json::from_str(&text).map_err(|source| NnError::Json { path, source })?;
        let weights = llarva_nn::inside_folder(dir, KEYFRAME_WEIGHTS)?;
        let mut tensors = read_safetensors(&weights, device)?;
        let mut running = BTreeMap::new();
        tensors.retain(|name, t| {
            if name.ends_with(".running_mean") || name.ends_with(".running_var") {
                running.insert(name.clone(), t.clone());
                false
            } else {
                true
            }
        });
        let net = KeyframeNet::build(config, ParamStore::from_tensors(tensors, trainable), device)?;
        for (name, bn) in net.batch_norms() {
            let mut get = |what: &str| {
                let key = format!("{name}.{what}");
                running.remove(&key).ok_or_else(|| {
                    NnError::Config(format!(
                        "{}: the keyframe model has no tensor {key}",
                        dir.join(KEYFRAME_WEIGHTS).display()
                    ))
                })
            };
            let (mean, var) = (get("running_mean")?, get("running_var")?);
            if mean.dims() != [net.config.width] || var.dims() != [net.config.width] {
                return Err(NnError::Config(format!(
                    "{}: {name}'s running statistics are not {} wide",
                    dir.join(KEYFRAME_WEIGHTS).display(),
                    net.config.width
                )));
            }
            *bn.running() = (mean, var);
        }
        Ok(net)
    }

    /// Resumes training from a checkpoint that [`Trainer::save_checkpoint`](llarva_nn::Trainer)
    /// wrote for a keyframe model: the model (trainable) and the trainer at the saved step.
    /// A checkpoint interrupted while it was being replaced is recovered first. `None` when
    /// `dir` holds no checkpoint.
    ///
    /// # Errors
    /// As [`KeyframeNet::load`] and [`Trainer::resume_for`](llarva_nn::Trainer::resume_for).
    pub fn resume(
        dir: &Path,
        device: &Device,
    ) -> Result<Option<(KeyframeNet, llarva_nn::Trainer)>> {
        llarva_nn::recover_checkpoint(dir)?;
        if !KeyframeNet::is_saved_in(dir) {
            return Ok(None);
        }
        let net = KeyframeNet::load(dir, true, device)?;
        let trainer = llarva_nn::Trainer::resume_for(&net, dir, device)?;
        Ok(Some((net, trainer)))
    }

    /// Checks a query against the configuration.
    fn check(&self, q: &KeyframeQuery<'_>) -> Result<()> {
        let n = self.config.image_size as u32;
        if q.rgb.dimensions() != (n, n) {
            return Err(NnError::Data(format!(
                "the keyframe model reads {n} x {n} frames, this one is {} x {}",
                q.rgb.width(),
                q.rgb.height()
            )));
        }
        if self.config.depth_input {
            match q.depth_m {
                None => {
                    return Err(NnError::Data(
                        "the keyframe model reads the depth image, and none was given".into(),
                    ))
                }
                Some(d) if d.len() != (n * n) as usize => {
                    return Err(NnError::Data(format!(
                        "the depth image has {} values, the frame {} pixels",
                        d.len(),
                        n * n
                    )))
                }
                Some(_) => {}
            }
        }
        if self.config.first_frame {
            match q.first_rgb {
                None => return Err(NnError::Data(
                    "the keyframe model reads the episode's first frame too, and none was given"
                        .into(),
                )),
                Some(first) if first.dimensions() != (n, n) => {
                    return Err(NnError::Data(format!(
                        "the keyframe model reads {n} x {n} frames, the first frame is {} x {}",
                        first.width(),
                        first.height()
                    )))
                }
                Some(_) => {}
            }
            if self.config.depth_input
                && q.first_depth_m.is_none_or(|d| d.len() != (n * n) as usize)
            {
                return Err(NnError::Data(format!(
                    "the keyframe model reads the first frame's depth image too: {n} x {n} values"
                )));
            }
        }
        if self.config.height_reading.is_some() {
            let want = 2 * self.config.map_size * self.config.map_size;
            match q.ray_depths_m {
                None => return Err(NnError::Data(
                    "the keyframe model reads heights along the camera's rays, and no ray depths were given"
                        .into(),
                )),
                Some(r) if r.len() != want => {
                    return Err(NnError::Data(format!(
                        "the ray depths have {} values, the model's {} x {} map needs {want}",
                        r.len(),
                        self.config.map_size,
                        self.config.map_size
                    )))
                }
                Some(_) => {}
            }
        }
        Ok(())
    }

    /// The network's input `(b, grid, grid, patch * patch * channels)`, patch-major, and the
    /// conditioning `(b, condition_len)`.
    pub(crate) fn inputs(&self, queries: &[KeyframeQuery<'_>]) -> Result<Inputs> {
        let c = &self.config;
        let (size, patch, grid) = (c.image_size, c.patch, c.grid());
        let channels = c.channels();
        let plane = size * size;
        let mut images = vec![0f32; queries.len() * channels * plane];
        let mut cond = Vec::with_capacity(queries.len() * c.condition_len());
        let map = c.map_size;
        let mut observed = Vec::new();
        let mut rays = Vec::new();
        let mut slot_colours = Vec::with_capacity(queries.len());
        for q in queries {
            self.check(q)?;
            if let (Some(_), Some(r)) = (c.height_reading, q.ray_depths_m) {
                rays.extend_from_slice(r);
            }
            if let (true, Some(depth)) = (c.depth_residual, q.depth_m) {
                observed.extend(observed_depth(depth, size, map, c.depth_far_m));
            }
            let colours: Vec<Option<[u8; 3]>> = if c.word_colours.is_empty() {
                Vec::new()
            } else {
                let said = c.slots_of(q.description);
                (0..c.slots)
                    .map(|s| {
                        said.get(s)
                            .and_then(|&w| c.word_colours.get(&c.slot_words[w]).copied())
                    })
                    .collect()
            };
            cond.extend(c.condition(q.description, q.keyframe));
            slot_colours.push(colours);
        }
        // Each image's channels are its own: filled in parallel (the colour matches' exp
        // per pixel and slot made this a single-threaded tenth of a training step).
        images
            .par_chunks_mut(channels * plane)
            .zip(queries.par_iter().zip(slot_colours.par_iter()))
            .for_each(|(images, (q, colours))| {
                // Each frame: its image and depth, where its RGB goes and where its depth and colour
                // matches follow. The current frame's RGB is followed by x and y; the first
                // frame's channels come after all of the current frame's.
                let mut frames = vec![(q.rgb, q.depth_m, 0, BASE_CHANNELS)];
                if c.first_frame {
                    if let Some(first) = q.first_rgb {
                        let at = BASE_CHANNELS - 3 + c.frame_channels();
                        frames.push((first, q.first_depth_m, at, at + 3));
                    }
                }
                for (rgb_image, depth_m, rgb_at, rest_at) in frames {
                    let raw = rgb_image.as_raw();
                    for y in 0..size {
                        for x in 0..size {
                            let src = y * size + x;
                            let cell = (y / patch) * grid + x / patch;
                            let within = (y % patch) * patch + x % patch;
                            let o = (cell * patch * patch + within) * channels;
                            let rgb = [raw[3 * src], raw[3 * src + 1], raw[3 * src + 2]];
                            for (k, v) in rgb.iter().enumerate() {
                                images[o + rgb_at + k] = f32::from(*v) / 255.0 - 0.5;
                            }
                            if rgb_at == 0 {
                                images[o + 3] = 2.0 * (x as f32 + 0.5) / size as f32 - 1.0;
                                images[o + 4] = 2.0 * (y as f32 + 0.5) / size as f32 - 1.0;
                            }
                            let mut next = rest_at;
                            if let (true, Some(depth)) = (c.depth_input, depth_m) {
                                let d = f64::from(depth[src]);
                                let d = if d.is_finite() { d } else { c.depth_far_m };
                                let d = d.clamp(0.0, c.depth_far_m);
                                images[o + next] = ((d - c.depth_mid_m) / c.depth_scale_m) as f32;
                                next += 1;
                            }
                            for (s, colour) in colours.iter().enumerate() {
                                if let Some(colour) = colour {
                                    images[o + next + s] = colour_match(rgb, *colour);
                                }
                            }
                        }
                    }
                }
            });
        let n = queries.len();
        Ok(Inputs {
            image: Tensor::from_vec(
                images,
                (n, grid, grid, patch * patch * channels),
                &self.device,
            )?,
            cond: Tensor::from_vec(cond, (n, c.condition_len()), &self.device)?,
            observed: if c.depth_residual {
                Some(Tensor::from_vec(observed, (n, map * map), &self.device)?)
            } else {
                None
            },
            rays: if c.height_reading.is_some() {
                let r = Tensor::from_vec(rays, (n, 2, map * map), &self.device)?;
                Some((
                    r.narrow(1, 0, 1)?.squeeze(1)?,
                    r.narrow(1, 1, 1)?.squeeze(1)?,
                ))
            } else {
                None
            },
        })
    }

    /// The trunk (embedding to head) as one fused op: `(b, grid, grid, head outputs)`.
    fn trunk_fused(&self, x: &Tensor, f: &Tensor, train: bool) -> Result<Tensor> {
        let mut params = vec![self.embed.weight().flatten_all()?];
        params.extend(self.embed.bias().cloned());
        params.extend(self.embed_bn.affine().into_iter().cloned());
        for block in [&self.e2, &self.d2, &self.d3, &self.d4, &self.u16, &self.u32] {
            params.extend(block.parameters()?);
        }
        params.push(self.head.weight().flatten_all()?);
        params.extend(self.head.bias().cloned());
        let packed = Tensor::cat(&params, 0)?;
        let dims = UnetDims {
            grid: self.config.grid(),
            inputs: x.dim(3)?,
            width: self.config.width,
            outputs: self.head.weight().dim(0)?,
        };
        let norms = self.batch_norms();
        let running = if train {
            None
        } else {
            Some(
                norms
                    .iter()
                    .map(|(_, bn)| bn.running_values())
                    .collect::<candle_core::Result<Vec<_>>>()?,
            )
        };
        let (out, stats) = keyframe_unet(x, &packed, f, dims, running.as_deref())?;
        for ((_, bn), (mean, var)) in norms.iter().zip(stats.into_iter().flatten()) {
            bn.update_running_from(mean, var)?;
        }
        Ok(out)
    }

    /// The trunk layer by layer ([`ConvKernels::Layers`] or [`ConvKernels::Reference`]).
    fn trunk_layers(&self, x: &Tensor, f: &Tensor, train: bool, k: ConvKernels) -> Result<Tensor> {
        let w = self.config.width;
        // Each FiLMed block's (scale - 1, shift), `(b, 2w)`, in the order the blocks run.
        let films: Vec<Tensor> = (0..FILMED)
            .map(|i| f.narrow(1, 2 * w * i, 2 * w))
            .collect::<candle_core::Result<_>>()?;
        let e = pointwise(&self.embed, x)?;
        let h =
            self.embed_bn
                .forward_relu(&e, train, Some(&films[0]), k != ConvKernels::Reference)?;
        let h32 = self.e2.forward(&h, train, Some(&films[1]), k)?;
        let h16 = self.d2.forward(&h32, train, Some(&films[2]), k)?;
        let h8 = self.d3.forward(&h16, train, None, k)?;
        let h8 = self.d4.forward(&h8, train, Some(&films[3]), k)?;
        let u = self
            .u16
            .forward(&upsample2_plus(&h8, &h16, k)?, train, None, k)?;
        let u = self
            .u32
            .forward(&upsample2_plus(&u, &h32, k)?, train, Some(&films[4]), k)?;
        Ok(pointwise(&self.head, &u)?)
    }

    pub(crate) fn forward(&self, inputs: &Inputs) -> Result<Outputs> {
        let (x, cond) = (&inputs.image, &inputs.cond);
        let train = self.training.load(Ordering::Relaxed);
        let b = x.dim(0)?;
        let hidden = self.film1.forward(cond)?.relu()?;
        let f = self.film2.forward(&hidden)?;
        let heads = self.cond_head.forward(&hidden)?;
        let k = self.kernels();
        let out = if k == ConvKernels::Fused {
            self.trunk_fused(x, &f, train)?
        } else {
            self.trunk_layers(x, &f, train, k)?
        };
        let (grid, map) = (self.config.grid(), self.config.map_size);
        let sub = map / grid;
        // Depth to space: cell (i, j)'s sub-cell (a, c) is map cell (sub i + a, sub j + c).
        let to_map = |k: usize| -> candle_core::Result<Tensor> {
            out.narrow(3, k * sub * sub, sub * sub)?
                .reshape((b, grid, grid, sub, sub))?
                .permute((0, 1, 3, 2, 4))?
                .contiguous()?
                .reshape((b, map * map))
        };
        let c = &self.config;
        let mut depth = match (c.height_reading, &inputs.rays) {
            (Some(h), Some((plane, per_m))) => {
                let height = ((to_map(1)? * h.scale_m)? + h.mid_m)?;
                (plane + (per_m * height)?)?
            }
            _ => ((to_map(1)? * c.depth_scale_m)? + c.depth_mid_m)?,
        };
        if let Some(observed) = &inputs.observed {
            let near = (observed + (to_map(3)? * c.depth_scale_m)?)?;
            let gate = candle_nn::ops::sigmoid(&to_map(4)?)?;
            depth = ((&near - &depth)? * gate)?.add(&depth)?;
        }
        Ok(Outputs {
            logits: to_map(0)?,
            depth,
            yaw: to_map(2)?,
            yaw_sin: if c.yaw_vector {
                Some(to_map(c.maps() - 1)?)
            } else {
                None
            },
            heads,
        })
    }

    /// Reads out the next keyframe for each query.
    ///
    /// # Errors
    /// [`NnError::Data`] for a frame of the wrong size or a missing depth image.
    pub fn predict_many(&self, queries: &[KeyframeQuery<'_>]) -> Result<Vec<KeyframeReadout>> {
        Ok(self
            .query_maps(queries)?
            .iter()
            .map(|m| read_out(&self.config, m))
            .collect())
    }

    /// The maps and head logits of each query, as [`read_out`] reads them.
    pub(crate) fn query_maps(&self, queries: &[KeyframeQuery<'_>]) -> Result<Vec<QueryMaps>> {
        if queries.is_empty() {
            return Ok(Vec::new());
        }
        let out = self.forward(&self.inputs(queries)?)?;
        let logits: Vec<Vec<f32>> = out.logits.to_vec2()?;
        let depth: Vec<Vec<f32>> = out.depth.to_vec2()?;
        let yaw: Vec<Vec<f32>> = out.yaw.to_vec2()?;
        let yaw_sin: Option<Vec<Vec<f32>>> = out.yaw_sin.map(|t| t.to_vec2()).transpose()?;
        let heads: Vec<Vec<f32>> = out.heads.to_vec2()?;
        let mut yaw_sin = yaw_sin.map(Vec::into_iter);
        Ok(logits
            .into_iter()
            .zip(depth)
            .zip(yaw)
            .zip(heads)
            .map(|(((logits, depth), yaw), heads)| QueryMaps {
                logits,
                depth,
                yaw,
                yaw_sin: yaw_sin.as_mut().and_then(Iterator::next),
                hold: sigmoid(heads[0]),
                gripper_open: sigmoid(heads[1]),
            })
            .collect())
    }

    /// Reads out the next keyframe for one query.
    ///
    /// # Errors
    /// As [`KeyframeNet::predict_many`].
    pub fn predict(&self, query: &KeyframeQuery<'_>) -> Result<KeyframeReadout> {
        only(self.predict_many(std::slice::from_ref(query))?)
    }

    /// The heat map of one query as probabilities over the `map_size`² cells, row-major (for
    /// pictures).
    ///
    /// # Errors
    /// As [`KeyframeNet::predict_many`].
    pub fn heat_map(&self, query: &KeyframeQuery<'_>) -> Result<Vec<f32>> {
        let out = self.forward(&self.inputs(std::slice::from_ref(query))?)?;
        Ok(candle_nn::ops::softmax_last_dim(&out.logits)?
            .squeeze(0)?
            .to_vec1()?)
    }

    /// A Gaussian over the map (sums to 1) at an image pixel, clamped into the map, with
    /// standard deviation `sigma` cells.
    fn gaussian(&self, pixel: [f64; 2], sigma: f64) -> Vec<f32> {
        let map = self.config.map_size;
        let scale = map as f64 / self.config.image_size as f64;
        let cx = (pixel[0] * scale).clamp(0.0, map as f64);
        let cy = (pixel[1] * scale).clamp(0.0, map as f64);
        let s2 = 2.0 * sigma.powi(2);
        let mut w: Vec<f64> = (0..map * map)
            .map(|i| {
                let dx = (i % map) as f64 + 0.5 - cx;
                let dy = (i / map) as f64 + 0.5 - cy;
                (-(dx * dx + dy * dy) / s2).exp()
            })
            .collect();
        let sum: f64 = w.iter().sum();
        w.iter_mut().for_each(|v| *v /= sum);
        w.into_iter().map(|v| v as f32).collect()
    }

    /// The training loss of a batch and its parts: heat-map cross-entropy, depth error (cm),
    /// yaw error (rad) and the heads' binary cross-entropy, the last four as plain numbers.
    ///
    /// # Errors
    /// As [`KeyframeNet::predict_many`]; [`NnError::Data`] for an empty batch.
    pub fn loss_parts(&self, batch: &[KeyframeExample]) -> Result<(Tensor, [f32; 4])> {
        if batch.is_empty() {
            return Err(NnError::Data("empty batch".into()));
        }
        let queries: Vec<KeyframeQuery<'_>> = batch.iter().map(KeyframeExample::query).collect();
        let out = self.forward(&self.inputs(&queries)?)?;
        let n = batch.len();
        let map = self.config.map_size;
        let c = &self.config;
        let depth_sigma = c.depth_sigma_cells.filter(|&s| s != c.sigma_cells);
        let mut weights = Vec::with_capacity(n * map * map);
        let mut depth_weights = Vec::with_capacity(depth_sigma.map_or(0, |_| n * map * map));
        let (mut z, mut yaw, mut yaw_sin, mut flags) =
            (Vec::new(), Vec::new(), Vec::new(), Vec::new());
        for e in batch {
            weights.extend(self.gaussian(e.target.pixel, c.sigma_cells));
            if let Some(sigma) = depth_sigma {
                depth_weights.extend(self.gaussian(e.target.pixel, sigma));
            }
            z.push(e.target.depth_m as f32);
            if self.config.yaw_vector {
                yaw.push((2.0 * e.target.yaw).cos() as f32);
                yaw_sin.push((2.0 * e.target.yaw).sin() as f32);
            } else {
                yaw.push(e.target.yaw as f32);
            }
            flags.push(f32::from(u8::from(e.target.hold)));
            flags.push(f32::from(u8::from(e.target.gripper_open)));
        }
        let dev = &self.device;
        let weights = Tensor::from_vec(weights, (n, map * map), dev)?;
        let depth_weights = match depth_sigma {
            Some(_) => Tensor::from_vec(depth_weights, (n, map * map), dev)?,
            None => weights.clone(),
        };
        let z = Tensor::from_vec(z, (n, 1), dev)?;
        let yaw = Tensor::from_vec(yaw, (n, 1), dev)?;
        let flags = Tensor::from_vec(flags, (n, 2), dev)?;
        let logp = candle_nn::ops::log_softmax(&out.logits, D::Minus1)?;
        let ce = (logp * &weights)?.sum(1)?.mean(0)?.neg()?;
        let near_target =
            |map: &Tensor, truth: &Tensor, weights: &Tensor| -> candle_core::Result<Tensor> {
                (map.broadcast_sub(truth)?.abs()? * weights)?
                    .sum(1)?
                    .mean(0)
            };
        let at_target = |map: &Tensor, truth: &Tensor| near_target(map, truth, &weights);
        let dz_cm = (near_target(&out.depth, &z, &depth_weights)? * 100.0)?;
        let mut dyaw = at_target(&out.yaw, &yaw)?;
        if let Some(sin) = &out.yaw_sin {
            // |Δcos 2ψ| + |Δsin 2ψ| is about 2.5 |Δψ| for small errors: halve it to read as
            // radians, roughly.
            let truth = Tensor::from_vec(yaw_sin, (n, 1), dev)?;
            dyaw = ((dyaw + at_target(sin, &truth)?)? * 0.5)?;
        }
        // Binary cross-entropy with logits, stable: max(l, 0) - l t + log(1 + exp(-|l|)).
        let l = &out.heads;
        let bce =
            ((l.relu()? - (l * &flags)?)? + (l.abs()?.neg()?.exp()? + 1.0)?.log()?)?.mean_all()?;
        let total = (((&ce + (&dz_cm * c.depth_weight)?)? + (&dyaw * c.yaw_weight)?)?
            + (&bce * (2.0 * c.head_weight))?)?;
        let parts = [
            ce.to_scalar::<f32>()?,
            dz_cm.to_scalar::<f32>()?,
            dyaw.to_scalar::<f32>()?,
            bce.to_scalar::<f32>()?,
        ];
        Ok((total, parts))
    }
}

impl Trainable for KeyframeNet {
    type Example = KeyframeExample;

    fn named_trainable_vars(&self) -> Vec<(String, Var)> {
        self.store.named_vars().into_iter().collect()
    }

    fn loss(&self, batch: &[KeyframeExample]) -> Result<Tensor> {
        Ok(self.loss_parts(batch)?.0)
    }

    fn set_training(&self, _seed: u64, training: bool) {
        self.training.store(training, Ordering::Relaxed);
    }

    fn save_to(&self, dir: &Path) -> Result<()> {
        self.save(dir)
    }
}
