//! The stages between the receive stage and the free list, each a [`Stage`]: one frame slot in,
//! an [`Outcome`] out, its latency recorders handed to the run's statistics at the end. A stage
//! knows only its own work; `Pipeline::start` wires them between the queues, and one generic
//! function runs each in its thread (`spawn_stage`), in the manner of copper-rs's tasks.

use std::sync::atomic::Ordering;
use std::time::Instant;

use super::{FrameSink, PipelineConfig, Shared, SinkFactory, StageStats};
use crate::affinity::pin_current_thread;
use crate::clock::{now_ns, us_between};
use crate::deadline::{Budget, DeadlinePolicy, Decision, MAX_STAGES};
use crate::error::{Result, RuntimeError};
use crate::frame::{FrameFormat, FrameSlot};
use crate::model::{DepthModel, ForwardBuffers, StereoInput};
use crate::post::Refine;
use crate::stats::LatencyRecorder;
use crate::threads::{MAX_THREADS, ThreadTuner, TunerParams};

/// What a stage did with a slot.
pub(super) enum Outcome {
    /// On to the next stage.
    Next(Box<FrameSlot>),
    /// Finished with (published, or dropped and counted): back to the free list.
    Done(Box<FrameSlot>),
}

/// One stage of the pipeline, run in its own thread by `spawn_stage`.
pub(super) trait Stage {
    /// Works on one frame slot.
    fn process(&mut self, slot: Box<FrameSlot>, shared: &Shared) -> Outcome;
    /// Hands the stage's recorders to the run's statistics; the stage's result.
    fn finish(self, stats: &mut StageStats) -> Result<()>;
}

/// The forward pass, up to the anytime stage the deadline policy picks; follows a change of
/// frame size (check, recalibration, a new policy).
pub(super) struct Forward {
    pub model: Box<dyn DepthModel>,
    pub policy: DeadlinePolicy,
    pub budget: Budget,
    pub max_stage: usize,
    pub calib_reps: usize,
    pub current: FrameFormat,
    pub refused: Option<FrameFormat>,
    pub queue: LatencyRecorder,
    pub fwd: LatencyRecorder,
    pub by_stage: Vec<LatencyRecorder>,
    /// The forward pass's thread count, tuned from its timings (`None`: fixed).
    pub tuner: Option<ThreadTuner>,
    pub result: Result<()>,
}

impl Forward {
    /// The stream changed size: check it, recalibrate and start the deadline policy afresh for
    /// it (frames queued meanwhile are superseded and counted, as always). False when the
    /// model refuses the size (the frame is dropped as `wrong_size`, logged once per size).
    fn follow(&mut self, new: FrameFormat, shared: &Shared) -> bool {
        // Calibrate with every thread, as at start-up: the tuner's ratios are against it.
        if let Some(t) = &mut self.tuner {
            t.restart();
            self.model.set_threads(t.threads());
        }
        match reconfigure_forward(self.model.as_mut(), new, self.max_stage, self.calib_reps) {
            Ok(calib) => {
                self.policy = DeadlinePolicy::new(self.budget, self.max_stage, calib);
                if let Ok(mut g) = shared.calib_us.lock() {
                    *g = calib;
                }
                eprintln!(
                    "gousm run: forward reconfigured for {}x{} (was {}x{}): calibrated ms per \
                     stage {:?}",
                    new.width,
                    new.height,
                    self.current.width,
                    self.current.height,
                    calib.map(|v| (v / 100.0).round() / 10.0)
                );
                self.current = new;
                self.refused = None;
                true
            }
            Err(e) => {
                if self.refused != Some(new) {
                    eprintln!("gousm run: dropping frames of {e}");
                    self.refused = Some(new);
                }
                let c = &shared.counters;
                c.wrong_size.fetch_add(1, Ordering::AcqRel);
                c.received.fetch_sub(1, Ordering::AcqRel);
                false
            }
        }
    }
}

