//! Latency recording without allocation on the frame path, and the summaries printed at the end.
//!
//! A [`LatencyRecorder`] owns a ring of the most recent samples (microseconds, preallocated at
//! start) plus exact count, sum and maximum over the whole run; percentiles are computed from the
//! ring when a summary is asked for (outside the frame path, where sorting a copy is fine).

use serde::{Deserialize, Serialize};

/// The last `len` (at most `N`) values of a series in a fixed array, and their median: the
/// frame path's robust estimates (the camera period, the thread tuner's windows) without
/// allocation.
#[derive(Clone, Copy, Debug)]
pub struct MedianWindow<const N: usize> {
    values: [f64; N],
    len: usize,
    next: usize,
}

impl<const N: usize> Default for MedianWindow<N> {
    fn default() -> Self {
        Self::EMPTY
    }
}

impl<const N: usize> MedianWindow<N> {
    pub const EMPTY: Self = Self {
        values: [0.0; N],
        len: 0,
        next: 0,
    };

    /// Adds `v`, overwriting the oldest once `cap` (clamped to 1..=N) values are held.
    pub fn push(&mut self, v: f64, cap: usize) {
        let cap = cap.clamp(1, N);
        self.values[self.next % cap] = v;
        self.next = (self.next % cap + 1) % cap;
        self.len = (self.len + 1).min(cap);
    }

    /// Values held.
    pub fn len(&self) -> usize {
        self.len
    }

    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// The median (the upper one of an even count), `None` when empty.
    pub fn median(&self) -> Option<f64> {
        if self.len == 0 {
            return None;
        }
        let mut v = self.values;
        let v = &mut v[..self.len];
        v.sort_by(f64::total_cmp);
        Some(v[self.len / 2])
    }
}

/// Samples kept for percentiles: the last 65,536 frames (256 KiB per stage).
pub const DEFAULT_RING: usize = 1 << 16;

#[derive(Clone, Debug)]
pub struct LatencyRecorder {
    ring: Vec<u32>,
    next: usize,
    count: u64,
    sum_us: u64,
    max_us: u64,
}

impl LatencyRecorder {
    pub fn new(ring: usize) -> Self {
        Self {
            ring: Vec::with_capacity(ring.max(1)),
            next: 0,
            count: 0,
            sum_us: 0,
            max_us: 0,
        }
    }

    /// Records one sample; no allocation (the ring was reserved in `new`).
    pub fn record_us(&mut self, us: u64) {
        let v = us.min(u32::MAX as u64) as u32;
        if self.ring.len() < self.ring.capacity() {
            self.ring.push(v);
        } else {
            self.ring[self.next] = v;
            self.next = (self.next + 1) % self.ring.len();
        }
        self.count += 1;
        self.sum_us += us;
        self.max_us = self.max_us.max(us);
    }

    pub fn record_ns(&mut self, from_ns: u64, to_ns: u64) {
        self.record_us(crate::clock::us_between(from_ns, to_ns));
    }

    pub fn count(&self) -> u64 {
        self.count
    }

    /// Merges another recorder's samples in (for combining per-thread recorders).
    pub fn merge(&mut self, other: &LatencyRecorder) {
        let (count, sum) = (self.count, self.sum_us);
        for &v in &other.ring {
            self.record_us(v as u64);
        }
        self.count = count + other.count;
        self.sum_us = sum + other.sum_us;
        self.max_us = self.max_us.max(other.max_us);
    }

    pub fn summary(&self) -> Summary {
        let mut v: Vec<u32> = self.ring.clone();
        v.sort_unstable();
        Summary {
            n: self.count,
            p50_ms: percentile(&v, 0.50) / 1000.0,
            p99_ms: percentile(&v, 0.99) / 1000.0,
            max_ms: self.max_us as f64 / 1000.0,
            mean_ms: if self.count == 0 {
                0.0
            } else {
                self.sum_us as f64 / self.count as f64 / 1000.0
            },
        }
    }
}

