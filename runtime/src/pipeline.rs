//! The on-vehicle pipeline: receive -> preprocess -> forward -> post (occlusion + GOAPP) -> publish.
//!
//! One thread per stage, joined by bounded lock-free queues (`crossbeam::queue::ArrayQueue`).
//! Every frame buffer lives in a [`FrameSlot`], allocated once in [`Pipeline::start`]; a slot has
//! exactly one owner at a time and moves stage to stage, then back to the free list. Waiting
//! stages park (`crossbeam::sync::Parker`) and are unparked by their producer, so an idle stage
//! costs no CPU, which matters on 2 cores where the forward pass wants both.
//!
//! Newest frame wins: the queue in front of the forward stage holds one frame; a newer frame
//! replaces a waiting one (`force_push`), which goes back to the free list and is counted as
//! superseded. The receive stage drains what the source has buffered and keeps only the newest.
//! The forward stage asks the [`DeadlinePolicy`] which anytime stage fits the frame's remaining
//! budget, or drops the frame (counted). Every frame the receive stage takes is, at the end,
//! either published or counted in exactly one drop counter ([`Counters::accounted`]).
//!
//! Resolution changes: a source writes a frame of a new size into the slot after resizing it
//! ([`FrameSlot::reformat`], which allocates the slot's buffers anew: the only allocation after
//! start). The receive stage counts and logs the change; the forward stage checks the new size
//! against the model, recalibrates and restarts the deadline policy for it (frames arriving
//! meanwhile are superseded and counted); post-processing and the sink follow the slot's size.
//! Frames already in flight at the old size finish at the old size. A size the model refuses is
//! dropped and counted as `wrong_size`, logged once per size.
//!
//! Allocation: the receive, preprocess, post and publish stages and the queues allocate nothing
//! per frame (a test counts allocations with a counting global allocator). The forward stage
//! allocates what the model allocates: candle creates tensors per call. That is measured and
//! reported (`alloc` test with the real model, bench), not hidden.

use std::sync::Arc;
use std::sync::Mutex;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use crossbeam::queue::ArrayQueue;
use crossbeam::sync::{Parker, Unparker};
use gousm_ipc::{RejectCause, RejectCounts};
use serde::{Deserialize, Serialize};

use crate::affinity::{CoreLayout, pin_current_thread};
use crate::clock::{now_ns, us_between};
use crate::deadline::{DeadlinePolicy, Decision, MAX_STAGES};
use crate::error::{Result, RuntimeError};
use crate::frame::{FrameFormat, FrameSlot};
use crate::model::DepthModel;
use crate::post::Refine;
use crate::stats::{LatencyRecorder, Summary};

/// What a source delivered into a slot.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Receive {
    /// A frame is in the slot; `superseded` older frames were skipped to get to it.
    Frame { superseded: u64 },
    /// A frame of another size arrived (and was dropped by the source).
    WrongSize { width: usize, height: usize },
    /// Nothing within the timeout.
    Timeout,
}

/// Where frames come from (an iceoryx2 subscriber, or in-process for tests and benches).
/// Created inside the receive thread (IPC ports are not `Send`).
pub trait FrameSource {
    /// Names the source in messages.
    fn name(&self) -> String;
    /// Waits up to `timeout` for the newest frame and writes it into the slot: `left_rgb`,
    /// `right_rgb`, and in `meta` `frame_id`, `capture_ns`, `focal_px`, `baseline_m`,
    /// `t_receive_start` (when it saw the frame). A frame of another size than the slot's is
    /// written after [`FrameSlot::reformat`]. No allocation otherwise.
    fn receive(&mut self, slot: &mut FrameSlot, timeout: Duration) -> Result<Receive>;
    /// Malformed frames the source rejected so far, by cause (cumulative). Sources that cannot
    /// receive malformed frames keep the default, none.
    fn rejected(&self) -> RejectCounts {
        RejectCounts::default()
    }
}

/// Where results go. Created inside the publish thread.
pub trait FrameSink {
    /// Publishes the slot's outputs (`disparity_f16`, `mask`, `depth`, `meta`). No allocation.
    fn publish(&mut self, slot: &FrameSlot) -> Result<()>;
}

pub type SourceFactory = Box<dyn FnOnce() -> Result<Box<dyn FrameSource>> + Send>;
pub type SinkFactory = Box<dyn FnOnce() -> Result<Box<dyn FrameSink>> + Send>;

