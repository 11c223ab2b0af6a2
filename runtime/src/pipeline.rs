//! The on-vehicle pipeline: receive -> forward -> post (occlusion + GOAPP) -> publish.
//! The forward stage also writes the network's confidence; the post stage lowers it on the
//! masked pixels and converts it to the published 8 bits.
//!
//! One thread per stage, joined by bounded lock-free queues (`crossbeam::queue::ArrayQueue`).
//! Every frame buffer lives in a [`FrameSlot`], allocated once in [`Pipeline::start`]; a slot has
//! exactly one owner at a time and moves stage to stage, then back to the free list. Waiting
//! stages park (`crossbeam::sync::Parker`) and are unparked by their producer, so an idle stage
//! costs no CPU, which matters on 2 cores where the forward pass wants both.
//!
//! The receive stage writes each frame's rows straight from the source (the loaned
//! shared-memory sample) into the slot's planar 8-bit images ([`FrameSlot::write_row`]):
//! there is no other copy of the images and no separate preprocessing stage. One conversion
//! remains, inside the forward stage: the slot's planes into the network's f32 input tensors
//! (2 x 5.8 MB at 1248x384; candle tensors own their storage), written in place into the
//! tensors of the previous frame.
//!
//! This file holds the wiring and the drop accounting. The stages are in submodules: the
//! receive loop (`receive`), and forward, post and publish as `stages::Stage`s
//! (one slot in, an outcome out: on to the next queue, or back to the free list), each run in
//! its thread by one generic spawner (`Wiring::spawn_stage`) that owns the queue handling,
//! the shutdown and the hand-over of the stage's latency recorders. Counters and the report are
//! in `counters` and `report`, the queue in `link`.
//!
//! Newest frame wins: the queue in front of the forward stage holds one frame; a newer frame
//! replaces a waiting one (`force_push`), which goes back to the free list and is counted as
//! superseded. The receive stage drains what the source has buffered and keeps only the newest.
//! The forward stage asks the [`DeadlinePolicy`](crate::deadline::DeadlinePolicy) which anytime stage fits the frame's remaining
//! budget, or drops the frame (counted). Every frame the receive stage takes is, at the end,
//! either published or counted in exactly one drop counter ([`CounterSnapshot::accounted`]).
//!
//! Resolution changes: a source writes a frame of a new size into the slot after resizing it
//! ([`FrameSlot::reformat`], which allocates the slot's buffers anew: the only allocation after
//! start). The receive stage counts and logs the change; the forward stage checks the new size
//! against the model, recalibrates and restarts the deadline policy for it (frames arriving
//! meanwhile are superseded and counted); post-processing and the sink follow the slot's size.
//! Frames already in flight at the old size finish at the old size. A size the model refuses is
//! dropped and counted as `wrong_size`, logged once per size.
//!
//! Allocation: the receive, post and publish stages and the queues allocate nothing
//! per frame (a test counts allocations with a counting global allocator). The forward stage
//! allocates what the model allocates: candle creates tensors per call. That is measured and
//! reported (`alloc` test with the real model, bench), not hidden.

use std::sync::Arc;
use std::sync::Mutex;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use crossbeam::queue::ArrayQueue;
use crossbeam::sync::Parker;
use gousm_ipc::RejectCounts;

use crate::affinity::{CoreLayout, pin_current_thread};
use crate::deadline::{Budget, MAX_STAGES};
use crate::error::{Result, RuntimeError};
use crate::frame::{FrameFormat, FrameSlot};
use crate::model::DepthModel;
use crate::post::Refine;

mod counters;
mod link;
mod receive;
mod report;
mod stages;