impl Stage for Forward {
    fn process(&mut self, mut slot: Box<FrameSlot>, shared: &Shared) -> Outcome {
        if slot.format != self.current && !self.follow(slot.format, shared) {
            return Outcome::Done(slot);
        }
        let c = &shared.counters;
        let start = now_ns();
        slot.meta.t_forward_start = start;
        self.queue.record_ns(slot.meta.t_preprocessed, start);
        let post = shared.post_us.swap(0, Ordering::AcqRel);
        if post > 0 {
            self.policy.observe_post(post);
        }
        self.policy
            .observe_frame(slot.meta.frame_id, slot.meta.capture_ns);
        let stage = match self.policy.choose(us_between(slot.meta.capture_ns, start)) {
            Decision::Run(k) => k,
            Decision::Drop => {
                c.dropped_deadline.fetch_add(1, Ordering::AcqRel);
                return Outcome::Done(slot);
            }
        };
        let s = &mut *slot;
        let run = s
            .forward_io(stage)
            .and_then(|(input, out)| self.model.forward(input, stage, out));
        match run {
            Ok((sw, sh)) => {
                s.meta.stage = stage as u8;
                s.meta.stage_width = sw as u32;
                s.meta.stage_height = sh as u32;
                s.meta.t_forward_done = now_ns();
                let us = us_between(start, s.meta.t_forward_done);
                self.policy.observe_forward(stage, us);
                if let Some(t) = &mut self.tuner
                    && let Some(n) = t.observe(us as f64 / self.policy.calibrated_us(stage))
                {
                    self.model.set_threads(n);
                }
                self.fwd.record_us(us);
                self.by_stage[stage].record_us(us);
                Outcome::Next(slot)
            }
            Err(e) => {
                c.dropped_error.fetch_add(1, Ordering::AcqRel);
                shared.fail(e);
                self.result = Err(RuntimeError::Thread("forward".into()));
                Outcome::Done(slot)
            }
        }
    }
    fn finish(self, stats: &mut StageStats) -> Result<()> {
        stats.queue = self.queue;
        stats.forward = self.fwd;
        stats.forward_by_stage = self.by_stage;
        if let Some(t) = &self.tuner {
            stats.forward_threads = (1..=MAX_THREADS).map(|n| t.passes_with(n)).collect();
            stats.thread_changes = t.changes();
        }
        self.result
    }
}

/// Upsampling, occlusion mask, GOAPP and the published forms (f16, depth, 8-bit confidence
/// lowered on the masked pixels).
pub(super) struct Post {
    pub refine: Box<dyn Refine>,
    /// Factor on the confidence of masked pixels (`ConfidenceParams::occluded_factor`).
    pub occluded_factor: f32,
    pub post: LatencyRecorder,
    pub occ: LatencyRecorder,
    pub goapp: LatencyRecorder,
}

impl Stage for Post {
    fn process(&mut self, mut slot: Box<FrameSlot>, shared: &Shared) -> Outcome {
        let s = &mut *slot;
        let start = now_ns();
        s.upsample();
        let t0 = now_ns();
        // The mask's time as the refine measured it (the first band's, with two bands); GOAPP
        // is the rest of the call.
        let t1 = t0 + self.refine.refine(&mut s.disparity, &mut s.mask);
        let t2 = now_ns().max(t1);
        if let Err(e) = s.finish_confidence(self.occluded_factor) {
            shared.counters.dropped_error.fetch_add(1, Ordering::AcqRel);
            shared.fail(e);
            return Outcome::Done(slot);
        }
        s.meta.t_post_done = now_ns();
        self.occ.record_ns(t0, t1);
        self.goapp.record_ns(t1, t2);
        self.post.record_ns(start, s.meta.t_post_done);
        Outcome::Next(slot)
    }
    fn finish(self, stats: &mut StageStats) -> Result<()> {
        stats.post = self.post;
        stats.occlusion = self.occ;
        stats.goapp = self.goapp;
        Ok(())
    }
}

/// Hands the outputs to the sink (created in this stage's thread); the last stage.
pub(super) struct Publish {
    sink: Option<Box<dyn FrameSink>>,
    publ: LatencyRecorder,
    e2e: LatencyRecorder,
}

