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
//!
//! # The default budget: the camera's period
//! A runtime that takes longer per frame than the camera's period falls behind: frames are
//! superseded and the latency grows by a period at each step. So unless a fixed budget is given,
//! the budget is the camera period ([`Budget::CameraPeriod`]), measured from the frames'
//! capture stamps per frame id (`Δt / Δid`, so frames the runtime skipped do not lengthen it),
//! the median over the last frames (a stalled sender does not lengthen it either). This deadline is soft: when not even stage 0 fits, the frame still
//! runs stage 0 (the freshest frame at the cheapest stage) instead of being dropped, so a slow
//! CPU degrades the resolution, never the frame rate to zero. A fixed budget
//! ([`Budget::Fixed`], `--budget-ms`) is hard: a frame that cannot make it is dropped.

use crate::stats::MedianWindow;

/// The anytime stages of the network (0: 1/8, 1: 1/4, 2: 1/2, 3: full resolution).
pub const MAX_STAGES: usize = 4;

/// The capture-to-publish budget a frame is held to.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Budget {
    /// No deadline: every frame runs the last allowed stage.
    None,
    /// A hard budget (us): frames that cannot make it even at stage 0 are dropped.
    Fixed(u64),
    /// The camera's measured period, as a soft budget (see the module doc).
    CameraPeriod,
}

impl std::str::FromStr for Budget {
    type Err = String;

    /// `camera` (the camera period), `none`, or a budget in milliseconds.
    fn from_str(s: &str) -> Result<Self, String> {
        match s.trim() {
            "camera" => Ok(Budget::CameraPeriod),
            "none" => Ok(Budget::None),
            ms => match ms.parse::<f64>() {
                Ok(v) if v.is_finite() && v > 0.0 => Ok(Budget::Fixed((v * 1000.0).round() as u64)),
                _ => Err(format!(
                    "{s:?}: expected `camera`, `none` or milliseconds > 0"
                )),
            },
        }
    }
}

impl std::fmt::Display for Budget {
    /// The form `Budget::from_str` ([`std::str::FromStr`]) reads.
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Budget::None => write!(f, "none"),
            Budget::CameraPeriod => write!(f, "camera"),
            Budget::Fixed(us) => write!(f, "{}", *us as f64 / 1000.0),
        }
    }
}

/// The camera period from capture stamps and frame ids: the median of the last
/// [`PeriodEstimate::WINDOW`] per-id intervals, so that one stall of the camera's sender (a
/// long interval) or a burst (a short one) does not move it; a lasting change of rate does
/// within half a window.
#[derive(Clone, Copy, Debug, Default)]
struct PeriodEstimate {
    last: Option<(u64, u64)>,
    intervals_us: MedianWindow<PERIOD_WINDOW>,
}

/// Intervals in the camera-period median.
const PERIOD_WINDOW: usize = 15;

impl PeriodEstimate {
    const WINDOW: usize = PERIOD_WINDOW;
    /// Longest plausible period (us); a longer gap is an outage, not the camera's rate.
    const MAX_US: f64 = 2e6;

    fn observe(&mut self, frame_id: u64, capture_ns: u64) {
        if let Some((id, t)) = self.last
            && frame_id > id
            && capture_ns > t
        {
            let p = (capture_ns - t) as f64 / 1e3 / (frame_id - id) as f64;
            if p <= Self::MAX_US {
                self.intervals_us.push(p, Self::WINDOW);
            }
        }
        // A restarted camera (ids going back) starts a new pair of stamps.
        self.last = Some((frame_id, capture_ns));
    }

