//! How many worker threads the forward pass's int8 convolutions use, chosen at run time from
//! the forward times the forward stage measures anyway.
//!
//! Measured on the 2-core AMD EPYC (Zen 4), 1248x384, int8 (runtime/README.md, "One core
//! taken"): idle, two threads run the forward pass 1.35x faster than one; with another process
//! busy on one core, one thread is faster (p50 75 against 85 ms) and much steadier (p99 101
//! against 132 ms), because the second worker only waits for its turn on the busy core. So:
//!
//! - **Full** (the maximum, what the start-up calibration measured): while the median of the last
//!   [`WINDOW`] forward times, each divided by the calibrated time of its anytime stage, stays
//!   below [`SLOW`]. Above it the machine is loaded: switch to one thread.
//! - **Reduced** (one thread): after [`PROBE_FIRST`] frames, then after twice as many each time
//!   up to [`PROBE_EVERY`], [`PROBE_LEN`] frames run with the maximum again; if their median
//!   ratio beats the reduced frames' by [`PROBE_GAIN`], the load is gone: back to full. (A short
//!   load, such as another process starting, costs a few frames on one thread, a lasting one a
//!   probe every few seconds.)
//!
//! The candle operations between the convolutions keep their thread count (candle fixes it at
//! start-up); the int8 convolutions are most of the int8 forward pass. A machine already loaded
//! when the runtime calibrates gives inflated calibrated times, and this policy then never sees
//! the load (a known limit).

use crate::deadline::MAX_STAGES;

/// Forward passes per decision.
pub const WINDOW: usize = 8;
/// Median time over calibration above which the full thread count is taken to be contended.
pub const SLOW: f64 = 1.4;
/// Frames before the first probe of the full thread count after reducing.
pub const PROBE_FIRST: usize = 8;
/// The most frames between probes while reduced.
pub const PROBE_EVERY: usize = 64;
/// Frames a probe runs with the full thread count.
pub const PROBE_LEN: usize = 3;
/// A probe switches back when its median ratio is below this share of the reduced frames'.
pub const PROBE_GAIN: f64 = 0.9;

/// Which thread count the next forward pass should use (see the module doc).
#[derive(Clone, Debug)]
pub struct ThreadPolicy {
    max: usize,
    calib_us: [f64; MAX_STAGES],
    reduced: bool,
    /// Recent ratios (time over calibration) at the current setting, a ring of `WINDOW`.
    recent: [f64; WINDOW],
    n_recent: usize,
    /// Ratios of the probe in progress (reduced only).
    probe: [f64; PROBE_LEN],
    n_probe: usize,
    since_probe: usize,
    /// Frames between probes now (doubles after each probe that keeps the reduced setting).
    probe_every: usize,
    switches: u64,
}

fn median(v: &mut [f64]) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

impl ThreadPolicy {
    /// A policy for up to `max` threads, with the forward times per anytime stage (µs) that
    /// the start-up calibration measured at `max` threads.
    pub fn new(max: usize, calib_us: [f64; MAX_STAGES]) -> Self {
        Self {
            max: max.max(1),
            calib_us,
            reduced: false,
            recent: [0.0; WINDOW],
            n_recent: 0,
            probe: [0.0; PROBE_LEN],
            n_probe: 0,
            since_probe: 0,
            probe_every: PROBE_FIRST,
            switches: 0,
        }
    }

    /// The most threads it uses.
    pub fn max(&self) -> usize {
        self.max
    }

    /// The calibrated forward time of `stage` (µs).
    pub fn calibrated_us(&self, stage: usize) -> f64 {
        self.calib_us[stage.min(MAX_STAGES - 1)]
    }

    /// Threads for the next forward pass.
    pub fn threads(&self) -> usize {
        if self.reduced && !self.probing() {
            1
        } else {
            self.max
        }
    }

    /// Times the setting changed between full and reduced (probes not counted).
    pub fn switches(&self) -> u64 {
        self.switches
    }

    /// Whether the reduced setting is in effect (between probes).
    pub fn is_reduced(&self) -> bool {
        self.reduced
    }

    fn probing(&self) -> bool {
        self.since_probe >= self.probe_every
    }

    fn restart(&mut self, reduced: bool) {
        if reduced != self.reduced {
            self.switches += 1;
        }
        self.reduced = reduced;
        self.n_recent = 0;
        self.n_probe = 0;
        self.since_probe = 0;
        self.probe_every = PROBE_FIRST;
    }

