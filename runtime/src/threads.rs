//! How many threads the forward pass uses, chosen at run time from its own timings.
//!
//! The forward pass is calibrated with every core it is given. When another process takes one of
//! the two cores, two workers share one free core and the pass gets slower than with one worker:
//! the second worker's chunks wait for a core, and the caller waits for them (measured with a busy
//! loop on one core of the 2-core AMD EPYC, Zen 4, 2026-12-21: int8 forward p50 71-81 ms with 2
//! threads, 68-72 ms with 1; idle: 54 ms with 2, 73 ms with 1). No fixed count is right for both,
//! so the forward stage asks a [`ThreadTuner`] after every pass.
//!
//! The tuner compares the passes' times relative to the start-up calibration of their anytime
//! stage (so a change of stage is not a change of speed), as medians of short windows (one slow
//! frame does not decide):
//! - at start-up the pipeline times the last stage with one thread less as well, and starts
//!   with fewer threads where that is faster (a load already there when the calibration ran,
//!   which then counts it in: [`ThreadTuner::starting_at`]);
//! - with all threads, when the median ratio of the last [`TunerParams::window`] passes is above
//!   `1 + slowdown` times the best median seen with all threads (the calibration at first; the
//!   best follows a lasting rise slowly, 1 % of the gap per pass), something else runs: it tries
//!   one thread less for a window;
//! - with fewer threads, every [`TunerParams::probe_every`] passes it tries one more for a window
//!   (the load may have gone);
//! - a trial alternates the two counts pass by pass, a window of each, so that a load that changes
//!   during the trial weighs on both; the other count wins when its median beats the settled
//!   one's by more than `hysteresis`. After a trial, no other starts for `probe_every` passes.
//!
//! Its state is fixed arrays: no allocation per frame.
//!
//! # Off by default (`gousm run --adapt-threads`)
//! `gousm demo --seconds 12 --budget-ms none [--adapt-threads]`, 1248x384 int8, the 2-core AMD
//! EPYC (Zen 4), 2026-12-21 06:25-06:36 UTC, a low-priority training job (nice 10) on the
//! machine throughout, alternated runs, forward p50 / p99 ms:
//!
//! | load | tuned | fixed (2 threads) |
//! |---|---|---|
//! | busy loop on core 1 | 66.6 / 94.2, 78.4 / 108.7, 85.2 / 129.4 | 64.1 / 90.3, 78.9 / 125.1, 78.5 / 127.8 |
//! | none besides the job | 50.9 / 106.9, 67.1 / 107.7 | 53.6 / 77.5, 62.7 / 93.7 |
//!
//! Under the busy loop one thread was no faster than two beyond the noise (earlier runs the same
//! day without the training job: 68-72 ms with one, 71-81 ms with two), and without it the
//! tuner's trials (a noisy machine trips the slowdown rule) cost p99. So it stays an option for
//! CPUs where oversubscription costs more; the default keeps every thread.

use crate::stats::MedianWindow;

/// When the [`ThreadTuner`] tries another thread count.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TunerParams {
    /// Passes per window (the median of a window is compared), at most [`MAX_WINDOW`].
    pub window: usize,
    /// Relative slowdown against the calibration that starts a trial of fewer threads.
    pub slowdown: f64,
    /// A trial must beat the window before it by this fraction to be kept.
    pub hysteresis: f64,
    /// Passes between trials (and between a trial and the next).
    pub probe_every: usize,
}

/// The longest window a tuner keeps.
pub const MAX_WINDOW: usize = 16;

impl Default for TunerParams {
    /// Windows of 6 passes (0.6 s at 10 Hz), a trial when the passes are 15 % slower than
    /// calibrated, kept for a 3 % gain, at most one trial per 50 passes (5 s at 10 Hz).
    fn default() -> Self {
        Self {
            window: 6,
            slowdown: 0.15,
            hysteresis: 0.03,
            probe_every: 50,
        }
    }
}

/// Ratios of the last passes.
type Window = MedianWindow<MAX_WINDOW>;

#[derive(Clone, Copy, Debug)]
enum Phase {
    /// Running at the chosen count; `since` passes since the last trial.
    Settled { since: usize },
    /// Passes alternate between the chosen count (`settled`) and `other`, a window of each
    /// (in [`ThreadTuner::trial`]).
    Trial { settled: usize, other: usize },
}

/// Picks the forward pass's thread count from its timings (see the module doc).
#[derive(Clone, Debug)]
pub struct ThreadTuner {
    params: TunerParams,
    max: usize,
    threads: usize,
    phase: Phase,
    window: Window,
    /// A trial's windows: at the settled count, at the other.
    trial: [Window; 2],
    /// The best window median seen with all threads (1 = the calibration).
    best_at_max: f64,
    /// Passes run at each count (index = threads - 1), for the run's report.
    passes: [u64; MAX_THREADS],
    changes: u64,
    trials: u64,
}

/// The most threads the tuner counts passes for.
pub const MAX_THREADS: usize = 16;