#[derive(Clone, Debug)]
pub struct PipelineConfig {
    pub format: FrameFormat,
    /// Frame slots in circulation (one per stage plus the queues; 6 never starves the receive).
    pub slots: usize,
    /// Capture-to-publish budget; `None`: always run `max_stage`.
    pub budget: Option<Duration>,
    /// Highest anytime stage to run (3 = full resolution).
    pub max_stage: usize,
    /// Watchdog: no frame for this long stops the pipeline with [`RuntimeError::NoCamera`]
    /// (`None`: wait forever).
    pub camera_timeout: Option<Duration>,
    /// How long a waiting stage parks before it re-checks for shutdown.
    pub poll: Duration,
    pub layout: CoreLayout,
    /// Samples kept per latency recorder for percentiles.
    pub stats_ring: usize,
    /// Forward passes per stage at start-up to calibrate the deadline policy (after one warm-up).
    pub calib_reps: usize,
}

impl PipelineConfig {
    pub fn new(format: FrameFormat) -> Self {
        Self {
            format,
            slots: 6,
            budget: None,
            max_stage: MAX_STAGES - 1,
            camera_timeout: Some(Duration::from_secs(10)),
            poll: Duration::from_millis(20),
            layout: CoreLayout::Shared,
            stats_ring: crate::stats::DEFAULT_RING,
            calib_reps: 2,
        }
    }
}

/// Frame counters shared by the stages (atomics; read any time).
#[derive(Debug, Default)]
pub struct Counters {
    /// Frames the receive stage put into a slot.
    pub received: AtomicU64,
    /// Frames the source skipped because a newer one was already there (before a slot).
    pub skipped_at_source: AtomicU64,
    /// Frame ids never seen (gaps in the camera's numbering, e.g. overflow in the IPC buffer).
    pub lost_upstream: AtomicU64,
    /// Frames of a size the model cannot take (or the source cannot follow), dropped.
    pub wrong_size: AtomicU64,
    /// Malformed frames the source rejected, by [`RejectCause`] (index `cause as usize`).
    pub rejected: [AtomicU64; RejectCause::ALL.len()],
    /// Received frames replaced in the forward queue by a newer one (newest wins).
    pub dropped_superseded: AtomicU64,
    /// Received frames for which not even stage 0 met the budget.
    pub dropped_deadline: AtomicU64,
    /// Received frames lost to a stage error (forward or publish failed).
    pub dropped_error: AtomicU64,
    pub published: AtomicU64,
    /// Times the receive stage found no free slot and waited.
    pub slot_waits: AtomicU64,
    /// Times the camera restarted (its frame ids went back).
    pub camera_restarts: AtomicU64,
    /// Times the stream's frame size changed (the pipeline reconfigured for the new size).
    pub resolution_changes: AtomicU64,
    /// Frames published per anytime stage.
    pub per_stage: [AtomicU64; MAX_STAGES],
    /// Id of the first frame received (frames the camera sent before it are not counted).
    pub first_frame_id: AtomicU64,
}

impl Counters {
    pub fn snapshot(&self) -> CounterSnapshot {
        let l = |a: &AtomicU64| a.load(Ordering::Acquire);
        CounterSnapshot {
            received: l(&self.received),
            skipped_at_source: l(&self.skipped_at_source),
            lost_upstream: l(&self.lost_upstream),
            wrong_size: l(&self.wrong_size),
            rejected: Rejected::from_counts(&RejectCounts(self.rejected.each_ref().map(l))),
            dropped_superseded: l(&self.dropped_superseded),
            dropped_deadline: l(&self.dropped_deadline),
            dropped_error: l(&self.dropped_error),
            published: l(&self.published),
            slot_waits: l(&self.slot_waits),
            camera_restarts: l(&self.camera_restarts),
            resolution_changes: l(&self.resolution_changes),
            first_frame_id: l(&self.first_frame_id),
            per_stage: [
                l(&self.per_stage[0]),
                l(&self.per_stage[1]),
                l(&self.per_stage[2]),
                l(&self.per_stage[3]),
            ],
        }
    }
}

#[derive(Clone, Copy, Debug, Default, Serialize, Deserialize, PartialEq, Eq)]
pub struct CounterSnapshot {
    pub received: u64,
    pub skipped_at_source: u64,
    pub lost_upstream: u64,
    pub wrong_size: u64,
    pub rejected: Rejected,
    pub dropped_superseded: u64,
    pub dropped_deadline: u64,
    pub dropped_error: u64,
    pub published: u64,
    pub slot_waits: u64,
    pub camera_restarts: u64,
    pub resolution_changes: u64,
    pub first_frame_id: u64,
    pub per_stage: [u64; MAX_STAGES],
}

impl CounterSnapshot {
    /// Received frames published or dropped (equals `received` once the pipeline has drained).
    pub fn accounted(&self) -> u64 {
        self.published + self.dropped_superseded + self.dropped_deadline + self.dropped_error
    }
    /// All drops of frames the camera sent: at the source, rejected, in the pipeline, and never
    /// seen.
    pub fn dropped_total(&self) -> u64 {
        self.skipped_at_source
            + self.lost_upstream
            + self.wrong_size
            + self.rejected.total()
            + self.dropped_superseded
            + self.dropped_deadline
            + self.dropped_error
    }
}