pub use counters::{CounterSnapshot, Counters, Rejected};
use link::Link;
use receive::{ReceiveState, receive_loop};
pub use report::{PipelineReport, StageStats};
pub use stages::calibrate;
use stages::{Calibration, Outcome, Publish, Stage, check_and_calibrate, stages};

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
    /// Waits up to `timeout` for the newest frame and writes it into the slot: both views into
    /// the network input (`left`, `right`, through [`FrameSlot::write_row`] or
    /// [`FrameSlot::write_rgb8`]), and in `meta` `frame_id`, `capture_ns`, `focal_px`, `baseline_m`, `cx`, `cy`,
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
    /// Publishes the slot's outputs (`disparity_f16`, `mask`, `confidence_u8`, the depth of
    /// `disparity` by [`FrameSlot::depth_into`], `meta`).
    /// No allocation.
    fn publish(&mut self, slot: &FrameSlot) -> Result<()>;
}

pub type SourceFactory = Box<dyn FnOnce() -> Result<Box<dyn FrameSource>> + Send>;
pub type SinkFactory = Box<dyn FnOnce() -> Result<Box<dyn FrameSink>> + Send>;

#[derive(Clone, Debug)]
pub struct PipelineConfig {
    pub format: FrameFormat,
    /// Frame slots in circulation: one per stage (receive, forward, post, publish) plus the
    /// one-frame queue in front of the forward stage, so that 5 never starves the receive.
    pub slots: usize,
    /// Capture-to-publish budget (see [`crate::deadline`]); [`Budget::None`]: always run
    /// `max_stage`.
    pub budget: Budget,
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
    /// Factor on the confidence of the pixels the occlusion mask marks (the post stage's part of
    /// the confidence; default `ConfidenceParams::default().occluded_factor`, as `gousm infer`).
    pub occluded_factor: f32,
    /// Tune the forward pass's thread count from its timings where the model allows it
    /// (the int8 network; see [`crate::threads`]). Off by default (measured there).
    pub adapt_threads: bool,
}

impl PipelineConfig {
    pub fn new(format: FrameFormat) -> Self {
        Self {
            format,
            slots: 5,
            budget: Budget::None,
            max_stage: MAX_STAGES - 1,
            camera_timeout: Some(Duration::from_secs(10)),
            poll: Duration::from_millis(20),
            layout: CoreLayout::Shared,
            stats_ring: crate::stats::DEFAULT_RING,
            calib_reps: 2,
            occluded_factor: gousm_model::confidence::ConfidenceParams::default().occluded_factor,
            adapt_threads: false,
        }
    }
}

