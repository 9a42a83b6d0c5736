//! Where weights live: a seeded, name-keyed parameter store behind candle's `VarBuilder`.
//!
//! candle's CPU device ignores `set_seed`, so `VarMap` initialisation is not reproducible. A
//! [`ParamStore`] draws each missing tensor from a generator seeded by the store's seed and the
//! tensor's name, so the same config and seed give the same weights in any construction order.
//! A store is either *trainable* (every tensor is a [`Var`], handed to the optimizer) or
//! *frozen* (plain tensors: gradients never reach them).
use std::collections::BTreeMap;
use std::sync::{Arc, Mutex, MutexGuard};

use candle_core::{DType, Device, Shape, Tensor, Var};
use candle_nn::init::NormalOrUniform;
use candle_nn::{Init, VarBuilder};

/// A small deterministic generator (SplitMix64), for initialisation, dropout and sampling.
///
/// ```
/// use llarva_nn::SplitMix64;
/// let mut a = SplitMix64::new(7);
/// let mut b = SplitMix64::new(7);
/// assert_eq!(a.next_u64(), b.next_u64());
/// assert!((0.0..1.0).contains(&a.next_f64()));
/// ```
#[derive(Debug, Clone)]
pub struct SplitMix64 {
    state: u64,
}

impl SplitMix64 {
    /// A generator seeded with `seed`.
    pub fn new(seed: u64) -> SplitMix64 {
        SplitMix64 { state: seed }
    }

    /// The next 64 random bits.
    pub fn next_u64(&mut self) -> u64 {
        self.state = self.state.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.state;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    /// A uniform number in `[0, 1)`.
    pub fn next_f64(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 / (1u64 << 53) as f64
    }

    /// A standard normal number (Box-Muller).
    pub fn next_normal(&mut self) -> f64 {
        let u1 = self.next_f64().max(f64::MIN_POSITIVE);
        let u2 = self.next_f64();
        (-2.0 * u1.ln()).sqrt() * (2.0 * std::f64::consts::PI * u2).cos()
    }
}

/// FNV-1a of a name, mixed with a seed: one generator per tensor.
fn name_seed(seed: u64, name: &str) -> u64 {
    let mut hash = 0xcbf2_9ce4_8422_2325u64 ^ seed.wrapping_mul(0x100_0000_01b3);
    for byte in name.bytes() {
        hash ^= u64::from(byte);
        hash = hash.wrapping_mul(0x100_0000_01b3);
    }
    hash
}

/// Draws a tensor of `shape` as `init` asks, from a generator seeded by `seed` and `name`.
pub fn seeded_init(
    seed: u64,
    name: &str,
    shape: &Shape,
    init: Init,
    device: &Device,
) -> candle_core::Result<Tensor> {
    let count = shape.elem_count();
    let mut rng = SplitMix64::new(name_seed(seed, name));
    let values: Vec<f32> = match init {
        Init::Const(value) => vec![value as f32; count],
        Init::Randn { mean, stdev } => (0..count)
            .map(|_| (mean + stdev * rng.next_normal()) as f32)
            .collect(),
        Init::Uniform { lo, up } => (0..count)
            .map(|_| (lo + (up - lo) * rng.next_f64()) as f32)
            .collect(),
        Init::Kaiming {
            dist,
            fan,
            non_linearity,
        } => {
            let fan = fan.for_shape(shape).max(1) as f64;
            let std = non_linearity.gain() / fan.sqrt();
            match dist {
                NormalOrUniform::Normal => (0..count)
                    .map(|_| (std * rng.next_normal()) as f32)
                    .collect(),
                NormalOrUniform::Uniform => {
                    let bound = 3f64.sqrt() * std;
                    (0..count)
                        .map(|_| (bound * (2.0 * rng.next_f64() - 1.0)) as f32)
                        .collect()
                }
            }
        }
    };
    Tensor::from_vec(values, shape.clone(), device)
}

#[derive(Debug)]
struct StoreInner {
    seed: u64,
    trainable: bool,
    /// Whether a tensor that is not in the store may be created (false when loading a
    /// checkpoint: a missing weight is then an error).
    create_missing: bool,
    tensors: BTreeMap<String, Tensor>,
    vars: BTreeMap<String, Var>,
}

/// A name-keyed store of weights that builds models through a [`VarBuilder`].
///
/// ```
/// use candle_core::Device;
/// use llarva_nn::ParamStore;
///
/// let store = ParamStore::random(42, true);
/// let vb = store.var_builder(&Device::Cpu);
/// let w = vb.get_with_hints((2, 3), "layer.weight", candle_nn::init::ZERO)?;
/// assert_eq!(w.dims(), &[2, 3]);
/// assert_eq!(store.vars().len(), 1);
/// assert!(store.tensors()?.contains_key("layer.weight"));
/// # Ok::<(), candle_core::Error>(())
/// ```
#[derive(Debug, Clone)]
pub struct ParamStore {
    inner: Arc<Mutex<StoreInner>>,
}

impl ParamStore {
    /// An empty store that creates every requested tensor from `seed`.
    pub fn random(seed: u64, trainable: bool) -> ParamStore {
        ParamStore::with(seed, trainable, true, BTreeMap::new())
    }

