//! Threading of the row kernels: chunks taken from a shared counter by the caller and rayon's
//! workers, so that a worker slowed by other processes takes fewer chunks.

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
    let chunk = n.div_ceil(threads * 8).max(1);
    let next = std::sync::atomic::AtomicUsize::new(0);
    let work = || {
        loop {
            let b = next.fetch_add(chunk, std::sync::atomic::Ordering::Relaxed);
            if b >= n {
                break;
            }
            f(b, (b + chunk).min(n));
        }
    };
    let work = &work;
    rayon::scope(|s| {
        for _ in 1..threads {
            s.spawn(move |_| work());
        }
        work();
    });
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
    use std::sync::atomic::{AtomicUsize, Ordering};
    let threads = threads.clamp(1, 16).min(na.max(nb)).max(1);
    if threads == 1 {
        fa(0, na);
        fb(0, nb);
        return;
    }
    let ca = na.div_ceil(threads * 8).max(1);
    let cb = nb.div_ceil(threads * 8).max(1);
    let (next_a, done_a, next_b) = (
        AtomicUsize::new(0),
        AtomicUsize::new(0),
        AtomicUsize::new(0),
    );
    let work = || {
        loop {
            let b = next_a.fetch_add(ca, Ordering::Relaxed);
            if b >= na {
                break;
            }
            let e = (b + ca).min(na);
            fa(b, e);
            done_a.fetch_add(e - b, Ordering::Release);
        }
        let mut spins = 0u32;
        while done_a.load(Ordering::Acquire) < na {
            spins += 1;
            if spins < 2000 {
                std::hint::spin_loop();
            } else {
                std::thread::yield_now();
            }
        }
        loop {
            let b = next_b.fetch_add(cb, Ordering::Relaxed);
            if b >= nb {
                break;
            }
            fb(b, (b + cb).min(nb));
        }
    };
    let work = &work;
    rayon::scope(|s| {
        for _ in 1..threads {
            s.spawn(move |_| work());
        }
        work();
    });
}