/// Malformed frames rejected at the IPC boundary, by cause (the names of
/// [`RejectCause::name`]); their frame ids are not counted as lost upstream.
#[derive(Clone, Copy, Debug, Default, Serialize, Deserialize, PartialEq, Eq)]
pub struct Rejected {
    pub magic: u64,
    pub version: u64,
    pub size: u64,
    pub stride: u64,
    pub pixel_format: u64,
    pub truncated: u64,
    pub intrinsics: u64,
}

impl Rejected {
    pub fn from_counts(c: &RejectCounts) -> Self {
        Self {
            magic: c.get(RejectCause::Magic),
            version: c.get(RejectCause::Version),
            size: c.get(RejectCause::Size),
            stride: c.get(RejectCause::Stride),
            pixel_format: c.get(RejectCause::PixelFormat),
            truncated: c.get(RejectCause::Truncated),
            intrinsics: c.get(RejectCause::Intrinsics),
        }
    }

    pub fn counts(&self) -> RejectCounts {
        RejectCounts([
            self.magic,
            self.version,
            self.size,
            self.stride,
            self.pixel_format,
            self.truncated,
            self.intrinsics,
        ])
    }

    pub fn total(&self) -> u64 {
        self.counts().total()
    }
}

/// One bounded queue between two stages, with the consumer's unparker.
struct Link {
    queue: ArrayQueue<Box<FrameSlot>>,
    closed: AtomicBool,
    wake: Unparker,
}

impl Link {
    fn new(capacity: usize) -> (Arc<Link>, Parker) {
        let parker = Parker::new();
        let link = Arc::new(Link {
            queue: ArrayQueue::new(capacity.max(1)),
            closed: AtomicBool::new(false),
            wake: parker.unparker().clone(),
        });
        (link, parker)
    }

    /// FIFO push; the queue holds every slot, so it cannot be full. Should it be, the slot goes
    /// back to the free list (never lost) and the frame counts as a stage error.
    fn push(&self, slot: Box<FrameSlot>, free: &ArrayQueue<Box<FrameSlot>>, c: &Counters) {
        if let Err(slot) = self.queue.push(slot) {
            c.dropped_error.fetch_add(1, Ordering::AcqRel);
            let _ = free.push(slot);
        }
        self.wake.unpark();
    }

    /// Newest-wins push: a waiting frame is replaced and recycled.
    fn replace(&self, slot: Box<FrameSlot>, free: &ArrayQueue<Box<FrameSlot>>, c: &Counters) {
        if let Some(old) = self.queue.force_push(slot) {
            c.dropped_superseded.fetch_add(1, Ordering::AcqRel);
            let _ = free.push(old);
        }
        self.wake.unpark();
    }

    fn close(&self) {
        self.closed.store(true, Ordering::Release);
        self.wake.unpark();
    }

    /// Next slot, parking while empty; `None` once the producer closed and the queue is empty.
    fn next(&self, parker: &Parker, poll: Duration) -> Option<Box<FrameSlot>> {
        loop {
            if let Some(s) = self.queue.pop() {
                return Some(s);
            }
            if self.closed.load(Ordering::Acquire) {
                return self.queue.pop();
            }
            parker.park_timeout(poll);
        }
    }
}

/// Latency recorders of all stages, returned when the pipeline stops.
#[derive(Clone, Debug)]
pub struct StageStats {
    /// Capture stamp to the frame being in a slot (IPC transport + copy out).
    pub capture_to_receive: LatencyRecorder,
    /// Copy out of the source into the slot.
    pub receive: LatencyRecorder,
    pub preprocess: LatencyRecorder,
    /// Waiting in front of the forward stage.
    pub queue: LatencyRecorder,
    /// Forward pass, all stages together.
    pub forward: LatencyRecorder,
    /// Forward pass per last stage.
    pub forward_by_stage: Vec<LatencyRecorder>,
    /// Upsampling + occlusion mask + GOAPP + depth/f16 outputs (service time, without the wait
    /// in front of the stage).
    pub post: LatencyRecorder,
    /// The occlusion mask alone, and GOAPP alone (fixed-latency figure).
    pub occlusion: LatencyRecorder,
    pub goapp: LatencyRecorder,
    pub publish: LatencyRecorder,
    /// Capture to published (what the pipeline adds end to end; the sink adds the last hop).
    pub end_to_end: LatencyRecorder,
}

