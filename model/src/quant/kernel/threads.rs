//! Threading of the row kernels: chunks taken from a shared counter by the caller and rayon's
//! workers, so that a worker slowed by other processes takes fewer chunks.

use std::sync::atomic::{AtomicUsize, Ordering};

/// Runs `f(begin, end)` over `0..n` in chunks claimed by `threads` workers (the caller and
/// rayon's pool) from a shared counter, so that a worker slowed down by other processes on
/// the machine takes fewer chunks instead of delaying the whole call (about 8 chunks per
/// worker).
pub(super) fn par_chunks(n: usize, threads: usize, f: &(dyn Fn(usize, usize) + Sync)) {
    let threads = threads.clamp(1, 16).min(n).max(1);
    if threads == 1 {
        f(0, n);
        return;
    }
    let chunk = chunk_len(n, threads);
    let next = AtomicUsize::new(0);
    on_workers(threads, &|| claim_chunks(&next, chunk, n, f));
}

/// [`par_chunks`] over `0..na` with `fa`, then over `0..nb` with `fb`, in one parallel region
/// (a worker passes to `fb` once every `fa` chunk is done).
pub(super) fn par_two(
    na: usize,
    fa: &(dyn Fn(usize, usize) + Sync),
    nb: usize,
    fb: &(dyn Fn(usize, usize) + Sync),
    threads: usize,
) {
    let threads = threads.clamp(1, 16).min(na.max(nb)).max(1);
    if threads == 1 {
        fa(0, na);
        fb(0, nb);
        return;
    }
    let ca = chunk_len(na, threads);
    let cb = chunk_len(nb, threads);
    let (next_a, done_a, next_b) = (
        AtomicUsize::new(0),
        AtomicUsize::new(0),
        AtomicUsize::new(0),
    );
    on_workers(threads, &|| {
        claim_chunks(&next_a, ca, na, |b, e| {
            fa(b, e);
            done_a.fetch_add(e - b, Ordering::Release);
        });
        let mut spins = 0u32;
        while done_a.load(Ordering::Acquire) < na {
            spins += 1;
            if spins < 2000 {
                std::hint::spin_loop();
            } else {
                std::thread::yield_now();
            }
        }
        claim_chunks(&next_b, cb, nb, fb);
    });
}

/// About 8 chunks of `0..n` per worker, at least one item each.
fn chunk_len(n: usize, threads: usize) -> usize {
    n.div_ceil(threads * 8).max(1)
}

/// Claims chunks of `chunk` items of `0..n` from `next` and runs `f(begin, end)` on each,
/// until none is left.
fn claim_chunks(next: &AtomicUsize, chunk: usize, n: usize, f: impl Fn(usize, usize)) {
    loop {
        let b = next.fetch_add(chunk, Ordering::Relaxed);
        if b >= n {
            break;
        }
        f(b, (b + chunk).min(n));
    }
}

/// Runs `work` on `threads` workers: `threads - 1` spawned on rayon's pool and the caller.
fn on_workers(threads: usize, work: &(dyn Fn() + Sync)) {
    rayon::scope(|s| {
        for _ in 1..threads {
            s.spawn(move |_| work());
        }
        work();
    });
}
