//! One clock for every process on the machine: `CLOCK_MONOTONIC` in nanoseconds.
//!
//! Capture stamps written by the camera process and publish stamps written by `gousm run` are
//! compared across processes, so they must come from the same system-wide monotonic clock
//! (`std::time::Instant` is that clock on Linux, but its value is opaque).

/// Nanoseconds of `CLOCK_MONOTONIC` (system-wide, not affected by wall-clock jumps): the clock
/// of the IPC headers' stamps.
#[inline]
pub fn now_ns() -> u64 {
    gousm_ipc::monotonic_ns()
}

/// Microseconds from `from_ns` to `to_ns` (0 when `to_ns` is earlier).
pub fn us_between(from_ns: u64, to_ns: u64) -> u64 {
    to_ns.saturating_sub(from_ns) / 1000
}

/// CPU time of the calling thread in nanoseconds (`CLOCK_THREAD_CPUTIME_ID`): time the thread
/// ran, not counting time it waited for a core (benchmarks on a shared machine).
pub fn thread_cpu_ns() -> u64 {
    gousm_ipc::clock_ns(libc::CLOCK_THREAD_CPUTIME_ID)
}

/// Process CPU time (user + system) in seconds, all threads.
pub fn process_cpu_seconds() -> f64 {
    let mut ru: libc::rusage = unsafe { std::mem::zeroed() };
    // SAFETY: `ru` is a valid, writable rusage.
    unsafe {
        libc::getrusage(libc::RUSAGE_SELF, &mut ru);
    }
    let tv = |t: libc::timeval| t.tv_sec as f64 + t.tv_usec as f64 * 1e-6;
    tv(ru.ru_utime) + tv(ru.ru_stime)
}

/// CPU time (user + system, all threads) of process `pid` in seconds, from `/proc/PID/stat`;
/// `None` when unreadable (gone, no permission, not Linux).
pub fn cpu_seconds_of(pid: u32) -> Option<f64> {
    let s = std::fs::read_to_string(format!("/proc/{pid}/stat")).ok()?;
    parse_stat_cpu_ticks(&s).map(|ticks| {
        // SAFETY: sysconf has no memory-safety preconditions.
        let hz = unsafe { libc::sysconf(libc::_SC_CLK_TCK) }.max(1);
        ticks as f64 / hz as f64
    })
}

/// utime + stime (fields 14 and 15, clock ticks) of a `/proc/PID/stat` line. The command name
/// (field 2) is in parentheses and may contain spaces: fields are counted after its `)`.
fn parse_stat_cpu_ticks(stat: &str) -> Option<u64> {
    let rest = &stat[stat.rfind(')')? + 1..];
    let mut f = rest.split_whitespace().skip(11); // field 3 is the first after ')'
    let utime: u64 = f.next()?.parse().ok()?;
    let stime: u64 = f.next()?.parse().ok()?;
    Some(utime + stime)
}

/// Resident set size of this process in bytes (from /proc/self/statm), 0 when unreadable.
pub fn rss_bytes() -> u64 {
    rss_bytes_of_path("/proc/self/statm")
}

/// Resident set size of process `pid` in bytes, 0 when unreadable (gone, no permission).
pub fn rss_bytes_of(pid: u32) -> u64 {
    rss_bytes_of_path(&format!("/proc/{pid}/statm"))
}

fn rss_bytes_of_path(path: &str) -> u64 {
    let Ok(s) = std::fs::read_to_string(path) else {
        return 0;
    };
    let pages: u64 = s
        .split_whitespace()
        .nth(1)
        .and_then(|v| v.parse().ok())
        .unwrap_or(0);
    // SAFETY: sysconf has no memory-safety preconditions.
    let page = unsafe { libc::sysconf(libc::_SC_PAGESIZE) };
    pages * page.max(0) as u64
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn stat_cpu_fields_after_a_name_with_spaces() {
        let line = "4242 (gousm camera) S 1 2 3 4 5 6 7 8 9 10 250 50 0 0 20 0 3 0 100";
        assert_eq!(parse_stat_cpu_ticks(line), Some(300));
        assert_eq!(parse_stat_cpu_ticks("garbage"), None);
    }

    #[test]
    fn own_cpu_time_grows_while_spinning() {
        let pid = std::process::id();
        let t0 = cpu_seconds_of(pid).expect("/proc/PID/stat of this process");
        let start = std::time::Instant::now();
        while cpu_seconds_of(pid).unwrap() <= t0 {
            assert!(start.elapsed().as_secs() < 30, "CPU time never advanced");
            std::hint::spin_loop();
        }
        assert_eq!(cpu_seconds_of(u32::MAX), None);
    }
}