pub(crate) struct Shared {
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

/// What every stage thread shares.
#[derive(Clone)]
struct Wiring {
    shared: Arc<Shared>,
    free: Arc<ArrayQueue<Box<FrameSlot>>>,
    stats: Arc<Mutex<StageStats>>,
    poll: Duration,
}

impl Wiring {
    /// Starts a thread that builds its stage with `make` and runs it on every slot of `input`
    /// until the producer closes it, handing results to `output` (or the free list), then
    /// closes `output` and hands the stage's recorders to the statistics.
    fn spawn_stage<S, M>(
        &self,
        name: &'static str,
        cpus: Option<&'static [usize]>,
        make: M,
        input: (Arc<Link>, Parker),
        output: Option<Arc<Link>>,
    ) -> Result<(&'static str, JoinHandle<StageResult>)>
    where
        S: Stage,
        M: FnOnce(&Shared) -> S + Send + 'static,
    {
        let w = self.clone();
        let handle = spawn(&format!("gousm-{name}"), cpus, move || {
            let mut stage = make(&w.shared);
            let (inp, park) = input;
            let c = &w.shared.counters;
            while let Some(slot) = inp.next(&park, w.poll) {
                match (stage.process(slot, &w.shared), &output) {
                    (Outcome::Next(s), Some(out)) => out.push(s, &w.free, c),
                    (Outcome::Next(s) | Outcome::Done(s), _) => {
                        let _ = w.free.push(s);
                    }
                }
            }
            if let Some(out) = &output {
                out.close();
            }
            let mut stats = w.stats.lock().unwrap_or_else(|p| p.into_inner());
            stage.finish(&mut stats)
        })?;
        Ok((name, handle))
    }
}

impl Pipeline {
    /// Checks the frame size against the model, calibrates the deadline policy, allocates every
    /// slot, and starts the four stage threads.
    pub fn start(
        cfg: PipelineConfig,
        mut model: Box<dyn DepthModel>,
        refine: Box<dyn Refine>,
        source: SourceFactory,
        sink: SinkFactory,
    ) -> Result<Pipeline> {
        let f = cfg.format;
        let Calibration {
            max_stage,
            calib_us,
            start_threads,
        } = check_and_calibrate(&cfg, model.as_mut())?;
        let free = Arc::new(ArrayQueue::new(cfg.slots));
        for _ in 0..cfg.slots {
            let _ = free.push(Box::new(FrameSlot::new(f)));
        }
        let wiring = Wiring {
            shared: Arc::new(Shared {
                counters: Counters::default(),
                stop: AtomicBool::new(false),
                error: Mutex::new(None),
                post_us: AtomicU64::new(0),
                calib_us: Mutex::new(calib_us),
            }),
            free,
            stats: Arc::new(Mutex::new(StageStats::new(cfg.stats_ring))),
            poll: cfg.poll,
        };
        let (to_fwd, fwd_in) = Link::new(1);
        let (to_post, post_in) = Link::new(cfg.slots);
        let (to_pub, pub_in) = Link::new(cfg.slots);
        let (light, ring) = (cfg.layout.light_cpus(), cfg.stats_ring);
        let (forward, post) = stages(&cfg, model, refine, max_stage, calib_us, start_threads);
        let w = &wiring;
        let threads = vec![
            spawn_receive(w, &cfg, source, to_fwd.clone())?,
            w.spawn_stage(
                "forward",
                cfg.layout.forward_cpus(),
                move |_| forward,
                (to_fwd, fwd_in),
                Some(to_post.clone()),
            )?,
            w.spawn_stage(
                "post",
                light,
                move |_| post,
                (to_post, post_in),
                Some(to_pub.clone()),
            )?,
            w.spawn_stage(
                "publish",
                light,
                move |sh| Publish::new(sink, sh, ring),
                (to_pub, pub_in),
                None,
            )?,
        ];
        Ok(Pipeline {
            shared: wiring.shared,
            threads,
            stats: wiring.stats,
            started: Instant::now(),
            cpu_start: crate::clock::process_cpu_seconds(),
            calib_us,
            free: wiring.free,
            slots: cfg.slots,
        })
    }

    pub fn counters(&self) -> CounterSnapshot {
        self.shared.counters.snapshot()
    }

    /// Waits until `frames` frames are accounted for (published or dropped), checking every
    /// millisecond for at most `limit`; whether they were.
    pub fn wait_accounted(&self, frames: u64, limit: Duration) -> bool {
        let t = Instant::now();
        while self.counters().accounted() < frames {
            if t.elapsed() >= limit {
                return false;
            }
            std::thread::sleep(Duration::from_millis(1));
        }
        true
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

/// Starts the receive stage: the source's thread, the only stage without an input queue.
fn spawn_receive(
    w: &Wiring,
    cfg: &PipelineConfig,
    source: SourceFactory,
    out: Arc<Link>,
) -> Result<(&'static str, JoinHandle<StageResult>)> {
    let w = w.clone();
    let mut rx = ReceiveState::new(cfg.format, cfg.stats_ring);
    let watchdog = cfg.camera_timeout;
    let handle = spawn("gousm-receive", cfg.layout.light_cpus(), move || {
        match source() {
            Ok(source) => receive_loop(&w, source, &out, watchdog, &mut rx),
            Err(e) => w.shared.fail(e),
        }
        out.close();
        if let Ok(mut s) = w.stats.lock() {
            s.capture_to_receive = rx.cap;
            s.receive = rx.rec;
        }
        Ok(())
    })?;
    Ok(("receive", handle))
}
