//! The spare-buffer pool: large buffers of a pass handed back ([`give`]) and reused unzeroed by
//! the next pass on the same thread ([`take`]). A training step's large buffers recur with the
//! same sizes at every step, and zeroing fresh ones cost about a tenth of the step. It never
//! shares buffers between threads, and small buffers bypass it.

thread_local! {
    /// Buffers of the layer's passes that have served and wait to serve again on this thread.
    static SPARE: std::cell::RefCell<Vec<Vec<f32>>> = const { std::cell::RefCell::new(Vec::new()) };
}

/// Buffers smaller than this many values are allocated afresh: zeroing them costs little.
pub(crate) const SPARE_MIN: usize = 1 << 12;

/// The most values the spare buffers of one thread hold (256 MiB, more than a training step
/// of llarva-tiny at 256 positions and batch 8 leaves); beyond it the smallest go.
pub(crate) const SPARE_MAX: usize = 1 << 26;

/// A buffer of `n` values whose contents are unspecified: a spare buffer's old values (or
/// zeros), so the caller writes every value before it reads any. A training step's large
/// buffers recur with the same sizes at every step; reusing them saves zeroing fresh memory
/// (calloc's memset, or the kernel's page faults), about a tenth of a step.
pub(crate) fn take(n: usize) -> Vec<f32> {
    if n < SPARE_MIN {
        return vec![0f32; n];
    }
    let spare = SPARE
        .try_with(|spare| {
            let mut spare = spare.borrow_mut();
            // The smallest that holds `n`, if it is no more than twice as large.
            let best = spare
                .iter()
                .enumerate()
                .filter(|(_, v)| v.capacity() >= n && v.capacity() <= 2 * n)
                .min_by_key(|(_, v)| v.capacity())
                .map(|(i, _)| i);
            best.map(|i| spare.swap_remove(i))
        })
        .ok()
        .flatten();
    match spare {
        Some(mut v) => {
            v.truncate(n);
            v.resize(n, 0.0);
            // Tests run unoptimised: there a reused buffer holds NaN, so that a value read
            // before it was written shows in the results.
            if cfg!(debug_assertions) {
                v.fill(f32::NAN);
            }
            v
        }
        None => vec![0f32; n],
    }
}

/// Hands `v` back for a later [`take`] on this thread.
pub(crate) fn give(v: Vec<f32>) {
    if v.capacity() < SPARE_MIN {
        return;
    }
    // At a thread's exit the pool may be gone already: then `v` is simply freed.
    let _ = SPARE.try_with(|spare| {
        let mut spare = spare.borrow_mut();
        spare.push(v);
        let mut total: usize = spare.iter().map(Vec::capacity).sum();
        while total > SPARE_MAX {
            let Some((i, _)) = spare.iter().enumerate().min_by_key(|(_, v)| v.capacity()) else {
                break;
            };
            total -= spare.swap_remove(i).capacity();
        }
    });
}
