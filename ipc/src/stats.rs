//! Latency summaries (nearest-rank percentiles) for the sink and the benchmark.

/// p50 / p99 / max of a set of samples (nanoseconds or any unit).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Summary {
    pub count: usize,
    pub p50: u64,
    pub p99: u64,
    pub max: u64,
}

/// Nearest-rank percentile `q` in [0, 1] of sorted `v` (empty: 0).
pub fn percentile(sorted: &[u64], q: f64) -> u64 {
    if sorted.is_empty() {
        return 0;
    }
    let rank = (q * sorted.len() as f64).ceil() as usize;
    sorted[rank.clamp(1, sorted.len()) - 1]
}

/// Sorts `v` in place and summarises it.
pub fn summarize(v: &mut [u64]) -> Summary {
    v.sort_unstable();
    Summary {
        count: v.len(),
        p50: percentile(v, 0.5),
        p99: percentile(v, 0.99),
        max: v.last().copied().unwrap_or(0),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn nearest_rank_by_hand() {
        let mut v: Vec<u64> = (1..=100).rev().collect();
        let s = summarize(&mut v);
        assert_eq!((s.count, s.p50, s.p99, s.max), (100, 50, 99, 100));
        assert_eq!(percentile(&[7], 0.99), 7);
        assert_eq!(summarize(&mut []), Summary::default());
    }
}
