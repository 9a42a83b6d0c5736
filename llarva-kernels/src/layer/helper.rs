//! The decoding step's optional second thread: a helper that computes half the rows of each
//! matrix-vector product of a decoding step, when the caller asks for one
//! ([`DecodeThreads::Two`]).
//!
//! It serves the decoding step's products only (not training, not the prefill's matmuls,
//! which run on candle's thread pool), and it never starts on its own: the model that owns a
//! [`DecodeHelper`] starts it, and dropping the helper stops and joins its thread.
use std::sync::atomic::{AtomicBool, Ordering::SeqCst};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use candle_core::Tensor;

use super::kernels::matvecs;
use super::with_slices;

/// How many threads the matrix-vector products of a decoding step use: the calling thread
/// alone (the default), or the calling thread and a helper thread that the model owns.
///
/// With [`DecodeThreads::Two`] the model starts one helper thread
/// (`llarva_model::Llarva::set_decode_threads`). A decoding step is bound
/// by how fast one core reads the weights (about 13 MB a token for llarva-tiny): for each
/// product of a decoding step (the q, k, v and output projections, the MLP, the
/// language-model head) the caller posts the second half of the weight's rows to the helper
/// and computes the first half itself. Handing work to a thread pool costs more than such a
/// product takes, so the helper does not sleep between products: after each one it spins for
/// the next for 2 ms, keeping its core busy, then parks until the next product wakes it. When
/// the helper has not started on its rows by the time the caller has done its own (it is
/// asleep, or the machine is busy and it is not running), the caller takes them back and
/// computes them too. One caller at a time shares the helper; callers that find it busy (other
/// threads predicting with clones of the same model) compute alone.
///
/// It helps a machine with a core to spare that decodes one prompt at a time: on this
/// project's 2-core machine an actions-first predict call of llarva-tiny took 33-38 ms (p50)
/// with the helper against 45-51 ms without. It does not help where the cores are already
/// busy (several predictions in parallel, training alongside) or on a machine of one core,
/// and its spinning costs a core's time for 2 ms after every product, so it is off unless asked
/// for; [`DecodeThreads::for_machine`] picks it where it pays. The answers are bit-identical
/// either way: both threads run the same kernel on disjoint rows.
///
/// ```
/// use llarva_kernels::DecodeThreads;
/// assert_eq!(DecodeThreads::default(), DecodeThreads::One);
/// let threads = DecodeThreads::for_machine();
/// assert!(matches!(threads, DecodeThreads::One | DecodeThreads::Two));
/// ```
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum DecodeThreads {
    /// The calling thread alone: no helper thread (the default).
    #[default]
    One,
    /// The calling thread and one helper thread owned by the model, stopped and joined when
    /// the last clone of the model is dropped or is set back to [`DecodeThreads::One`].
    Two,
}

impl DecodeThreads {
    /// [`DecodeThreads::Two`] on a machine of at least two cores whose matmuls may use two
    /// threads (`RAYON_NUM_THREADS` unset or at least 2), else [`DecodeThreads::One`]: the
    /// `llarva` binary's choice.
    pub fn for_machine() -> DecodeThreads {
        let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
        if cores >= 2 && candle_core::utils::get_num_threads() >= 2 {
            DecodeThreads::Two
        } else {
            DecodeThreads::One
        }
    }
}

/// [`matvecs`] with the weight's rows split between this thread and `helper`, when there is
/// one: `weight` is the tensor whose values `w` are (the helper reads it itself).
pub(super) fn shared_matvecs(
    helper: Option<&DecodeHelper>,
    weight: &Tensor,
    w: &[f32],
    x: &[f32],
    t: usize,
) -> Vec<f32> {
    match helper {
        Some(helper) => split_matvecs(helper, weight, w, x, t, true),
        None => matvecs(w, x, t),
    }
}

