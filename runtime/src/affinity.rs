//! Pinning threads to cores (Linux `sched_setaffinity`), and the 2-core layouts.
//!
//! Threads inherit the affinity of the thread that creates them, so pinning the forward thread
//! before its first candle call also places candle's worker pool (created lazily on first use).
//!
//! # The 2-core configuration
//! Four stage threads: receive (straight into the network input), forward, post (occlusion mask +
//! GOAPP), publish. Only the forward is heavy (about 95 % of a frame's CPU time in the bench
//! below, measured when a fifth thread converted the images); the other three sleep on their queues
//! and wake for a few milliseconds per frame. So the forward gets both cores (candle and the net's
//! rayon ops with 2 threads), and the light stages run wherever the scheduler finds room: the
//! [`CoreLayout::Shared`] default. The alternatives, kept as `gousm run --layout`:
//! [`CoreLayout::LightOnCore1`] pins the light stages to the second core, and
//! [`CoreLayout::Split`] gives the forward one core and one thread.
//!
//! Measured with `cargo bench -p gousm-benches --bench runtime` (GOUSM_BENCH_FRAMES=100, edge
//! preset, random weights, closed-loop camera over iceoryx2), 2 cores, 2026-12-13 23:56 UTC, on
//! the team's shared machine under a load average of 8-10 (the runtime process averaged 0.8-0.97
//! cores: absolute times are inflated and p99s are dominated by other processes):
//!
//! | size | layout | forward p50 / p99 ms | capture->consumer p50 / p99 ms | e2e p99 / forward p99 |
//! |---|---|---|---|---|
//! | 1248x384 | Shared | 86.7 / 177.8 | 97.9 / 188.4 | 1.060 |
//! | 1248x384 | LightOnCore1 | 99.9 / 223.8 | 110.5 / 238.2 | 1.064 |
//! | 1248x384 | Split | 74.7 / 143.2 | 86.0 / 154.4 | 1.078 |
//! | 640x192 | Shared | 18.0 / 50.5 | 20.9 / 55.6 | 1.101 |
//! | 640x192 | LightOnCore1 | 24.0 / 51.3 | 26.5 / 53.6 | 1.045 |
//! | 640x192 | Split | 19.6 / 24.1 | 22.3 / 29.0 | 1.202 |
//!
//! An earlier run (23:36 UTC, load ~14, open-loop camera) ranked them differently (Shared best
//! at 1248x384 p50, Split best at 640x192): on this contended machine the layouts are within its
//! noise of each other, except that pinning the light stages to one core (LightOnCore1) never won
//! at 1248x384 (they queue behind a candle worker on that core). Shared, the simplest, stays the
//! default; the measurement should be repeated on an idle 2-core machine.

use serde::{Deserialize, Serialize};

/// Where the pipeline's threads run on a 2-core machine.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
pub enum CoreLayout {
    /// No pinning; candle gets 2 threads; the scheduler places everything.
    Shared,
    /// Forward (and candle's 2 workers) on cores 0-1; the light stages pinned to core 1.
    LightOnCore1,
    /// Forward with 1 candle thread pinned to core 0; the light stages on core 1.
    Split,
}

impl CoreLayout {
    /// Candle worker threads for this layout.
    pub fn candle_threads(self) -> usize {
        match self {
            CoreLayout::Shared | CoreLayout::LightOnCore1 => 2,
            CoreLayout::Split => 1,
        }
    }

    pub fn forward_cpus(self) -> Option<&'static [usize]> {
        match self {
            CoreLayout::Shared => None,
            CoreLayout::LightOnCore1 => Some(&[0, 1]),
            CoreLayout::Split => Some(&[0]),
        }
    }

    pub fn light_cpus(self) -> Option<&'static [usize]> {
        match self {
            CoreLayout::Shared => None,
            CoreLayout::LightOnCore1 | CoreLayout::Split => Some(&[1]),
        }
    }

    /// Sets candle's thread count (and the int8 convolutions', where `GOUSM_THREADS` does not
    /// already) through their environment variables. Call before any candle
    /// operation and before other threads exist (the variables are read once, on first use).
    ///
    /// # Safety
    /// No other thread may read or write the environment at the same time.
    pub unsafe fn export_candle_threads(self) {
        let n = self.candle_threads().to_string();
        // SAFETY: the caller guarantees no concurrent environment access.
        unsafe {
            std::env::set_var("CANDLE_NUM_THREADS", &n);
            std::env::set_var("RAYON_NUM_THREADS", &n);
            // The int8 convolutions' own workers (`quant::ops::default_threads`), no more than
            // the cores, unless the user chose them.
            if std::env::var_os("GOUSM_THREADS").is_none() {
                let cores = std::thread::available_parallelism().map_or(1, |c| c.get());
                let q = self.candle_threads().min(cores).to_string();
                std::env::set_var("GOUSM_THREADS", q);
            }
        }
    }
}

/// The CPUs this process may run on, in order (read once, before any thread is pinned):
/// "core 0" and "core 1" in the layouts are the first and second of these.
pub fn allowed_cpus() -> &'static [usize] {
    static CPUS: std::sync::OnceLock<Vec<usize>> = std::sync::OnceLock::new();
    CPUS.get_or_init(|| {
        // SAFETY: cpu_set_t is plain data; sched_getaffinity writes at most its size.
        unsafe {
            let mut set: libc::cpu_set_t = std::mem::zeroed();
            if libc::sched_getaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &mut set) != 0 {
                return vec![0];
            }
            (0..libc::CPU_SETSIZE as usize)
                .filter(|&c| libc::CPU_ISSET(c, &set))
                .collect()
        }
    })
}

/// Pins the calling thread to the layout's cores `cores` (indices into [`allowed_cpus`];
/// indices past the machine's CPUs are ignored). Returns false when nothing could be pinned
/// (the kernel refused, or none of the cores exists); the thread then runs unpinned.
pub fn pin_current_thread(cores: &[usize]) -> bool {
    let cpus = allowed_cpus();
    // SAFETY: cpu_set_t is plain data; CPU_ZERO/CPU_SET only write inside it.
    unsafe {
        let mut set: libc::cpu_set_t = std::mem::zeroed();
        libc::CPU_ZERO(&mut set);
        let mut any = false;
        for &c in cores.iter().filter_map(|&i| cpus.get(i)) {
            libc::CPU_SET(c, &mut set);
            any = true;
        }
        any && libc::sched_setaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &set) == 0
    }
}