impl Publish {
    /// Creates the sink; a sink that fails to open stops the pipeline, and the frames still
    /// in flight are counted as errors.
    pub fn new(sink: SinkFactory, shared: &Shared, ring: usize) -> Self {
        let sink = sink().map_err(|e| shared.fail(e)).ok();
        Self {
            sink,
            publ: LatencyRecorder::new(ring),
            e2e: LatencyRecorder::new(ring),
        }
    }
}

impl Stage for Publish {
    fn process(&mut self, mut slot: Box<FrameSlot>, shared: &Shared) -> Outcome {
        let c = &shared.counters;
        let Some(sink) = self.sink.as_mut() else {
            c.dropped_error.fetch_add(1, Ordering::AcqRel);
            return Outcome::Done(slot);
        };
        slot.meta.t_published = now_ns();
        match sink.publish(&slot) {
            Ok(()) => {
                let done = now_ns();
                let m = slot.meta;
                self.publ.record_ns(m.t_published, done);
                self.e2e.record_ns(m.capture_ns, m.t_published);
                shared
                    .post_us
                    .store(us_between(m.t_forward_done, done).max(1), Ordering::Release);
                c.per_stage[m.stage as usize % MAX_STAGES].fetch_add(1, Ordering::AcqRel);
                c.published.fetch_add(1, Ordering::AcqRel);
            }
            Err(e) => {
                c.dropped_error.fetch_add(1, Ordering::AcqRel);
                eprintln!(
                    "gousm run: publish failed for frame {}: {e}",
                    slot.meta.frame_id
                );
            }
        }
        Outcome::Done(slot)
    }
    fn finish(self, stats: &mut StageStats) -> Result<()> {
        stats.publish = self.publ;
        stats.end_to_end = self.e2e;
        Ok(())
    }
}

/// Measures forward passes ending at each stage on a blank frame (one warm-up pass first),
/// median of `reps`. Errors (e.g. a size the model cannot take) are returned as they are.
pub fn calibrate(
    model: &mut dyn DepthModel,
    format: FrameFormat,
    max_stage: usize,
    reps: usize,
) -> Result<[f64; MAX_STAGES]> {
    let n = format.pixels();
    let img = vec![128u8; 3 * n];
    let mut out = ForwardBuffers::new(format.width, format.height);
    let mut calib = [0.0f64; MAX_STAGES];
    let stages = max_stage
        .min(model.num_stages().saturating_sub(1))
        .min(MAX_STAGES - 1);
    model
        .forward(blank(&img, format)?, stages, out.out())
        .map_err(|e| match e {
            RuntimeError::Model(m) => RuntimeError::FrameSize {
                width: format.width,
                height: format.height,
                reason: format!("the model cannot take it: {m}"),
            },
            e => e,
        })?;
    for (k, c) in calib.iter_mut().enumerate().take(stages + 1) {
        *c = median_pass_us(model, &img, format, k, reps, &mut out)?;
    }
    Ok(calib)
}

/// The blank frame `img` (both views) of `format` as a forward pass's input.
fn blank(img: &[u8], format: FrameFormat) -> Result<StereoInput<'_>> {
    StereoInput::new(img, img, format.width, format.height)
}

/// The median time (us) of `reps` passes ending at `stage` on the blank frame `img`.
fn median_pass_us(
    model: &mut dyn DepthModel,
    img: &[u8],
    format: FrameFormat,
    stage: usize,
    reps: usize,
    out: &mut ForwardBuffers,
) -> Result<f64> {
    let mut t: Vec<f64> = (0..reps.max(1))
        .map(|_| {
            let s = Instant::now();
            model
                .forward(blank(img, format)?, stage, out.out())
                .map(|_| s.elapsed().as_secs_f64() * 1e6)
        })
        .collect::<Result<_>>()?;
    t.sort_by(f64::total_cmp);
    Ok(t[t.len() / 2])
}