    /// A forward pass up to anytime stage `stage` took `us` with [`Self::threads`] threads.
    pub fn observe(&mut self, stage: usize, us: f64) {
        let calib = self.calib_us[stage.min(MAX_STAGES - 1)];
        if self.max == 1 || calib.is_nan() || calib <= 0.0 || !us.is_finite() {
            return;
        }
        let ratio = us / calib;
        if self.reduced && self.probing() {
            self.probe[self.n_probe] = ratio;
            self.n_probe += 1;
            if self.n_probe == PROBE_LEN {
                let mut probe = self.probe;
                let at_full = median(&mut probe);
                let n = self.n_recent.min(WINDOW);
                let mut recent = self.recent;
                let at_one = median(&mut recent[..n.max(1)]);
                if n > 0 && at_full < PROBE_GAIN * at_one {
                    self.restart(false);
                } else {
                    self.n_probe = 0;
                    self.since_probe = 0;
                    self.probe_every = (2 * self.probe_every).min(PROBE_EVERY);
                }
            }
            return;
        }
        self.recent[self.n_recent % WINDOW] = ratio;
        self.n_recent += 1;
        if self.reduced {
            self.since_probe += 1;
        } else if self.n_recent >= WINDOW && median(&mut { self.recent }) > SLOW {
            self.restart(true);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const CALIB: [f64; MAX_STAGES] = [40_000.0, 45_000.0, 50_000.0, 54_000.0];

    /// Runs `frames` forward passes at stage 3 whose time depends on the thread count asked
    /// for (`time(threads)`); returns the thread counts used.
    fn run(p: &mut ThreadPolicy, frames: usize, time: impl Fn(usize) -> f64) -> Vec<usize> {
        (0..frames)
            .map(|_| {
                let t = p.threads();
                p.observe(3, time(t));
                t
            })
            .collect()
    }

    #[test]
    fn idle_machine_keeps_every_thread() {
        let mut p = ThreadPolicy::new(2, CALIB);
        let used = run(&mut p, 500, |t| if t == 2 { 55_000.0 } else { 73_000.0 });
        assert!(used.iter().all(|&t| t == 2));
        assert_eq!(p.switches(), 0);
    }

    #[test]
    fn a_busy_core_reduces_to_one_thread_and_probes_rarely() {
        let mut p = ThreadPolicy::new(2, CALIB);
        // One core taken: two threads 85 ms, one thread 75 ms (the measured medians).
        let used = run(&mut p, 400, |t| if t == 2 { 85_000.0 } else { 75_000.0 });
        // After WINDOW frames at full the median ratio 1.57 > SLOW: reduced.
        assert!(used[..WINDOW].iter().all(|&t| t == 2));
        assert_eq!(used[WINDOW], 1);
        assert!(p.is_reduced());
        assert_eq!(p.switches(), 1);
        // Afterwards only the probes run two threads, PROBE_LEN frames each, first after
        // PROBE_FIRST frames, then after 16, 32, 64, 64, ... frames.
        let full_after: Vec<usize> = (WINDOW..400).filter(|&i| used[i] == 2).collect();
        let mut want = Vec::new();
        let (mut at, mut gap) = (WINDOW, PROBE_FIRST);
        while at + gap < 400 {
            at += gap;
            want.extend((at..at + PROBE_LEN).filter(|&i| i < 400));
            at += PROBE_LEN;
            gap = (2 * gap).min(PROBE_EVERY);
        }
        assert_eq!(full_after, want);
    }

    #[test]
    fn the_load_going_away_brings_every_thread_back() {
        let mut p = ThreadPolicy::new(2, CALIB);
        run(&mut p, 100, |t| if t == 2 { 85_000.0 } else { 75_000.0 });
        assert!(p.is_reduced());
        // Idle again: one thread 73 ms, two 55 ms; the next probe sees it.
        let used = run(&mut p, PROBE_EVERY + PROBE_LEN + WINDOW + 20, |t| {
            if t == 2 { 55_000.0 } else { 73_000.0 }
        });
        assert!(!p.is_reduced());
        assert_eq!(p.switches(), 2);
        assert!(used[used.len() - 10..].iter().all(|&t| t == 2));
    }

    #[test]
    fn one_thread_machines_and_missing_calibration_change_nothing() {
        let mut one = ThreadPolicy::new(1, CALIB);
        assert!(run(&mut one, 100, |_| 1e6).iter().all(|&t| t == 1));
        let mut blind = ThreadPolicy::new(2, [0.0; MAX_STAGES]);
        assert!(run(&mut blind, 100, |_| 1e6).iter().all(|&t| t == 2));
    }
}
