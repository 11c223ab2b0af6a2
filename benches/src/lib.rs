//! Benchmark-only crate: see benches/. Holds what every bench prints first: where it ran.

use gousm_model::ops::F32Path;
use gousm_model::quant::kernel::Path;

/// The CPU's model name (`/proc/cpuinfo` on Linux; "unknown" elsewhere).
pub fn cpu_model() -> String {
    std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("model name"))
                .and_then(|l| l.split(':').nth(1))
                .map(|v| v.trim().to_string())
        })
        .unwrap_or_else(|| "unknown".into())
}

/// The SIMD extensions the kernels look for that this CPU has.
pub fn isa_found() -> Vec<&'static str> {
    #[cfg(target_arch = "x86_64")]
    {
        let mut v = Vec::new();
        macro_rules! probe {
            ($($f:tt),*) => {
                $(if std::arch::is_x86_feature_detected!($f) {
                    v.push($f);
                })*
            };
        }
        probe!(
            "avx2",
            "fma",
            "avxvnni",
            "avx512f",
            "avx512bw",
            "avx512vl",
            "avx512vnni"
        );
        v
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        Vec::new()
    }
}

/// One line: CPU model, SIMD found, the f32 and int8 paths this process uses (after
/// `GOUSM_F32_PATH` / `GOUSM_QUANT_PATH`), the thread count and the UTC time of the run.
pub fn where_run() -> String {
    let secs = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_secs())
        .unwrap_or(0);
    format!(
        "ran on: {} | SIMD: {} | f32 path: {} (available: {}) | int8 path: {} (available: {}) | \
         threads: {} | unix time {secs}",
        cpu_model(),
        isa_found().join(" "),
        F32Path::selected().name(),
        names(F32Path::available().into_iter().map(|p| p.name())),
        Path::best().name(),
        names(Path::available().into_iter().map(|p| p.name())),
        std::thread::available_parallelism().map_or(1, |n| n.get()),
    )
}

fn names(it: impl Iterator<Item = &'static str>) -> String {
    it.collect::<Vec<_>>().join(",")
}

/// Median thread CPU time (ms) of `reps` calls of `f`, after one warm-up call: on a machine
/// shared with other work, wall-clock figures include time spent waiting for a core; this does
/// not.
pub fn cpu_median_ms(reps: usize, mut f: impl FnMut()) -> f64 {
    use gousm_runtime::clock::thread_cpu_ns;
    f();
    let mut v: Vec<u64> = (0..reps.max(1))
        .map(|_| {
            let t = thread_cpu_ns();
            f();
            thread_cpu_ns() - t
        })
        .collect();
    v.sort_unstable();
    v[v.len() / 2] as f64 / 1e6
}