impl ThreadTuner {
    /// Starts at `max` threads (the count the calibration ran with).
    pub fn new(max: usize, params: TunerParams) -> Self {
        let window = params.window.clamp(1, MAX_WINDOW);
        Self {
            params: TunerParams { window, ..params },
            max: max.clamp(1, MAX_THREADS),
            threads: max.clamp(1, MAX_THREADS),
            phase: Phase::Settled { since: 0 },
            window: Window::EMPTY,
            trial: [Window::EMPTY; 2],
            best_at_max: 1.0,
            passes: [0; MAX_THREADS],
            changes: 0,
            trials: 0,
        }
    }

    /// Starts at `threads` instead of every thread (clamped to 1..=max): the start-up timing
    /// found fewer threads faster.
    pub fn starting_at(mut self, threads: usize) -> Self {
        self.threads = threads.clamp(1, self.max);
        self
    }

    /// Back to every thread with nothing observed (after a recalibration); the counts of passes
    /// so far are kept.
    pub fn restart(&mut self) {
        self.threads = self.max;
        self.best_at_max = 1.0;
        self.phase = Phase::Settled { since: 0 };
        self.window = Window::EMPTY;
    }

    /// The thread count the next pass should use.
    pub fn threads(&self) -> usize {
        self.threads
    }

    /// The count settled on (during a trial, the one it is compared with).
    pub fn settled(&self) -> usize {
        match self.phase {
            Phase::Trial { settled, .. } => settled,
            Phase::Settled { .. } => self.threads,
        }
    }

    /// Passes run with `n` threads so far.
    pub fn passes_with(&self, n: usize) -> u64 {
        n.checked_sub(1)
            .and_then(|i| self.passes.get(i))
            .copied()
            .unwrap_or(0)
    }

    /// Trials that changed the settled count.
    pub fn changes(&self) -> u64 {
        self.changes
    }

    /// Trials run (each alternates the two counts for a window of passes at each).
    pub fn trials(&self) -> u64 {
        self.trials
    }

