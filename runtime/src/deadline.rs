//! Deadline policy: which anytime stage the forward pass stops at for one frame.
//!
//! The network's forward pass yields one disparity map per anytime stage (1/8, 1/4, 1/2, full
//! resolution); computing up to stage `k` costs more the larger `k` is. A frame has a latency
//! budget counted from its capture stamp. When the forward stage takes a frame, it knows the
//! frame's age; it predicts, for every stage `k`, the time of a forward pass ending at `k`, plus
//! the time of the stages after the forward (post-processing and publishing), and picks the
//! largest `k` that still meets the budget. A frame for which not even stage 0 fits is dropped
//! and counted: it would arrive late anyway, and the newer frame behind it gets the CPU.
//!
//! Predictions: a start-up calibration measures every stage on a blank frame of the stream's
//! size (`calib_us[k]`); in steady state only the chosen stage is observed, so the policy keeps
//! one drift factor (measured / calibrated, for whatever stage ran) and scales all stages by it.
//! The drift rises fast (half-way per frame) and decays slowly (10 % per frame), so a slowdown
//! (another process on the cores, thermal throttling) is believed at once and a speed-up only
//! after it persists: the policy errs towards lower stages, not late frames. A fixed margin
//! (default 10 %) covers the spread between frames.

/// The anytime stages of the network (0: 1/8, 1: 1/4, 2: 1/2, 3: full resolution).
pub const MAX_STAGES: usize = 4;

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Decision {
    /// Run the forward pass up to and including this stage.
    Run(usize),
    /// Drop the frame: not even stage 0 would meet the budget.
    Drop,
}

#[derive(Clone, Debug)]
pub struct DeadlinePolicy {
    budget_us: Option<u64>,
    max_stage: usize,
    calib_us: [f64; MAX_STAGES],
    drift: f64,
    post_us: f64,
    margin: f64,
}

impl DeadlinePolicy {
    /// `budget_us`: capture-to-publish budget (`None`: no deadline, always `max_stage`).
    /// `calib_us[k]`: measured time of a forward pass ending at stage `k`.
    pub fn new(budget_us: Option<u64>, max_stage: usize, calib_us: [f64; MAX_STAGES]) -> Self {
        Self {
            budget_us,
            max_stage: max_stage.min(MAX_STAGES - 1),
            calib_us,
            drift: 1.0,
            post_us: 0.0,
            margin: 1.1,
        }
    }

    pub fn with_margin(mut self, margin: f64) -> Self {
        self.margin = margin.max(1.0);
        self
    }

    pub fn budget_us(&self) -> Option<u64> {
        self.budget_us
    }

    pub fn max_stage(&self) -> usize {
        self.max_stage
    }

    /// Predicted time (us) of a forward pass ending at `stage`, margin included.
    pub fn predict_forward_us(&self, stage: usize) -> f64 {
        self.calib_us[stage.min(MAX_STAGES - 1)] * self.drift * self.margin
    }

    /// Decision for a frame that is `age_us` old when the forward stage takes it.
    pub fn choose(&self, age_us: u64) -> Decision {
        let Some(budget) = self.budget_us else {
            return Decision::Run(self.max_stage);
        };
        let left = budget as f64 - age_us as f64 - self.post_us * self.margin;
        (0..=self.max_stage)
            .rev()
            .find(|&k| self.predict_forward_us(k) <= left)
            .map_or(Decision::Drop, Decision::Run)
    }

    /// A forward pass ending at `stage` took `us`.
    pub fn observe_forward(&mut self, stage: usize, us: u64) {
        let calib = self.calib_us[stage.min(MAX_STAGES - 1)];
        if calib <= 0.0 {
            return;
        }
        let ratio = us as f64 / calib;
        self.drift = if ratio > self.drift {
            0.5 * self.drift + 0.5 * ratio
        } else {
            0.9 * self.drift + 0.1 * ratio
        };
    }

    /// The stages after the forward pass took `us` for one frame (same fast-up, slow-down rule).
    pub fn observe_post(&mut self, us: u64) {
        let us = us as f64;
        self.post_us = if us > self.post_us {
            0.5 * self.post_us + 0.5 * us
        } else {
            0.9 * self.post_us + 0.1 * us
        };
    }

    pub fn drift(&self) -> f64 {
        self.drift
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const CAL: [f64; 4] = [10_000.0, 20_000.0, 40_000.0, 80_000.0];

    #[test]
    fn no_budget_runs_the_last_stage() {
        let p = DeadlinePolicy::new(None, 3, CAL);
        assert_eq!(p.choose(1_000_000), Decision::Run(3));
        let p = DeadlinePolicy::new(None, 1, CAL);
        assert_eq!(p.choose(0), Decision::Run(1));
    }

    #[test]
    fn picks_the_largest_stage_that_fits() {
        // margin 1.0 for hand values: budget 100 ms.
        let p = DeadlinePolicy::new(Some(100_000), 3, CAL).with_margin(1.0);
        assert_eq!(p.choose(0), Decision::Run(3)); // 0 + 80 <= 100
        assert_eq!(p.choose(20_000), Decision::Run(3)); // 20 + 80 <= 100
        assert_eq!(p.choose(20_001), Decision::Run(2)); // 20.001 + 80 > 100
        assert_eq!(p.choose(60_000), Decision::Run(2)); // 60 + 40
        assert_eq!(p.choose(85_000), Decision::Run(0)); // 85 + 10 fits, 85 + 20 does not
        assert_eq!(p.choose(90_001), Decision::Drop);
    }

    #[test]
    fn margin_and_max_stage_apply() {
        let p = DeadlinePolicy::new(Some(100_000), 2, CAL); // margin 1.1
        assert_eq!(p.choose(0), Decision::Run(2)); // stage 3 is not allowed
        assert_eq!(p.choose(56_000), Decision::Run(2)); // 56 + 44 = 100
        assert_eq!(p.choose(57_000), Decision::Run(1)); // 57 + 44 > 100, 57 + 22 fits
    }

    #[test]
    fn slowdown_is_believed_fast_speedup_slowly() {
        let mut p = DeadlinePolicy::new(Some(100_000), 3, CAL).with_margin(1.0);
        p.observe_forward(3, 160_000); // twice as slow as calibrated
        assert!((p.drift() - 1.5).abs() < 1e-12);
        assert_eq!(p.choose(0), Decision::Run(2)); // 80 * 1.5 = 120 > 100; 40 * 1.5 = 60
        p.observe_forward(2, 40_000); // back to normal: ratio 1
        assert!((p.drift() - 1.45).abs() < 1e-12);
    }

    #[test]
    fn post_time_is_reserved() {
        let mut p = DeadlinePolicy::new(Some(100_000), 3, CAL).with_margin(1.0);
        p.observe_post(30_000); // estimate 15 ms after one observation
        assert_eq!(p.choose(0), Decision::Run(3)); // 0 + 80 + 15 <= 100
        assert_eq!(p.choose(10_000), Decision::Run(2)); // 10 + 80 + 15 > 100
    }
}