    /// The median interval (`None` before the first).
    fn period_us(&self) -> Option<f64> {
        self.intervals_us.median()
    }
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Decision {
    /// Run the forward pass up to and including this stage.
    Run(usize),
    /// Drop the frame: not even stage 0 would meet the budget.
    Drop,
}

/// The shortest calibrated forward pass (us) whose observed time updates the drift.
pub const MIN_OBSERVED_US: f64 = 1000.0;

#[derive(Clone, Debug)]
pub struct DeadlinePolicy {
    budget: Budget,
    period: PeriodEstimate,
    max_stage: usize,
    calib_us: [f64; MAX_STAGES],
    drift: f64,
    post_us: f64,
    margin: f64,
}

impl DeadlinePolicy {
    /// `budget`: the capture-to-publish budget. `calib_us[k]`: measured time of a forward pass
    /// ending at stage `k`.
    pub fn new(budget: Budget, max_stage: usize, calib_us: [f64; MAX_STAGES]) -> Self {
        Self {
            budget,
            period: PeriodEstimate::default(),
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

    /// The budget now (us): the fixed one, or the camera period measured so far (`None` before
    /// two frames, or without a deadline).
    pub fn budget_us(&self) -> Option<u64> {
        match self.budget {
            Budget::None => None,
            Budget::Fixed(us) => Some(us),
            Budget::CameraPeriod => self.period.period_us().map(|p| p as u64),
        }
    }

    /// A frame reached the forward stage (its camera frame id and capture stamp): feeds the
    /// camera-period estimate.
    pub fn observe_frame(&mut self, frame_id: u64, capture_ns: u64) {
        self.period.observe(frame_id, capture_ns);
    }

    pub fn max_stage(&self) -> usize {
        self.max_stage
    }

    /// The start-up calibration of a forward pass ending at `stage` (us).
    pub fn calibrated_us(&self, stage: usize) -> f64 {
        self.calib_us[stage.min(MAX_STAGES - 1)]
    }

    /// Predicted time (us) of a forward pass ending at `stage`, margin included.
    pub fn predict_forward_us(&self, stage: usize) -> f64 {
        self.calib_us[stage.min(MAX_STAGES - 1)] * self.drift * self.margin
    }

    /// Decision for a frame that is `age_us` old when the forward stage takes it.
    pub fn choose(&self, age_us: u64) -> Decision {
        let Some(budget) = self.budget_us() else {
            return Decision::Run(self.max_stage);
        };
        let left = budget as f64 - age_us as f64 - self.post_us * self.margin;
        let fits = (0..=self.max_stage)
            .rev()
            .find(|&k| self.predict_forward_us(k) <= left);
        match (fits, self.budget) {
            (Some(k), _) => Decision::Run(k),
            // Soft: serve the freshest frame at the cheapest stage rather than none.
            (None, Budget::CameraPeriod) => Decision::Run(0),
            (None, _) => Decision::Drop,
        }
    }

    /// A forward pass ending at `stage` took `us`. Stages calibrated below
    /// [`MIN_OBSERVED_US`] do not move the drift: their ratio is timer and scheduling noise
    /// (a 5 us stage seen at 1 us is no sign that a 50 ms stage got 5x faster, yet one drift
    /// factor scales every stage).
    pub fn observe_forward(&mut self, stage: usize, us: u64) {
        let calib = self.calib_us[stage.min(MAX_STAGES - 1)];
        if calib < MIN_OBSERVED_US {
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
        let p = DeadlinePolicy::new(Budget::None, 3, CAL);
        assert_eq!(p.choose(1_000_000), Decision::Run(3));
        let p = DeadlinePolicy::new(Budget::None, 1, CAL);
        assert_eq!(p.choose(0), Decision::Run(1));
    }

    #[test]
    fn picks_the_largest_stage_that_fits() {
        // margin 1.0 for hand values: budget 100 ms.
        let p = DeadlinePolicy::new(Budget::Fixed(100_000), 3, CAL).with_margin(1.0);
        assert_eq!(p.choose(0), Decision::Run(3)); // 0 + 80 <= 100
        assert_eq!(p.choose(20_000), Decision::Run(3)); // 20 + 80 <= 100
        assert_eq!(p.choose(20_001), Decision::Run(2)); // 20.001 + 80 > 100
        assert_eq!(p.choose(60_000), Decision::Run(2)); // 60 + 40
        assert_eq!(p.choose(85_000), Decision::Run(0)); // 85 + 10 fits, 85 + 20 does not
        assert_eq!(p.choose(90_001), Decision::Drop);
    }

    #[test]
    fn margin_and_max_stage_apply() {
        let p = DeadlinePolicy::new(Budget::Fixed(100_000), 2, CAL); // margin 1.1
        assert_eq!(p.choose(0), Decision::Run(2)); // stage 3 is not allowed
        assert_eq!(p.choose(56_000), Decision::Run(2)); // 56 + 44 = 100
        assert_eq!(p.choose(57_000), Decision::Run(1)); // 57 + 44 > 100, 57 + 22 fits
    }

    #[test]
    fn slowdown_is_believed_fast_speedup_slowly() {
        let mut p = DeadlinePolicy::new(Budget::Fixed(100_000), 3, CAL).with_margin(1.0);
        p.observe_forward(3, 160_000); // twice as slow as calibrated
        assert!((p.drift() - 1.5).abs() < 1e-12);
        assert_eq!(p.choose(0), Decision::Run(2)); // 80 * 1.5 = 120 > 100; 40 * 1.5 = 60
        p.observe_forward(2, 40_000); // back to normal: ratio 1
        assert!((p.drift() - 1.45).abs() < 1e-12);
    }

    #[test]
    fn near_free_stages_do_not_move_the_drift() {
        // Stages 0-2 calibrated at a few us (noise), stage 3 at 50 ms: stage 2 seen 5x
        // faster, many times, must not make stage 3 look like it fits a 20 ms budget.
        let mut p = DeadlinePolicy::new(Budget::Fixed(20_000), 3, [3.0, 4.0, 5.0, 50_000.0]);
        for _ in 0..100 {
            p.observe_forward(2, 1);
        }
        assert_eq!(p.drift(), 1.0);
        assert_eq!(p.choose(0), Decision::Run(2));
        // A stage that costs something still does.
        p.observe_forward(3, 100_000);
        assert!(p.drift() > 1.0);
    }

    #[test]
    fn camera_period_budget_is_measured_per_frame_id_and_soft() {
        let mut p = DeadlinePolicy::new(Budget::CameraPeriod, 3, CAL).with_margin(1.0);
        // No period yet: no deadline.
        assert_eq!(p.budget_us(), None);
        assert_eq!(p.choose(1_000_000), Decision::Run(3));
        // A 10 Hz camera; the runtime sees frames 0, 1, then 3 and 6 (it skipped some): the
        // period stays 100 ms.
        for (id, t_ms) in [(0u64, 0u64), (1, 100), (3, 300), (6, 600)] {
            p.observe_frame(id, t_ms * 1_000_000);
        }
        assert_eq!(p.budget_us(), Some(100_000));
        assert_eq!(p.choose(20_000), Decision::Run(3)); // 20 + 80 <= 100
        assert_eq!(p.choose(60_000), Decision::Run(2)); // 60 + 40 <= 100
        // Nothing fits: stage 0 anyway (a fixed budget would drop).
        assert_eq!(p.choose(95_000), Decision::Run(0));
        // One stalled interval (the sender paused 900 ms) does not move the median.
        p.observe_frame(7, 1_500_000_000);
        assert_eq!(p.budget_us(), Some(100_000));
        // A restart (ids back to 0) and an outage (a 5 s gap) do not count as periods.
        p.observe_frame(0, 1_600_000_000);
        p.observe_frame(1, 6_600_000_000);
        assert_eq!(p.budget_us(), Some(100_000));
        // A lasting change to 20 Hz is followed within half the window.
        for i in 2..12u64 {
            p.observe_frame(i, 6_600_000_000 + (i - 1) * 50_000_000);
        }
        assert_eq!(p.budget_us(), Some(50_000));
    }

    #[test]
    fn post_time_is_reserved() {
        let mut p = DeadlinePolicy::new(Budget::Fixed(100_000), 3, CAL).with_margin(1.0);
        p.observe_post(30_000); // estimate 15 ms after one observation
        assert_eq!(p.choose(0), Decision::Run(3)); // 0 + 80 + 15 <= 100
        assert_eq!(p.choose(10_000), Decision::Run(2)); // 10 + 80 + 15 > 100
    }
}