    /// A pass with [`Self::threads`] threads took `ratio` times its stage's calibrated time.
    /// Returns the new count when the next pass should use another one.
    pub fn observe(&mut self, ratio: f64) -> Option<usize> {
        if !(ratio.is_finite() && ratio > 0.0) {
            return None;
        }
        let p = self.params;
        let ran = self.threads;
        self.passes[ran - 1] += 1;
        let next = match &mut self.phase {
            Phase::Settled { since } => {
                *since += 1;
                let since = *since;
                self.window.push(ratio, p.window);
                if self.window.len() < p.window {
                    return None;
                }
                let median = self.window.median()?;
                if ran == self.max {
                    self.best_at_max =
                        median.min(self.best_at_max + 0.01 * (median - self.best_at_max));
                }
                let rested = since >= p.probe_every;
                let other = if ran < self.max && rested {
                    ran + 1
                } else if ran == self.max
                    && self.max > 1
                    && median > self.best_at_max * (1.0 + p.slowdown)
                    // the first trial needs no rest: the load can be there from the start
                    && (rested || self.trials == 0)
                {
                    ran - 1
                } else {
                    return None;
                };
                self.trials += 1;
                self.phase = Phase::Trial {
                    settled: ran,
                    other,
                };
                self.trial = [Window::EMPTY; 2];
                other
            }
            Phase::Trial { settled, other } => {
                let (settled, other) = (*settled, *other);
                let [at_settled, at_other] = &mut self.trial;
                if ran == other {
                    at_other.push(ratio, p.window);
                } else {
                    at_settled.push(ratio, p.window);
                }
                let done = at_settled.len() >= p.window && at_other.len() >= p.window;
                if !done {
                    // Alternate, so that a load that changes during the trial weighs on both.
                    if ran == other { settled } else { other }
                } else {
                    let (a, b) = (at_settled.median()?, at_other.median()?);
                    let winner = if b < a * (1.0 - p.hysteresis) {
                        other
                    } else {
                        settled
                    };
                    self.phase = Phase::Settled { since: 0 };
                    self.window = Window::EMPTY;
                    if winner != settled {
                        self.changes += 1;
                    }
                    winner
                }
            }
        };
        self.threads = next;
        (next != ran).then_some(next)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Runs `passes` passes whose ratio at `n` threads is `speed(n)`; the thread count of each.
    fn run(t: &mut ThreadTuner, passes: usize, mut speed: impl FnMut(usize) -> f64) -> Vec<usize> {
        (0..passes)
            .map(|_| {
                let n = t.threads();
                if let Some(m) = t.observe(speed(n)) {
                    assert_eq!(m, t.threads(), "the returned count is the next pass's");
                    assert_ne!(m, n, "only changes are returned");
                }
                n
            })
            .collect()
    }

    #[test]
    fn an_idle_machine_keeps_every_thread() {
        let mut t = ThreadTuner::new(2, TunerParams::default());
        // Calibrated speed, then a little slower with one slow outlier per window.
        let used = run(&mut t, 500, |_| 1.0);
        assert!(used.iter().all(|&n| n == 2));
        let mut i = 0;
        let used = run(&mut t, 500, |_| {
            i += 1;
            if i % 6 == 0 { 3.0 } else { 1.05 }
        });
        assert!(used.iter().all(|&n| n == 2));
        assert_eq!((t.trials(), t.passes_with(2)), (0, 1000));
    }

    #[test]
    fn a_busy_core_moves_to_one_thread_and_probes_back() {
        let p = TunerParams::default();
        let mut t = ThreadTuner::new(2, p);
        // One core taken: two threads 1.48x calibrated, one thread 1.33x (the measured case).
        let loaded = |n: usize| if n == 2 { 1.48 } else { 1.33 };
        let used = run(&mut t, 200, loaded);
        // A window at 2, then a trial alternating 1 and 2, then 1 ...
        assert!(used[..p.window].iter().all(|&n| n == 2));
        let trial = &used[p.window..3 * p.window];
        assert!(trial.chunks(2).all(|c| c == [1, 2]), "{trial:?}");
        assert!(
            used[3 * p.window..3 * p.window + p.probe_every - 1]
                .iter()
                .all(|&n| n == 1)
        );
        // ... and every probe_every passes a trial with 2, which loses.
        assert_eq!(t.settled(), 1);
        assert_eq!(t.changes(), 1);
        let trials = t.trials() as usize;
        assert!(trials >= 2, "it probes");
        let at_two = t.passes_with(2) as usize;
        assert!(
            at_two <= p.window + trials * p.window && at_two > p.window * trials,
            "{at_two}"
        );
        // The load goes: one thread is now 1.35x, two 1.0x; the next probe keeps two.
        let used = run(
            &mut t,
            2 * p.probe_every,
            |n| if n == 2 { 1.0 } else { 1.35 },
        );
        assert_eq!((*used.last().unwrap(), t.settled()), (2, 2));
        assert_eq!(t.changes(), 2);
        let n = t.passes_with(1) + t.passes_with(2);
        assert_eq!(n, 200 + 2 * p.probe_every as u64);
    }

    #[test]
    fn a_load_that_changes_during_a_trial_weighs_on_both_counts() {
        // Every pass 1 % slower than the one before, whatever the count: sequential windows
        // would find the later count slower; alternating passes find no difference.
        let p = TunerParams::default();
        let mut t = ThreadTuner::new(2, p);
        let mut k = 1.5;
        let used = run(&mut t, p.window * 3, |_| {
            k *= 1.01;
            k
        });
        assert_eq!(t.trials(), 1);
        assert_eq!(t.changes(), 0, "{used:?}");
        assert_eq!(t.threads(), 2);
    }

    #[test]
    fn a_trial_that_does_not_help_rests() {
        let p = TunerParams::default();
        let mut t = ThreadTuner::new(2, p);
        // Slower than calibrated at any count: one trial, then one per probe_every at most.
        run(&mut t, 3 * p.probe_every, |_| 1.4);
        assert!((1..=3).contains(&t.trials()), "{} trials", t.trials());
        assert_eq!(t.changes(), 0);
        assert_eq!(t.threads(), 2);
        assert_eq!(t.passes_with(1) as usize, t.trials() as usize * p.window);
    }

    #[test]
    fn a_load_after_a_fast_start_is_seen_against_the_best_and_a_start_at_fewer_probes_up() {
        let p = TunerParams::default();
        // Calibrated under a load that then went: two threads at 0.7 for a while (the best
        // follows), then the load is back at 1.0 (only 1.0x calibrated, but 1.43x the best).
        let mut t = ThreadTuner::new(2, p);
        assert!(run(&mut t, 100, |_| 0.7).iter().all(|&n| n == 2));
        run(&mut t, 4 * p.window, |n| if n == 2 { 1.0 } else { 0.9 });
        assert_eq!((t.threads(), t.changes()), (1, 1));
        // Started at one thread (the start-up timing found it faster): it probes two later.
        let mut t = ThreadTuner::new(2, p).starting_at(1);
        assert_eq!(t.threads(), 1);
        let used = run(&mut t, p.probe_every + 2 * p.window + 1, |n| {
            if n == 2 { 0.7 } else { 1.0 }
        });
        assert_eq!(*used.last().unwrap(), 2, "{used:?}");
        assert_eq!(ThreadTuner::new(2, p).starting_at(9).threads(), 2);
    }

    #[test]
    fn one_thread_and_bad_timings_change_nothing() {
        let mut t = ThreadTuner::new(1, TunerParams::default());
        assert!(run(&mut t, 100, |_| 5.0).iter().all(|&n| n == 1));
        let mut t = ThreadTuner::new(2, TunerParams::default());
        for r in [f64::NAN, f64::INFINITY, 0.0, -1.0] {
            assert_eq!(t.observe(r), None);
        }
        assert_eq!(t.passes_with(2), 0);
    }
}