/// The thread count to start with, for a model whose count can change: one less than now
/// where a pass ending at `stage` is faster with it than `calib_us` (its time with every
/// thread) by more than 3 %, which means a load on the cores already (see
/// [`crate::threads`]); else the count it has. Returns (the count it had, the count to start
/// with), `None` for a fixed count or a single thread. Leaves the model at the second.
pub(super) fn start_threads(
    model: &mut dyn DepthModel,
    format: FrameFormat,
    stage: usize,
    reps: usize,
    calib_us: f64,
) -> Result<Option<(usize, usize)>> {
    let Some(max) = model.threads().filter(|&n| n > 1) else {
        return Ok(None);
    };
    model.set_threads(max - 1);
    let img = vec![128u8; 3 * format.pixels()];
    let mut out = ForwardBuffers::new(format.width, format.height);
    let fewer = median_pass_us(model, &img, format, stage, reps, &mut out)?;
    let n = if fewer < 0.97 * calib_us {
        max - 1
    } else {
        max
    };
    model.set_threads(n);
    Ok(Some((max, n)))
}

/// Checks that the model takes frames of `format` and calibrates the deadline policy for it;
/// the error names the size and why not.
pub(super) fn reconfigure_forward(
    model: &mut dyn DepthModel,
    format: FrameFormat,
    max_stage: usize,
    reps: usize,
) -> Result<[f64; MAX_STAGES]> {
    model.check_size(format.width, format.height)?;
    calibrate(model, format, max_stage, reps)
}

/// What [`check_and_calibrate`] found: the highest stage to run, the forward time per stage,
/// and for a model whose thread count can change, (every thread, the count to start with).
pub(super) struct Calibration {
    pub(super) max_stage: usize,
    pub(super) calib_us: [f64; MAX_STAGES],
    pub(super) start_threads: Option<(usize, usize)>,
}

/// Checks the configuration and the frame size against the model, and calibrates the forward
/// pass per anytime stage; returns the highest stage to run and the calibration.
pub(super) fn check_and_calibrate(
    cfg: &PipelineConfig,
    model: &mut dyn DepthModel,
) -> Result<Calibration> {
    let f = cfg.format;
    model.check_size(f.width, f.height)?;
    if cfg.slots < 4 {
        return Err(RuntimeError::Invalid(format!(
            "slots = {} (the pipeline needs at least 4)",
            cfg.slots
        )));
    }
    let max_stage = cfg
        .max_stage
        .min(model.num_stages().saturating_sub(1))
        .min(MAX_STAGES - 1);
    // Pin this thread like the forward thread while calibrating, so that candle's pool
    // (created on first use) inherits the forward layout.
    let calib_us = std::thread::scope(|s| {
        s.spawn(|| {
            if let Some(c) = cfg.layout.forward_cpus() {
                pin_current_thread(c);
            }
            let calib = calibrate(model, f, max_stage, cfg.calib_reps)?;
            let threads = if cfg.adapt_threads {
                start_threads(model, f, max_stage, cfg.calib_reps, calib[max_stage])?
            } else {
                None
            };
            Ok::<_, RuntimeError>((calib, threads))
        })
        .join()
        .map_err(|_| RuntimeError::Thread("calibration".into()))?
    })?;
    let (calib_us, start_threads) = calib_us;
    Ok(Calibration {
        max_stage,
        calib_us,
        start_threads,
    })
}

/// The forward and post stages with their recorders.
pub(super) fn stages(
    cfg: &PipelineConfig,
    model: Box<dyn DepthModel>,
    refine: Box<dyn Refine>,
    max_stage: usize,
    calib_us: [f64; MAX_STAGES],
    start_threads: Option<(usize, usize)>,
) -> (Forward, Post) {
    let rec = || LatencyRecorder::new(cfg.stats_ring);
    // The tuner starts where the start-up timing left the model: `(every thread, start)`.
    let tuner =
        start_threads.map(|(max, n)| ThreadTuner::new(max, TunerParams::default()).starting_at(n));
    let forward = Forward {
        model,
        policy: DeadlinePolicy::new(cfg.budget, max_stage, calib_us),
        budget: cfg.budget,
        max_stage,
        calib_reps: cfg.calib_reps,
        current: cfg.format,
        refused: None,
        queue: rec(),
        fwd: rec(),
        by_stage: (0..MAX_STAGES).map(|_| rec()).collect(),
        tuner,
        result: Ok(()),
    };
    let post = Post {
        refine,
        occluded_factor: cfg.occluded_factor,
        post: rec(),
        occ: rec(),
        goapp: rec(),
    };
    (forward, post)
}