impl StageStats {
    fn new(ring: usize) -> Self {
        let r = || LatencyRecorder::new(ring);
        Self {
            capture_to_receive: r(),
            receive: r(),
            preprocess: r(),
            queue: r(),
            forward: r(),
            forward_by_stage: (0..MAX_STAGES).map(|_| r()).collect(),
            post: r(),
            occlusion: r(),
            goapp: r(),
            publish: r(),
            end_to_end: r(),
        }
    }

    /// (name, summary) rows in pipeline order.
    pub fn rows(&self) -> Vec<(String, Summary)> {
        let mut v = vec![
            (
                "capture->receive".to_string(),
                self.capture_to_receive.summary(),
            ),
            ("receive (copy)".into(), self.receive.summary()),
            ("preprocess".into(), self.preprocess.summary()),
            ("queue".into(), self.queue.summary()),
            ("forward".into(), self.forward.summary()),
        ];
        for (k, r) in self.forward_by_stage.iter().enumerate() {
            if r.count() > 0 {
                v.push((format!("forward (stage {k})"), r.summary()));
            }
        }
        v.extend([
            ("post (total)".to_string(), self.post.summary()),
            ("occlusion mask".into(), self.occlusion.summary()),
            ("GOAPP".into(), self.goapp.summary()),
            ("publish".into(), self.publish.summary()),
            (
                "end to end (capture->publish)".into(),
                self.end_to_end.summary(),
            ),
        ]);
        v
    }
}

/// Everything measured over one run.
#[derive(Clone, Debug)]
pub struct PipelineReport {
    pub stats: StageStats,
    pub counters: CounterSnapshot,
    pub wall_s: f64,
    /// Process CPU seconds over the run (all threads, including candle's).
    pub cpu_s: f64,
    pub calib_us: [f64; MAX_STAGES],
    pub error: Option<String>,
}

impl PipelineReport {
    pub fn throughput_hz(&self) -> f64 {
        if self.wall_s > 0.0 {
            self.counters.published as f64 / self.wall_s
        } else {
            0.0
        }
    }
    /// Average cores busy (CPU seconds / wall seconds).
    pub fn cpu_cores(&self) -> f64 {
        if self.wall_s > 0.0 {
            self.cpu_s / self.wall_s
        } else {
            0.0
        }
    }

    pub fn to_json(&self) -> serde_json::Value {
        let rows: serde_json::Map<String, serde_json::Value> = self
            .stats
            .rows()
            .into_iter()
            .map(|(k, s)| (k, serde_json::to_value(s).unwrap_or_default()))
            .collect();
        serde_json::json!({
            "stages": rows,
            "counters": self.counters,
            "wall_s": self.wall_s,
            "cpu_s": self.cpu_s,
            "cpu_cores": self.cpu_cores(),
            "throughput_hz": self.throughput_hz(),
            "calib_ms": self.calib_us.map(|v| v / 1000.0),
            "goapp_p99_over_p50": self.stats.goapp.summary().p99_over_p50(),
            "error": self.error,
        })
    }

