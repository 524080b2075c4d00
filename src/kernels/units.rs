//! A layer's units of work on the pool's threads: a contiguous share each, the far end of a
//! share handed to a thread that ran out, and a spinning wait at the end instead of a sleep.

use std::sync::atomic::{AtomicU64, AtomicUsize, Ordering};

/// How long a thread out of units spins before it also yields its CPU while it waits.
const SPINS_BEFORE_YIELDING: u32 = 1 << 14;

/// Runs `f(u)` for every `u` in `0..total` on the threads of the current rayon pool.
///
/// Each thread sweeps a contiguous share in order (one group's weights stay hot in its L2),
/// then takes units one at a time from the far end of another's share, so a vCPU that its host
/// slows hands its work over. A thread out of units waits for the others by spinning, for at
/// most the unit they are running: waiting inside rayon's join instead, it went to sleep 11
/// times per ResNet50 batch-1 pass, each wake-up late on a busy host (onnxruntime: none).
pub fn for_each(total: usize, f: impl Fn(usize) + Sync) {
    for_each_init(total, || (), |_, u| f(u));
}

/// [`for_each`] with `state` made by `init` once per share and handed to each unit it runs
/// (a thread's scratch).
pub fn for_each_init<S>(
    total: usize,
    init: impl Fn() -> S + Sync,
    f: impl Fn(&mut S, usize) + Sync,
) {
    let threads = rayon::current_num_threads().clamp(1, total.max(1));
    if threads == 1 {
        let mut state = init();
        (0..total).for_each(|u| f(&mut state, u));
        return;
    }
    // A share packs its bounds into 32 bits each.
    assert!(
        total <= u32::MAX as usize,
        "units: {total} units in one loop"
    );
    let shares: Vec<Share> = (0..threads)
        .map(|t| Share::new(total * t / threads, total * (t + 1) / threads))
        .collect();
    let running = AtomicUsize::new(0);
    let work = |me: usize| {
        let _running = Running::enter(&running);
        let mut state = init();
        while let Some(u) = shares[me].front() {
            f(&mut state, u);
        }
        while let Some(u) = (1..threads).find_map(|k| shares[(me + k) % threads].back()) {
            f(&mut state, u);
        }
    };
    rayon::scope(|s| {
        let work = &work;
        for t in 1..threads {
            s.spawn(move |_| work(t));
        }
        work(0);
        // A share's job not yet started is done by then (its units taken from the back), and
        // the scope runs or awaits it at once.
        let mut spins = 0u32;
        while running.load(Ordering::Acquire) > 0 {
            if spins < SPINS_BEFORE_YIELDING {
                spins += 1;
                std::hint::spin_loop();
            } else {
                std::thread::yield_now();
            }
        }
    });
}

/// [`for_each_init`] over the `len`-long chunks of `out` (the last may be shorter), each
/// given with its index.
pub fn for_chunks_mut<T: Send, S>(
    out: &mut [T],
    len: usize,
    init: impl Fn() -> S + Sync,
    f: impl Fn(&mut S, usize, &mut [T]) + Sync,
) {
    if len == 0 {
        return;
    }
    let (total, all) = (out.len().div_ceil(len), out.len());
    let base = Base(out.as_mut_ptr());
    for_each_init(total, init, |state, i| {
        let n = len.min(all - i * len);
        // SAFETY: chunk i lies inside `out` (i < total), chunks are disjoint, and each index is
        // run exactly once, while `out` stays mutably borrowed by this call.
        let chunk = unsafe { std::slice::from_raw_parts_mut(base.at(i * len), n) };
        f(state, i, chunk);
    });
}

/// `out`'s start, shared by the units that each take their own chunk of it.
struct Base<T>(*mut T);

impl<T> Base<T> {
    /// The element `offset` on (a method, so that closures capture the `Sync` wrapper rather
    /// than its bare pointer).
    fn at(&self, offset: usize) -> *mut T {
        self.0.wrapping_add(offset)
    }
}

// SAFETY: only used by `for_chunks_mut`, whose units write disjoint chunks of a slice of
// `Send` values that it borrows mutably for the whole loop.
unsafe impl<T: Send> Sync for Base<T> {}

/// The units `lo..hi` not yet taken from one share, packed in one word so that its owner (at
/// the front) and a helper (at the back) take each unit exactly once.
struct Share(AtomicU64);

impl Share {
    fn new(lo: usize, hi: usize) -> Self {
        Self(AtomicU64::new(Self::pack(lo, hi)))
    }

    fn pack(lo: usize, hi: usize) -> u64 {
        ((hi as u64) << 32) | lo as u64
    }

    /// Takes the first unit left, if any.
    fn front(&self) -> Option<usize> {
        self.take(|lo, hi| (lo, Self::pack(lo + 1, hi)))
    }

    /// Takes the last unit left, if any.
    fn back(&self) -> Option<usize> {
        self.take(|lo, hi| (hi - 1, Self::pack(lo, hi - 1)))
    }

    fn take(&self, next: impl Fn(usize, usize) -> (usize, u64)) -> Option<usize> {
        let mut now = self.0.load(Ordering::Acquire);
        loop {
            let (lo, hi) = ((now & 0xffff_ffff) as usize, (now >> 32) as usize);
            if lo >= hi {
                return None;
            }
            let (unit, packed) = next(lo, hi);
            match self
                .0
                .compare_exchange_weak(now, packed, Ordering::AcqRel, Ordering::Acquire)
            {
                Ok(_) => return Some(unit),
                Err(seen) => now = seen,
            }
        }
    }
}