/// [`shared_matvecs`] with a helper; without `take_back` the caller waits for the helper to do
/// its rows (the tests, so that they check those rows).
fn split_matvecs(
    helper: &DecodeHelper,
    weight: &Tensor,
    w: &[f32],
    x: &[f32],
    t: usize,
    take_back: bool,
) -> Vec<f32> {
    let n = x.len() / t.max(1);
    let m = w.len() / n.max(1);
    if m < 2 * HELPER_MIN_ROWS {
        return matvecs(w, x, t);
    }
    // One caller at a time; the others compute alone.
    let Ok(_turn) = helper.mailbox.turn.try_lock() else {
        return matvecs(w, x, t);
    };
    let split = m / 2;
    helper.post(Job {
        weight: weight.clone(),
        rows: split..m,
        x: x.to_vec(),
        t,
    });
    let own = matvecs(&w[..split * n], x, t);
    // Taken back, or the helper could not read the weight: its rows are computed here.
    let theirs = helper
        .finish(take_back)
        .unwrap_or_else(|| matvecs(&w[split * n..], x, t));
    let (k, mut y) = (m - split, vec![0f32; t * m]);
    for (i, row) in y.chunks_exact_mut(m).enumerate() {
        row[..split].copy_from_slice(&own[i * split..(i + 1) * split]);
        row[split..].copy_from_slice(&theirs[i * k..(i + 1) * k]);
    }
    y
}

/// Products of fewer rows than twice this are not split.
const HELPER_MIN_ROWS: usize = 64;

/// How long the helper spins for the next product before it sleeps. On this project's 2-core
/// machine the bench's actions-first predict call measured 33-38 ms (p50) with 2 ms, 38-39
/// with 0.5 ms and 33-36 with 10 ms, against 45-51 without the helper: a sleeping core wakes
/// slowly there.
const HELPER_SPIN: Duration = Duration::from_millis(2);

/// Rows `rows` of `x Wᵀ` for the helper.
#[derive(Debug)]
struct Job {
    weight: Tensor,
    rows: std::ops::Range<usize>,
    x: Vec<f32>,
    t: usize,
}

/// What the caller and the helper thread share.
#[derive(Debug)]
struct Mailbox {
    /// Held by the caller whose product the helper shares.
    turn: Mutex<()>,
    job: Mutex<Option<Job>>,
    /// The last job's rows (`None` when the helper could not read the weight).
    result: Mutex<Option<Vec<f32>>>,
    posted: AtomicBool,
    finished: AtomicBool,
    sleeping: AtomicBool,
    /// Set when the owner drops: the thread returns.
    stop: AtomicBool,
}