    pub fn markdown(&self) -> String {
        let c = &self.counters;
        let mut s = crate::stats::markdown_table(&self.stats.rows());
        s.push_str(&format!(
            "\nframes: received {} published {} | dropped: superseded {} deadline {} error {} | \
             skipped at source {} lost upstream {} wrong size {} | camera restarts {} \
             resolution changes {}\n\
             rejected malformed: {} ({})\n\
             stages used: {:?} | throughput {:.2} Hz | CPU {:.2} cores | GOAPP p99/p50 {:.2}\n",
            c.received,
            c.published,
            c.dropped_superseded,
            c.dropped_deadline,
            c.dropped_error,
            c.skipped_at_source,
            c.lost_upstream,
            c.wrong_size,
            c.camera_restarts,
            c.resolution_changes,
            c.rejected.total(),
            c.rejected.counts(),
            c.per_stage,
            self.throughput_hz(),
            self.cpu_cores(),
            self.stats.goapp.summary().p99_over_p50(),
        ));
        s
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
    let img = vec![0.5f32; 3 * n];
    let mut out = vec![0.0f32; n];
    let mut calib = [0.0f64; MAX_STAGES];
    let stages = max_stage
        .min(model.num_stages().saturating_sub(1))
        .min(MAX_STAGES - 1);
    model
        .forward(&img, &img, format.width, format.height, stages, &mut out)
        .map_err(|e| match e {
            RuntimeError::Model(m) => RuntimeError::FrameSize {
                width: format.width,
                height: format.height,
                reason: format!("the model cannot take it: {m}"),
            },
            e => e,
        })?;
    for (k, c) in calib.iter_mut().enumerate().take(stages + 1) {
        let mut t: Vec<f64> = (0..reps.max(1))
            .map(|_| {
                let s = Instant::now();
                model
                    .forward(&img, &img, format.width, format.height, k, &mut out)
                    .map(|_| s.elapsed().as_secs_f64() * 1e6)
            })
            .collect::<Result<_>>()?;
        t.sort_by(f64::total_cmp);
        *c = t[t.len() / 2];
    }
    Ok(calib)
}

/// Checks that the model takes frames of `format` and calibrates the deadline policy for it;
/// the error names the size and why not.
fn reconfigure_forward(
    model: &mut dyn DepthModel,
    format: FrameFormat,
    max_stage: usize,
    reps: usize,
) -> Result<[f64; MAX_STAGES]> {
    model.check_size(format.width, format.height)?;
    calibrate(model, format, max_stage, reps)
}

struct Shared {
    counters: Counters,
    stop: AtomicBool,
    error: Mutex<Option<RuntimeError>>,
    /// Post + publish time of the last frame (us), fed back to the deadline policy.
    post_us: AtomicU64,
    /// Forward time per stage for the current frame size (recalibrated when it changes).
    calib_us: Mutex<[f64; MAX_STAGES]>,
}

impl Shared {
    fn fail(&self, e: RuntimeError) {
        if let Ok(mut g) = self.error.lock()
            && g.is_none()
        {
            *g = Some(e);
        }
        self.stop.store(true, Ordering::Release);
    }
}

type StageResult = Result<()>;

/// A running pipeline. Stop it with [`Pipeline::stop`] (drains in-flight frames, joins).
pub struct Pipeline {
    shared: Arc<Shared>,
    threads: Vec<(&'static str, JoinHandle<StageResult>)>,
    stats: Arc<Mutex<StageStats>>,
    started: Instant,
    cpu_start: f64,
    calib_us: [f64; MAX_STAGES],
    free: Arc<ArrayQueue<Box<FrameSlot>>>,
    slots: usize,
}

impl Pipeline {
    /// Checks the frame size against the model, calibrates the deadline policy, allocates every
    /// slot, and starts the five stage threads.
    pub fn start(
        cfg: PipelineConfig,
        mut model: Box<dyn DepthModel>,
        mut refine: Box<dyn Refine>,
        source: SourceFactory,
        sink: SinkFactory,
    ) -> Result<Pipeline> {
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
                calibrate(model.as_mut(), f, max_stage, cfg.calib_reps)
            })
            .join()
            .map_err(|_| RuntimeError::Thread("calibration".into()))?
        })?;
        let budget_us = cfg.budget.map(|b| b.as_micros() as u64);
        let calib_reps = cfg.calib_reps;
        let mut policy = DeadlinePolicy::new(budget_us, max_stage, calib_us);

        let free = Arc::new(ArrayQueue::new(cfg.slots));
        for _ in 0..cfg.slots {
            let _ = free.push(Box::new(FrameSlot::new(f)));
        }
        let shared = Arc::new(Shared {
            counters: Counters::default(),
            stop: AtomicBool::new(false),
            error: Mutex::new(None),
            post_us: AtomicU64::new(0),
            calib_us: Mutex::new(calib_us),
        });
        let stats = Arc::new(Mutex::new(StageStats::new(cfg.stats_ring)));
        let (to_pre, pre_park) = Link::new(cfg.slots);
        let (to_fwd, fwd_park) = Link::new(1);
        let (to_post, post_park) = Link::new(cfg.slots);
        let (to_pub, pub_park) = Link::new(cfg.slots);
        let poll = cfg.poll;
        let light = cfg.layout.light_cpus();
        let mut threads = Vec::new();
        let ring = cfg.stats_ring;

        // receive
        {
            let (shared, free, out, stats) =
                (shared.clone(), free.clone(), to_pre.clone(), stats.clone());
            let timeout = cfg.camera_timeout;
            threads.push((
                "receive",
                spawn("gousm-receive", light, move || {
                    let mut cap = LatencyRecorder::new(ring);
                    let mut rec = LatencyRecorder::new(ring);
                    let r = receive_loop(
                        &shared, &free, &out, source, timeout, poll, &mut cap, &mut rec, f,
                    );
                    out.close();
                    if let Ok(mut s) = stats.lock() {
                        s.capture_to_receive = cap;
                        s.receive = rec;
                    }
                    r
                })?,
            ));
        }
        // preprocess
        {
            let (shared, free, inp, out, stats) = (
                shared.clone(),
                free.clone(),
                to_pre.clone(),
                to_fwd.clone(),
                stats.clone(),
            );
            threads.push((
                "preprocess",
                spawn("gousm-preprocess", light, move || {
                    let mut rec = LatencyRecorder::new(ring);
                    while let Some(mut slot) = inp.next(&pre_park, poll) {
                        slot.preprocess();
                        slot.meta.t_preprocessed = now_ns();
                        rec.record_ns(slot.meta.t_received, slot.meta.t_preprocessed);
                        out.replace(slot, &free, &shared.counters);
                    }
                    out.close();
                    if let Ok(mut s) = stats.lock() {
                        s.preprocess = rec;
                    }
                    Ok(())
                })?,
            ));
        }
        // forward
        {
            let (shared, free, inp, out, stats) = (
                shared.clone(),
                free.clone(),
                to_fwd.clone(),
                to_post.clone(),
                stats.clone(),
            );
            threads.push((
                "forward",
                spawn("gousm-forward", cfg.layout.forward_cpus(), move || {
                    let mut queue = LatencyRecorder::new(ring);
                    let mut fwd = LatencyRecorder::new(ring);
                    let mut by_stage: Vec<LatencyRecorder> = (0..MAX_STAGES)
                        .map(|_| LatencyRecorder::new(ring))
                        .collect();
                    let c = &shared.counters;
                    let mut result = Ok(());
                    let mut current = f;
                    let mut refused: Option<FrameFormat> = None;
                    while let Some(mut slot) = inp.next(&fwd_park, poll) {
                        if slot.format != current {
                            // The stream changed size: check it, recalibrate and start the
                            // deadline policy afresh for it (the frames queued meanwhile are
                            // superseded and counted, as always).
                            let new = slot.format;
                            match reconfigure_forward(model.as_mut(), new, max_stage, calib_reps) {
                                Ok(calib) => {
                                    policy = DeadlinePolicy::new(budget_us, max_stage, calib);
                                    if let Ok(mut g) = shared.calib_us.lock() {
                                        *g = calib;
                                    }
                                    eprintln!(
                                        "gousm run: forward reconfigured for {}x{} (was {}x{}): \
                                         calibrated ms per stage {:?}",
                                        new.width,
                                        new.height,
                                        current.width,
                                        current.height,
                                        calib.map(|v| (v / 100.0).round() / 10.0)
                                    );
                                    current = new;
                                    refused = None;
                                }
                                Err(e) => {
                                    if refused != Some(new) {
                                        eprintln!("gousm run: dropping frames of {e}");
                                        refused = Some(new);
                                    }
                                    c.wrong_size.fetch_add(1, Ordering::AcqRel);
                                    c.received.fetch_sub(1, Ordering::AcqRel);
                                    let _ = free.push(slot);
                                    continue;
                                }
                            }
                        }
                        let start = now_ns();
                        slot.meta.t_forward_start = start;
                        queue.record_ns(slot.meta.t_preprocessed, start);
                        let post = shared.post_us.swap(0, Ordering::AcqRel);
                        if post > 0 {
                            policy.observe_post(post);
                        }
                        let stage = match policy.choose(us_between(slot.meta.capture_ns, start)) {
                            Decision::Run(k) => k,
                            Decision::Drop => {
                                c.dropped_deadline.fetch_add(1, Ordering::AcqRel);
                                let _ = free.push(slot);
                                continue;
                            }
                        };
                        let s = &mut *slot;
                        let (w, h) = (s.format.width, s.format.height);
                        match model.forward(&s.left, &s.right, w, h, stage, &mut s.stage_disp) {
                            Ok((sw, sh)) => {
                                s.meta.stage = stage as u8;
                                s.meta.stage_width = sw as u32;
                                s.meta.stage_height = sh as u32;
                                s.meta.t_forward_done = now_ns();
                                let us = us_between(start, s.meta.t_forward_done);
                                policy.observe_forward(stage, us);
                                fwd.record_us(us);
                                by_stage[stage].record_us(us);
                                out.push(slot, &free, c);
                            }
                            Err(e) => {
                                c.dropped_error.fetch_add(1, Ordering::AcqRel);
                                let _ = free.push(slot);
                                shared.fail(e);
                                result = Err(RuntimeError::Thread("forward".into()));
                            }
                        }
                    }
                    out.close();
                    if let Ok(mut s) = stats.lock() {
                        s.queue = queue;
                        s.forward = fwd;
                        s.forward_by_stage = by_stage;
                    }
                    result
                })?,
            ));
        }
        // post: upsample, occlusion mask, GOAPP, outputs
        {
            let (shared, free, inp, out, stats) = (
                shared.clone(),
                free.clone(),
                to_post.clone(),
                to_pub.clone(),
                stats.clone(),
            );
            threads.push((
                "post",
                spawn("gousm-post", light, move || {
                    let mut post = LatencyRecorder::new(ring);
                    let mut occ = LatencyRecorder::new(ring);
                    let mut goapp = LatencyRecorder::new(ring);
                    while let Some(mut slot) = inp.next(&post_park, poll) {
                        let s = &mut *slot;
                        let start = now_ns();
                        s.upsample();
                        let t0 = now_ns();
                        refine.mask(&s.disparity, &mut s.mask);
                        let t1 = now_ns();
                        refine.fill(&mut s.disparity, &s.mask);
                        let t2 = now_ns();
                        s.finish_outputs();
                        s.meta.t_post_done = now_ns();
                        occ.record_ns(t0, t1);
                        goapp.record_ns(t1, t2);
                        post.record_ns(start, s.meta.t_post_done);
                        out.push(slot, &free, &shared.counters);
                    }
                    out.close();
                    if let Ok(mut s) = stats.lock() {
                        s.post = post;
                        s.occlusion = occ;
                        s.goapp = goapp;
                    }
                    Ok(())
                })?,
            ));
        }
        // publish
        {
            let (shared, free, inp, stats) =
                (shared.clone(), free.clone(), to_pub.clone(), stats.clone());
            threads.push((
                "publish",
                spawn("gousm-publish", light, move || {
                    let mut publ = LatencyRecorder::new(ring);
                    let mut e2e = LatencyRecorder::new(ring);
                    let c = &shared.counters;
                    let mut sink = match sink() {
                        Ok(s) => Some(s),
                        Err(e) => {
                            shared.fail(e);
                            None
                        }
                    };
                    while let Some(mut slot) = inp.next(&pub_park, poll) {
                        let Some(sink) = sink.as_mut() else {
                            c.dropped_error.fetch_add(1, Ordering::AcqRel);
                            let _ = free.push(slot);
                            continue;
                        };
                        slot.meta.t_published = now_ns();
                        match sink.publish(&slot) {
                            Ok(()) => {
                                let done = now_ns();
                                let m = slot.meta;
                                publ.record_ns(m.t_published, done);
                                e2e.record_ns(m.capture_ns, m.t_published);
                                shared.post_us.store(
                                    us_between(m.t_forward_done, done).max(1),
                                    Ordering::Release,
                                );
                                c.per_stage[m.stage as usize % MAX_STAGES]
                                    .fetch_add(1, Ordering::AcqRel);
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
                        let _ = free.push(slot);
                    }
                    if let Ok(mut s) = stats.lock() {
                        s.publish = publ;
                        s.end_to_end = e2e;
                    }
                    Ok(())
                })?,
            ));
        }

        Ok(Pipeline {
            shared,
            threads,
            stats,
            started: Instant::now(),
            cpu_start: crate::clock::process_cpu_seconds(),
            calib_us,
            free,
            slots: cfg.slots,
        })
    }

    pub fn counters(&self) -> CounterSnapshot {
        self.shared.counters.snapshot()
    }

    /// True once a stage has failed or the watchdog fired (the pipeline is draining).
    pub fn stopping(&self) -> bool {
        self.shared.stop.load(Ordering::Acquire)
    }

    /// Forward time per stage at the current frame size (calibrated at start and after every
    /// resolution change).
    pub fn calib_us(&self) -> [f64; MAX_STAGES] {
        self.shared.calib_us.lock().map_or(self.calib_us, |g| *g)
    }

    /// Stops receiving, lets in-flight frames finish, joins every thread and reports.
    pub fn stop(self) -> PipelineReport {
        self.shared.stop.store(true, Ordering::Release);
        let wall_s = self.started.elapsed().as_secs_f64();
        let cpu_s = crate::clock::process_cpu_seconds() - self.cpu_start;
        let mut panicked = None;
        for (name, t) in self.threads {
            if t.join().is_err() {
                panicked.get_or_insert(name);
            }
        }
        let mut error = self
            .shared
            .error
            .lock()
            .ok()
            .and_then(|mut g| g.take())
            .map(|e| e.to_string());
        if let Some(name) = panicked {
            error.get_or_insert(format!("pipeline thread {name} panicked"));
        }
        if error.is_none() && self.free.len() != self.slots {
            error = Some(format!(
                "{} of {} frame slots did not come back",
                self.slots - self.free.len(),
                self.slots
            ));
        }
        let stats = self
            .stats
            .lock()
            .map(|s| s.clone())
            .unwrap_or_else(|p| p.into_inner().clone());
        PipelineReport {
            stats,
            counters: self.shared.counters.snapshot(),
            wall_s,
            cpu_s,
            calib_us: self.shared.calib_us.lock().map_or(self.calib_us, |g| *g),
            error,
        }
    }
}