/// Nearest-rank percentile of sorted samples (`q` in [0, 1]); 0 for no samples.
pub fn percentile(sorted: &[u32], q: f64) -> f64 {
    if sorted.is_empty() {
        return 0.0;
    }
    let rank = (q * sorted.len() as f64).ceil() as usize;
    sorted[rank.clamp(1, sorted.len()) - 1] as f64
}

#[derive(Clone, Copy, Debug, Default, Serialize, Deserialize, PartialEq)]
pub struct Summary {
    pub n: u64,
    pub p50_ms: f64,
    pub p99_ms: f64,
    pub max_ms: f64,
    pub mean_ms: f64,
}

impl Summary {
    pub fn to_json(&self) -> serde_json::Value {
        serde_json::to_value(self).unwrap_or_default()
    }

    /// p99 / p50 (the fixed-latency figure for GOAPP); 0 when there are no samples.
    pub fn p99_over_p50(&self) -> f64 {
        if self.p50_ms > 0.0 {
            self.p99_ms / self.p50_ms
        } else {
            0.0
        }
    }
}

/// Markdown table of named summaries.
pub fn markdown_table(rows: &[(String, Summary)]) -> String {
    let mut s = String::from(
        "| stage | n | p50 ms | p99 ms | max ms | mean ms |\n|---|---|---|---|---|---|\n",
    );
    for (name, r) in rows {
        s.push_str(&format!(
            "| {name} | {} | {:.2} | {:.2} | {:.2} | {:.2} |\n",
            r.n, r.p50_ms, r.p99_ms, r.max_ms, r.mean_ms
        ));
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn median_window_keeps_the_last_values() {
        let mut w = MedianWindow::<4>::EMPTY;
        assert_eq!(w.median(), None);
        for v in [5.0, 1.0, 3.0] {
            w.push(v, 3);
        }
        assert_eq!((w.len(), w.median()), (3, Some(3.0)));
        // The oldest (5) goes: 1, 3, 9 -> 3; then 3, 9, 10 -> 9.
        w.push(9.0, 3);
        assert_eq!(w.median(), Some(3.0));
        w.push(10.0, 3);
        assert_eq!((w.len(), w.median()), (3, Some(9.0)));
        // An even count gives the upper median; a cap above N is N.
        let mut w = MedianWindow::<2>::default();
        for v in [4.0, 2.0, 8.0] {
            w.push(v, 10);
        }
        assert_eq!((w.len(), w.median()), (2, Some(8.0)));
    }

    #[test]
    fn percentiles_by_hand() {
        let v: Vec<u32> = (1..=100).collect();
        assert_eq!(percentile(&v, 0.5), 50.0);
        assert_eq!(percentile(&v, 0.99), 99.0);
        assert_eq!(percentile(&v, 1.0), 100.0);
        assert_eq!(percentile(&[], 0.5), 0.0);
    }

    #[test]
    fn ring_keeps_latest_and_exact_max() {
        let mut r = LatencyRecorder::new(4);
        for us in [5000, 1000, 2000, 3000, 4000, 1000] {
            r.record_us(us);
        }
        let s = r.summary();
        assert_eq!(s.n, 6);
        assert_eq!(s.max_ms, 5.0);
        // ring holds 2000, 3000, 4000, 1000 (the 5000 and first 1000 were overwritten)
        assert_eq!(s.p50_ms, 2.0);
        assert!((s.mean_ms - 16.0 / 6.0).abs() < 1e-9);
    }

    #[test]
    fn merge_adds_counts() {
        let mut a = LatencyRecorder::new(8);
        let mut b = LatencyRecorder::new(8);
        a.record_us(1000);
        b.record_us(3000);
        b.record_us(2000);
        a.merge(&b);
        let s = a.summary();
        assert_eq!(s.n, 3);
        assert_eq!(s.max_ms, 3.0);
        assert_eq!(s.p50_ms, 2.0);
    }
}