/// A helper thread for the decoding step's products ([`DecodeThreads::Two`]), owned: dropping
/// it stops the thread and joins it.
#[derive(Debug)]
pub struct DecodeHelper {
    mailbox: Arc<Mailbox>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl DecodeHelper {
    /// Starts the helper thread.
    ///
    /// # Errors
    /// When the operating system refuses a new thread.
    pub fn start() -> std::io::Result<DecodeHelper> {
        let mailbox = Arc::new(Mailbox {
            turn: Mutex::new(()),
            job: Mutex::new(None),
            result: Mutex::new(None),
            posted: AtomicBool::new(false),
            finished: AtomicBool::new(false),
            sleeping: AtomicBool::new(false),
            stop: AtomicBool::new(false),
        });
        let theirs = Arc::clone(&mailbox);
        let thread = std::thread::Builder::new()
            .name("llarva-decode-helper".into())
            .spawn(move || theirs.run())?;
        Ok(DecodeHelper {
            mailbox,
            thread: Some(thread),
        })
    }

    fn post(&self, job: Job) {
        let mailbox = &self.mailbox;
        *mailbox.job.lock().unwrap_or_else(|e| e.into_inner()) = Some(job);
        mailbox.posted.store(true, SeqCst);
        if mailbox.sleeping.load(SeqCst) {
            if let Some(thread) = &self.thread {
                thread.thread().unpark();
            }
        }
    }

    /// The posted job's rows from the helper, or `None` when the job was still waiting and
    /// `take_back` is set (the caller then computes those rows) or the helper could not read
    /// the weight.
    fn finish(&self, take_back: bool) -> Option<Vec<f32>> {
        let mailbox = &self.mailbox;
        if take_back
            && mailbox
                .job
                .lock()
                .unwrap_or_else(|e| e.into_inner())
                .take()
                .is_some()
        {
            return None;
        }
        // The helper has the job: spin a little, then let other threads run.
        let mut spins = 0u32;
        while !mailbox.finished.load(SeqCst) {
            if spins < 1 << 14 {
                spins += 1;
                std::hint::spin_loop();
            } else {
                std::thread::yield_now();
            }
        }
        mailbox.finished.store(false, SeqCst);
        mailbox
            .result
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .take()
    }
}

impl Drop for DecodeHelper {
    fn drop(&mut self) {
        self.mailbox.stop.store(true, SeqCst);
        if let Some(thread) = self.thread.take() {
            thread.thread().unpark();
            // A helper that panicked has nothing left to clean up.
            let _ = thread.join();
        }
    }
}

impl Mailbox {
    /// The helper thread's loop, until the owner drops.
    fn run(&self) {
        loop {
            let mut idle = Instant::now();
            let mut spins = 0u32;
            while !self.posted.load(SeqCst) {
                if self.stop.load(SeqCst) {
                    return;
                }
                std::hint::spin_loop();
                spins = spins.wrapping_add(1);
                if spins.is_multiple_of(64) && idle.elapsed() > HELPER_SPIN {
                    self.sleeping.store(true, SeqCst);
                    if !self.posted.load(SeqCst) && !self.stop.load(SeqCst) {
                        std::thread::park();
                    }
                    self.sleeping.store(false, SeqCst);
                    idle = Instant::now();
                }
            }
            self.posted.store(false, SeqCst);
            // None when the caller took the job back.
            let Some(job) = self.job.lock().unwrap_or_else(|e| e.into_inner()).take() else {
                continue;
            };
            let rows = {
                let n = job.x.len() / job.t.max(1);
                with_slices(&[&job.weight], |w| {
                    let part = w[0]
                        .get(job.rows.start * n..job.rows.end * n)
                        .ok_or_else(|| {
                            candle_core::Error::Msg("helper: rows out of range".into())
                        })?;
                    Ok(matvecs(part, &job.x, job.t))
                })
                .ok()
            };
            *self.result.lock().unwrap_or_else(|e| e.into_inner()) = rows;
            self.finished.store(true, SeqCst);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The rows a helper thread computes are the rows the serial product computes, bit for bit,
    /// for one and several tokens, callers taking turns from several threads, the helper's rows
    /// waited for or taken back.
    #[test]
    fn shared_products_equal_serial_ones() {
        let (m, n) = (300, 40);
        let values: Vec<f32> = (0..m * n)
            .map(|i| ((i * 37) % 101) as f32 / 50.0 - 1.0)
            .collect();
        let weight = Tensor::from_vec(values.clone(), (m, n), &candle_core::Device::Cpu).unwrap();
        let helper = DecodeHelper::start().unwrap();
        std::thread::scope(|scope| {
            for caller in 0..3 {
                let (weight, values, helper) = (&weight, &values, &helper);
                scope.spawn(move || {
                    for t in [1, 3, 8] {
                        let x: Vec<f32> = (0..t * n)
                            .map(|i| ((i * 13 + caller) % 29) as f32 / 7.0 - 2.0)
                            .collect();
                        for i in 0..20 {
                            let shared = split_matvecs(helper, weight, values, &x, t, i % 2 == 0);
                            assert_eq!(shared, matvecs(values, &x, t), "{t} tokens");
                        }
                    }
                });
            }
        });
    }

    /// Dropping a helper stops its thread, asleep or spinning: the drop returns within 10 s
    /// (it joins), and the thread has ended (its share of the mailbox is gone).
    #[test]
    fn a_dropped_helper_stops_its_thread() {
        for asleep in [false, true] {
            let helper = DecodeHelper::start().unwrap();
            let mailbox = Arc::downgrade(&helper.mailbox);
            if asleep {
                // Past its spin, the helper parks (if the machine let it run meanwhile).
                std::thread::sleep(HELPER_SPIN * 5);
            }
            // Dropped on another thread, so that a drop that never returns fails the test.
            let (dropped, done) = std::sync::mpsc::channel();
            std::thread::spawn(move || {
                drop(helper);
                let _ = dropped.send(());
            });
            let waited = done.recv_timeout(Duration::from_secs(10));
            assert!(
                waited.is_ok(),
                "asleep {asleep}: the drop did not return in 10 s"
            );
            // The helper's thread owned the other reference: it is gone once the thread ended.
            assert!(
                mailbox.upgrade().is_none(),
                "asleep {asleep}: the helper's thread still holds the mailbox"
            );
        }
    }
}
