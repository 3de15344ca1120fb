//! A fixed sequence of parallel stages run by the pool's threads, which wait for each other by
//! spinning, instead of handing every op to the pool.
//!
//! A denoising step of the small preset is ~30 ops per layer of a few microseconds each. Each
//! parallel op started from the calling thread wakes a sleeping pool worker and puts the caller
//! to sleep until it is done: two futex hand-offs (and, in a VM, inter-processor interrupts)
//! that cost about as much as the op, so two threads ran no faster than one (`docs/perf.md`).
//! Here the pool is entered once per step; its threads walk the
//! stages, claim chunks of each from a counter, and a thread with no chunk left spins until the
//! stage's last one is done. A thread that never joins (a one-thread pool, a busy worker) costs
//! nothing: the others claim every chunk.

use std::sync::atomic::{AtomicUsize, Ordering};

/// `chunks` independent pieces of work; a stage starts once every chunk of the one before it
/// is done.
pub struct Stage<'a> {
    pub chunks: usize,
    pub run: Box<dyn Fn(usize) + Sync + 'a>,
}

impl<'a> Stage<'a> {
    pub fn new(chunks: usize, run: impl Fn(usize) + Sync + 'a) -> Self {
        Stage {
            chunks,
            run: Box::new(run),
        }
    }
}

/// Spins before each yield to the scheduler while a stage's other chunks finish: long enough
/// for a chunk of a few microseconds, short enough not to starve a thread sharing the core.
const SPINS_PER_YIELD: u32 = 1 << 12;

/// Runs the stages in order, each one's chunks on the threads of the pool.
pub fn run(stages: &[Stage]) {
    let counters: Vec<(AtomicUsize, AtomicUsize)> = stages
        .iter()
        .map(|_| (AtomicUsize::new(0), AtomicUsize::new(0)))
        .collect();
    let walk = || {
        for (stage, (claimed, done)) in stages.iter().zip(&counters) {
            loop {
                let c = claimed.fetch_add(1, Ordering::Relaxed);
                if c >= stage.chunks {
                    break;
                }
                (stage.run)(c);
                // Release: this chunk's writes happen before any thread sees it done.
                done.fetch_add(1, Ordering::Release);
            }
            let mut spins = 0u32;
            while done.load(Ordering::Acquire) < stage.chunks {
                spins += 1;
                if spins.is_multiple_of(SPINS_PER_YIELD) {
                    std::thread::yield_now();
                } else {
                    std::hint::spin_loop();
                }
            }
        }
    };
    let helpers = rayon::current_num_threads().saturating_sub(1);
    if helpers > 0 {
        rayon::scope(|s| {
            for _ in 0..helpers {
                s.spawn(|_| walk());
            }
            walk();
        });
    } else {
        walk();
    }
}

/// An f32 buffer the chunks of a stage write in disjoint parts, and later stages read.
#[derive(Clone, Copy)]
pub struct Shared {
    ptr: *mut f32,
    len: usize,
}

// SAFETY: access goes through the unsafe methods below, whose callers keep the chunks' writes
// disjoint and order them before the reads by the stage boundaries.
unsafe impl Send for Shared {}
// SAFETY: as above.
unsafe impl Sync for Shared {}

impl Shared {
    pub fn new(buf: &mut [f32]) -> Self {
        Shared {
            ptr: buf.as_mut_ptr(),
            len: buf.len(),
        }
    }

    pub fn len(&self) -> usize {
        self.len
    }

    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// # Safety
    /// No other chunk of the running stage writes `start..start + len`, and the buffer
    /// outlives the slice.
    pub unsafe fn get<'a>(self, start: usize, len: usize) -> &'a [f32] {
        assert!(start + len <= self.len, "{start}+{len} past {}", self.len);
        // SAFETY: in bounds (asserted); no concurrent writer (the caller's promise).
        unsafe { std::slice::from_raw_parts(self.ptr.add(start), len) }
    }

    /// # Safety
    /// Only this chunk of the running stage touches `start..start + len`, and the buffer
    /// outlives the slice.
    pub unsafe fn get_mut<'a>(self, start: usize, len: usize) -> &'a mut [f32] {
        assert!(start + len <= self.len, "{start}+{len} past {}", self.len);
        // SAFETY: in bounds (asserted); exclusive (the caller's promise).
        unsafe { std::slice::from_raw_parts_mut(self.ptr.add(start), len) }
    }

    /// The packed kernel's view of the whole buffer.
    pub(crate) fn out(&self) -> crate::cpu::buffer::OutPtr {
        crate::cpu::buffer::OutPtr(self.ptr, self.len)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Each stage reads what the one before wrote: a chain of prefix sums, whatever thread
    /// runs each chunk.
    #[test]
    fn stages_run_in_order_and_cover_every_chunk() {
        let n = 64;
        let mut a = vec![1f32; n];
        let mut b = vec![0f32; n];
        let (sa, sb) = (Shared::new(&mut a), Shared::new(&mut b));
        let mut stages = Vec::new();
        for round in 0..20 {
            let (src, dst) = if round % 2 == 0 { (sa, sb) } else { (sb, sa) };
            stages.push(Stage::new(n, move |i| {
                // SAFETY: chunk i writes dst[i] alone; src was written by the stage before.
                unsafe {
                    let total: f32 = src.get(0, i + 1).iter().sum();
                    dst.get_mut(i, 1)[0] = total / (i + 1) as f32 + 1.0;
                }
            }));
        }
        run(&stages);
        // Every element is the mean of ones plus one, 20 times over: 21.
        assert!(a.iter().all(|&v| v == 21.0), "{a:?}");
    }
}
