//! The decoder's key/value cache: [`KvCache`] for a sequence, one preallocated buffer pair per
//! layer written in place. It holds values only; the layers decide what goes in.
use candle_core::{Result, Tensor};

/// The key/value cache of one sequence (batch 1 or a batch of equal lengths).
///
/// Each layer's keys and values live in preallocated buffers written in place: appending a
/// token copies its keys and values and allocates nothing; a buffer doubles when full. Cloning
/// copies the buffers, so clones are independent.
#[derive(Debug, Default)]
pub struct KvCache {
    pub(super) layers: Vec<Option<LayerCache>>,
}

impl Clone for KvCache {
    fn clone(&self) -> KvCache {
        KvCache {
            layers: self
                .layers
                .iter()
                .map(|l| {
                    l.as_ref().map(|l| LayerCache {
                        k: l.k.copy().unwrap_or_else(|_| l.k.clone()),
                        v: l.v.copy().unwrap_or_else(|_| l.v.clone()),
                        len: l.len,
                    })
                })
                .collect(),
        }
    }
}

impl KvCache {
    /// An empty cache.
    pub fn new() -> KvCache {
        KvCache::default()
    }

    /// Positions cached so far.
    pub fn len(&self) -> usize {
        self.layers
            .first()
            .and_then(|l| l.as_ref())
            .map_or(0, |l| l.len)
    }

    /// Whether nothing is cached.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Positions the buffers hold before they grow.
    pub fn capacity(&self) -> usize {
        self.layers
            .first()
            .and_then(|l| l.as_ref())
            .map_or(0, |l| l.k.dim(2).unwrap_or(0))
    }
}

/// One layer's buffers: `batch x kv_heads x capacity x head_dim`, the first `len` positions
/// filled.
#[derive(Debug)]
pub(crate) struct LayerCache {
    pub(super) k: Tensor,
    pub(super) v: Tensor,
    pub(super) len: usize,
}

impl LayerCache {
    /// Appends `k` and `v` (`batch x kv_heads x t x head_dim`, contiguous) and returns views of
    /// every cached position.
    pub(super) fn append(
        slot: &mut Option<LayerCache>,
        k: &Tensor,
        v: &Tensor,
    ) -> Result<(Tensor, Tensor)> {
        let (b, h, t, d) = k.dims4()?;
        let len = slot.as_ref().map_or(0, |c| c.len);
        let needed = len + t;
        let capacity = slot.as_ref().map_or(0, |c| c.k.dim(2).unwrap_or(0));
        if needed > capacity {
            let grown = needed.next_power_of_two().max(64);
            let nk = Tensor::zeros((b, h, grown, d), k.dtype(), k.device())?;
            let nv = Tensor::zeros((b, h, grown, d), v.dtype(), v.device())?;
            if let Some(old) = slot.as_ref().filter(|c| c.len > 0) {
                nk.slice_set(&old.k.narrow(2, 0, old.len)?.contiguous()?, 2, 0)?;
                nv.slice_set(&old.v.narrow(2, 0, old.len)?.contiguous()?, 2, 0)?;
            }
            *slot = Some(LayerCache { k: nk, v: nv, len });
        }
        let Some(cache) = slot.as_mut() else {
            candle_core::bail!("the KV cache was not allocated");
        };
        cache.k.slice_set(&k.contiguous()?, 2, len)?;
        cache.v.slice_set(&v.contiguous()?, 2, len)?;
        cache.len = needed;
        Ok((cache.k.narrow(2, 0, needed)?, cache.v.narrow(2, 0, needed)?))
    }
}

/// Where an attention layer keeps its keys and values.
pub(crate) enum CacheSlot<'a> {
    /// Whole tensors, concatenated per call ([`Attention::forward`](super::Attention::forward)).
    Pairs(&'a mut Option<(Tensor, Tensor)>),
    /// Preallocated buffers ([`KvCache`]).
    Buffers(&'a mut Option<LayerCache>),
}