/// Counts a share's job as running until dropped, a panicking one included (else the waiting
/// thread would spin forever).
struct Running<'a>(&'a AtomicUsize);

impl<'a> Running<'a> {
    fn enter(count: &'a AtomicUsize) -> Self {
        count.fetch_add(1, Ordering::AcqRel);
        Self(count)
    }
}

impl Drop for Running<'_> {
    fn drop(&mut self) {
        self.0.fetch_sub(1, Ordering::AcqRel);
    }
}

/// Runs a forward pass on a thread of rayon's pool rather than the caller's: every layer's
/// parallel loop then starts from inside the pool instead of waking a sleeping pool from
/// outside and sleeping until it is done, twice per layer (measured: see BENCHMARKS.md, issue
/// 5). The other workers poll for work until the pass ends rather than going to sleep between
/// layers: a worker woken from sleep joined a layer 13-106 us late, on layers of 0.5-1.5 ms.
pub fn on_pool<T: Send>(forward: impl FnOnce() -> T + Send) -> T {
    let done = &std::sync::atomic::AtomicBool::new(false);
    rayon::scope(|s| {
        let home = rayon::current_thread_index();
        for _ in 1..rayon::current_num_threads() {
            s.spawn(move |_| {
                // The forward pass's own thread may pick this job up while it waits inside a
                // layer; polling there would never let the pass go on.
                if rayon::current_thread_index() == home {
                    return;
                }
                while !done.load(std::sync::atomic::Ordering::Acquire) {
                    if rayon::yield_now() != Some(rayon::Yield::Executed) {
                        std::hint::spin_loop();
                    }
                }
            });
        }
        // Set on the way out even if the pass panics, or the pollers would never stop.
        let _done = SetOnDrop(done);
        forward()
    })
}

/// Sets its flag when dropped.
struct SetOnDrop<'a>(&'a std::sync::atomic::AtomicBool);

impl Drop for SetOnDrop<'_> {
    fn drop(&mut self) {
        self.0.store(true, std::sync::atomic::Ordering::Release);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Every unit runs exactly once, on pools of 1 to 3 threads, with shares of uneven cost.
    #[test]
    fn every_unit_runs_once_on_any_pool() {
        for threads in 1..=3 {
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .unwrap();
            for total in [0, 1, 2, 5, 64, 1000] {
                let seen: Vec<AtomicUsize> = (0..total).map(|_| AtomicUsize::new(0)).collect();
                pool.install(|| {
                    for_each(total, |u| {
                        // The first units cost more: the other threads take from their share.
                        if u < total / 4 {
                            std::thread::sleep(std::time::Duration::from_micros(50));
                        }
                        seen[u].fetch_add(1, Ordering::Relaxed);
                    })
                });
                assert!(
                    seen.iter().all(|s| s.load(Ordering::Relaxed) == 1),
                    "{threads} threads, {total} units"
                );
            }
        }
    }

    /// Chunks cover the slice, the last one short, each handed over once with its index.
    #[test]
    fn chunks_cover_the_slice() {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(2)
            .build()
            .unwrap();
        let mut v = vec![0usize; 1003];
        pool.install(|| {
            for_chunks_mut(
                &mut v,
                10,
                || 0usize,
                |seen, i, c| {
                    *seen += 1;
                    c.iter_mut().for_each(|x| *x += i + 1);
                },
            )
        });
        assert!(v.iter().enumerate().all(|(j, &x)| x == j / 10 + 1));
    }

    /// A panicking unit reaches the caller instead of leaving the others spinning.
    #[test]
    fn a_panic_reaches_the_caller() {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(2)
            .build()
            .unwrap();
        let caught = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
            pool.install(|| {
                for_each(100, |u| {
                    if u == 70 {
                        panic!("unit 70");
                    }
                })
            })
        }));
        assert!(caught.is_err());
    }
}

#[cfg(test)]
mod pool_tests {
    use super::on_pool;
    use rayon::prelude::*;

    fn work(n: u64) -> u64 {
        (0..n).into_par_iter().map(|i| i * i % 7).sum()
    }

    #[test]
    fn passes_from_several_threads_at_once_all_finish() {
        let expected = work(200_000);
        let handles: Vec<_> = (0..4)
            .map(|_| {
                std::thread::spawn(move || {
                    (0..20)
                        .map(|_| on_pool(|| work(200_000)))
                        .collect::<Vec<_>>()
                })
            })
            .collect();
        for h in handles {
            let results = h.join().expect("a pass thread panicked");
            assert!(results.iter().all(|&r| r == expected));
        }
        // Nested inside the pool's own parallel work, too.
        let nested: Vec<u64> = (0..8)
            .into_par_iter()
            .map(|_| on_pool(|| work(50_000)))
            .collect();
        assert!(nested.iter().all(|&r| r == work(50_000)));
    }

    #[test]
    fn a_panicking_pass_releases_the_polling_workers() {
        // On its own thread, so that a pass that never ends fails the test instead of hanging it.
        let (tx, rx) = std::sync::mpsc::channel();
        std::thread::spawn(move || {
            let caught = std::panic::catch_unwind(|| on_pool(|| -> u64 { panic!("boom") }));
            // The pool is free again: a later pass runs to the end.
            let _ = tx.send((caught.is_err(), on_pool(|| work(10_000))));
        });
        let (panicked, later) = rx
            .recv_timeout(std::time::Duration::from_secs(60))
            .expect("the pass after a panic never finished: workers still polling");
        assert!(panicked);
        assert_eq!(later, work(10_000));
    }
}