fn spawn<F>(name: &str, cpus: Option<&'static [usize]>, f: F) -> Result<JoinHandle<StageResult>>
where
    F: FnOnce() -> StageResult + Send + 'static,
{
    std::thread::Builder::new()
        .name(name.into())
        .spawn(move || {
            if let Some(c) = cpus {
                pin_current_thread(c);
            }
            f()
        })
        .map_err(|e| RuntimeError::Thread(format!("{name}: {e}")))
}

#[allow(clippy::too_many_arguments)]
fn receive_loop(
    shared: &Shared,
    free: &ArrayQueue<Box<FrameSlot>>,
    out: &Link,
    source: SourceFactory,
    watchdog: Option<Duration>,
    poll: Duration,
    cap: &mut LatencyRecorder,
    rec: &mut LatencyRecorder,
    initial_format: FrameFormat,
) -> StageResult {
    let c = &shared.counters;
    let mut source = match source() {
        Ok(s) => s,
        Err(e) => {
            shared.fail(e);
            return Ok(());
        }
    };
    let mut last_frame = Instant::now();
    let mut last_id: Option<u64> = None;
    // Rejections seen so far, and how many since the last frame (their ids are not lost).
    let mut rejected = RejectCounts::default();
    let mut rejected_since_frame = 0u64;
    let mut format = initial_format;
    let mut slot: Option<Box<FrameSlot>> = None;
    while !shared.stop.load(Ordering::Acquire) {
        let mut s = match slot.take().or_else(|| free.pop()) {
            Some(s) => s,
            None => {
                c.slot_waits.fetch_add(1, Ordering::AcqRel);
                std::thread::sleep(Duration::from_millis(1));
                continue;
            }
        };
        s.meta = crate::frame::FrameMeta::default();
        let received = source.receive(&mut s, poll);
        let now_rejected = source.rejected();
        let new = now_rejected.since(&rejected);
        rejected = now_rejected;
        for (cause, n) in new.iter().filter(|&(_, n)| n > 0) {
            c.rejected[cause as usize].fetch_add(n, Ordering::AcqRel);
        }
        rejected_since_frame += new.total();
        match received {
            Ok(Receive::Frame { superseded }) => {
                let now = now_ns();
                last_frame = Instant::now();
                let m = &mut s.meta;
                m.t_received = now;
                if m.t_receive_start == 0 {
                    m.t_receive_start = now;
                }
                if m.capture_ns == 0 || m.capture_ns > now {
                    m.capture_ns = m.t_receive_start;
                }
                c.skipped_at_source.fetch_add(superseded, Ordering::AcqRel);
                // Frame ids taken by rejected frames are not lost: they are counted as rejected.
                let explained = superseded + std::mem::take(&mut rejected_since_frame);
                match last_id {
                    Some(prev) if m.frame_id <= prev => {
                        // A restarted camera numbers from 0 again: ids below this one were
                        // sent by the new camera before we saw any of them.
                        c.camera_restarts.fetch_add(1, Ordering::AcqRel);
                        let gap = m.frame_id.saturating_sub(explained);
                        c.lost_upstream.fetch_add(gap, Ordering::AcqRel);
                    }
                    Some(prev) => {
                        let gap = (m.frame_id - prev - 1).saturating_sub(explained);
                        c.lost_upstream.fetch_add(gap, Ordering::AcqRel);
                    }
                    None => c
                        .first_frame_id
                        .store(m.frame_id.saturating_sub(explained), Ordering::Release),
                }
                last_id = Some(m.frame_id);
                if s.format != format {
                    c.resolution_changes.fetch_add(1, Ordering::AcqRel);
                    eprintln!(
                        "gousm run: the stream changed size from {}x{} to {}x{} at frame {}: \
                         reconfiguring buffers, calibration and deadline (frames in flight \
                         finish at the old size)",
                        format.width,
                        format.height,
                        s.format.width,
                        s.format.height,
                        s.meta.frame_id
                    );
                    format = s.format;
                }
                let m = &s.meta;
                cap.record_ns(m.capture_ns, now);
                rec.record_ns(m.t_receive_start, now);
                c.received.fetch_add(1, Ordering::AcqRel);
                out.push(s, free, c);
            }
            Ok(Receive::WrongSize { .. }) => {
                c.wrong_size.fetch_add(1, Ordering::AcqRel);
                last_frame = Instant::now();
                slot = Some(s);
            }
            Ok(Receive::Timeout) => {
                slot = Some(s);
                if let Some(w) = watchdog
                    && last_frame.elapsed() >= w
                {
                    shared.fail(RuntimeError::NoCamera {
                        source_name: source.name(),
                        seconds: w.as_secs_f64(),
                    });
                }
            }
            Err(e) => {
                slot = Some(s);
                shared.fail(e);
            }
        }
    }
    if let Some(s) = slot {
        let _ = free.push(s);
    }
    Ok(())
}