    /// A store holding `tensors`; any other requested tensor is an error.
    pub fn from_tensors(tensors: BTreeMap<String, Tensor>, trainable: bool) -> ParamStore {
        ParamStore::with(0, trainable, false, tensors)
    }

    /// A store holding `tensors` that creates any other requested tensor from `seed`.
    pub fn from_tensors_or_random(
        tensors: BTreeMap<String, Tensor>,
        seed: u64,
        trainable: bool,
    ) -> ParamStore {
        ParamStore::with(seed, trainable, true, tensors)
    }

    fn with(
        seed: u64,
        trainable: bool,
        create_missing: bool,
        tensors: BTreeMap<String, Tensor>,
    ) -> ParamStore {
        ParamStore {
            inner: Arc::new(Mutex::new(StoreInner {
                seed,
                trainable,
                create_missing,
                tensors,
                vars: BTreeMap::new(),
            })),
        }
    }

    fn lock(&self) -> MutexGuard<'_, StoreInner> {
        // A poisoned lock only means another thread panicked mid-insert; the map is still valid.
        self.inner.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// Whether the store's tensors are trainable variables.
    pub fn is_trainable(&self) -> bool {
        self.lock().trainable
    }

    /// A `VarBuilder` reading from (and creating into) this store, in f32.
    pub fn var_builder(&self, device: &Device) -> VarBuilder<'static> {
        VarBuilder::from_backend(Box::new(self.clone()), DType::F32, device.clone())
    }

    /// The trainable variables handed out so far (empty for a frozen store), by name.
    pub fn vars(&self) -> Vec<Var> {
        self.lock().vars.values().cloned().collect()
    }

    /// The named trainable variables handed out so far.
    pub fn named_vars(&self) -> BTreeMap<String, Var> {
        self.lock().vars.clone()
    }

    /// A snapshot of every tensor: plain tensors as they are (they never change), trainable
    /// ones copied (an optimizer step updates a variable in place).
    ///
    /// # Errors
    /// Only on backend failure while copying.
    pub fn tensors(&self) -> candle_core::Result<BTreeMap<String, Tensor>> {
        let inner = self.lock();
        let mut out: BTreeMap<String, Tensor> = inner
            .tensors
            .iter()
            .map(|(k, v)| (k.clone(), v.detach()))
            .collect();
        for (name, var) in &inner.vars {
            out.insert(name.clone(), var.as_tensor().copy()?.detach());
        }
        Ok(out)
    }

    /// The bytes the store's tensors take (f16 ones 2 a value, f32 ones 4).
    pub fn bytes(&self) -> usize {
        let inner = self.lock();
        let size = |t: &Tensor| t.elem_count() * t.dtype().size_in_bytes();
        inner.tensors.values().map(size).sum::<usize>()
            + inner
                .vars
                .values()
                .map(|v| size(v.as_tensor()))
                .sum::<usize>()
    }

    /// Whether the store holds `name`.
    pub fn contains(&self, name: &str) -> bool {
        let inner = self.lock();
        inner.tensors.contains_key(name) || inner.vars.contains_key(name)
    }
}

impl candle_nn::var_builder::SimpleBackend for ParamStore {
    fn get(
        &self,
        shape: Shape,
        name: &str,
        init: Init,
        dtype: DType,
        device: &Device,
    ) -> candle_core::Result<Tensor> {
        let mut inner = self.lock();
        if let Some(var) = inner.vars.get(name) {
            if var.shape() != &shape {
                candle_core::bail!(
                    "shape mismatch for {name}: expected {shape:?}, stored {:?}",
                    var.shape()
                );
            }
            return Ok(var.as_tensor().clone());
        }
        let tensor = match inner.tensors.get(name) {
            Some(tensor) => {
                if tensor.shape() != &shape {
                    candle_core::bail!(
                        "shape mismatch for {name}: expected {shape:?}, found {:?} in the weights",
                        tensor.shape()
                    );
                }
                // A frozen store hands out f16 matrices as they are ([`crate::Precision::F16`]):
                // the layers that read them multiply in f16 or widen what they need.
                let dtype = if !inner.trainable && tensor.dtype() == DType::F16 {
                    DType::F16
                } else {
                    dtype
                };
                tensor.to_device(device)?.to_dtype(dtype)?
            }
            None if inner.create_missing => {
                seeded_init(inner.seed, name, &shape, init, device)?.to_dtype(dtype)?
            }
            None => candle_core::bail!("cannot find tensor {name} in the weights"),
        };
        if inner.trainable {
            let var = Var::from_tensor(&tensor)?;
            let out = var.as_tensor().clone();
            inner.tensors.remove(name);
            inner.vars.insert(name.to_string(), var);
            Ok(out)
        } else {
            let tensor = tensor.detach();
            inner.tensors.insert(name.to_string(), tensor.clone());
            Ok(tensor)
        }
    }

    fn get_unchecked(
        &self,
        name: &str,
        dtype: DType,
        device: &Device,
    ) -> candle_core::Result<Tensor> {
        let inner = self.lock();
        if let Some(var) = inner.vars.get(name) {
            return Ok(var.as_tensor().clone());
        }
        match inner.tensors.get(name) {
            Some(t) => t.to_device(device)?.to_dtype(dtype),
            None => candle_core::bail!("cannot find tensor {name} in the weights"),
        }
    }

    fn contains_tensor(&self, name: &str) -> bool {
        self.contains(name)
    }
}
