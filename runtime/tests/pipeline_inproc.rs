//! The pipeline end to end in one process: stub model, in-process camera, recording sink.
//! Checks that every frame is published or counted as dropped, that outputs belong to their
//! frame (disparity and confidence), that lower stages are upsampled, that a change of frame size is followed, and the
//! error paths (size, watchdog).

use std::sync::{Arc, Mutex};
use std::time::Duration;

use gousm_runtime::RuntimeError;
use gousm_runtime::deadline::Budget;
use gousm_runtime::frame::{FrameFormat, FrameSlot};
use gousm_runtime::inproc::{PacedSource, Published, RecordingSink};
use gousm_runtime::model::{StubModel, StubThreads};
use gousm_runtime::pipeline::{
    CounterSnapshot, FrameSink, FrameSource, Pipeline, PipelineConfig, PipelineReport, Receive,
    SinkFactory, SourceFactory,
};
use gousm_runtime::post::NoRefine;

const F: FrameFormat = FrameFormat {
    width: 64,
    height: 32,
};

fn cfg() -> PipelineConfig {
    let mut c = PipelineConfig::new(F);
    c.poll = Duration::from_millis(5);
    c.stats_ring = 1024;
    c.calib_reps = 1;
    c
}

/// Waits until every one of the first `frames` frames of a paced source is accounted for:
/// published, dropped in the pipeline, or skipped at the source (a loaded machine makes the
/// source fall behind its schedule and skip overdue frames, which never reach a slot).
fn wait_for(p: &Pipeline, frames: u64) {
    for _ in 0..20_000 {
        let c = p.counters();
        if c.accounted() + c.skipped_at_source >= frames || p.stopping() {
            return;
        }
        std::thread::sleep(Duration::from_millis(1));
    }
}

/// A camera of `n` frames of [`F`] at `rate` Hz (0: as fast as the pipeline takes them).
fn paced(rate: f64, n: u64) -> SourceFactory {
    Box::new(move || Ok(Box::new(PacedSource::new(F, rate, Some(n))) as _))
}

type RecordingLog = Arc<Mutex<Vec<Published>>>;

/// A sink that records up to `capacity` frames (and the pixel `probe` of each), and its log.
fn recording(capacity: usize, probe: (usize, usize)) -> (RecordingSink, RecordingLog) {
    let sink = RecordingSink::new(capacity, probe);
    let log = sink.log.clone();
    (sink, log)
}

fn sink_factory<S: FrameSink + Send + 'static>(sink: S) -> SinkFactory {
    Box::new(move || Ok(Box::new(sink) as _))
}

/// Runs the pipeline (no refinement) until `n` frames are accounted for or it stops by itself.
fn run(
    c: PipelineConfig,
    model: StubModel,
    source: SourceFactory,
    sink: SinkFactory,
    n: u64,
) -> PipelineReport {
    let p = Pipeline::start(c, Box::new(model), Box::new(NoRefine), source, sink).unwrap();
    wait_for(&p, n);
    p.stop()
}

#[test]
fn every_frame_published_or_dropped_and_outputs_match_their_frame() {
    let n = 40;
    let (sink, log) = recording(1000, (40, 10));
    let r = run(
        cfg(),
        StubModel::default(),
        paced(0.0, n),
        sink_factory(sink),
        n,
    );
    assert!(r.error.is_none(), "{:?}", r.error);
    let c = r.counters;
    assert_eq!(c.received, n);
    assert_eq!(c.accounted(), n, "{c:?}");
    assert_eq!(c.lost_upstream, 0);
    let log = log.lock().unwrap();
    assert_eq!(log.len() as u64, c.published);
    assert!(c.published > 0);
    let mut prev = None;
    let conf_at_probe =
        gousm_model::confidence::confidence_to_u8(StubModel::confidence_at(40, F.width));
    assert_eq!(conf_at_probe, 162); // round(255 * 40 / 63)
    for p in log.iter() {
        // the stub's disparity encodes the frame id; f16 keeps 1 + k/8 exactly
        let want = StubModel::disparity_for((p.frame_id % 256) as u8);
        assert_eq!(p.disparity, want, "frame {}", p.frame_id);
        assert_eq!(p.stage, 3);
        // the stub's confidence ramp, unlowered (no mask), in 8 bits
        assert_eq!(p.mask, 0);
        assert_eq!(p.confidence, conf_at_probe, "frame {}", p.frame_id);
        assert!((p.depth - 720.0 * 0.54 / want).abs() < 1e-3);
        assert!(
            prev.is_none_or(|q| p.frame_id > q),
            "published out of order"
        );
        prev = Some(p.frame_id);
    }
    assert_eq!(r.stats.end_to_end.count(), c.published);
}

#[test]
fn lower_stage_is_upsampled_to_full_resolution() {
    let n = 10;
    let (sink, log) = recording(100, (63, 31));
    let mut c = cfg();
    c.max_stage = 0;
    let r = run(
        c,
        StubModel::default(),
        paced(0.0, n),
        sink_factory(sink),
        n,
    );
    assert!(r.error.is_none(), "{:?}", r.error);
    assert_eq!(r.counters.per_stage[0], r.counters.published);
    for p in log.lock().unwrap().iter() {
        assert_eq!(p.stage, 0);
        // the last pixel of the full-resolution output exists and carries the stage-0 value
        assert_eq!(
            p.disparity,
            StubModel::disparity_for((p.frame_id % 256) as u8)
        );
    }
}

#[test]
fn deadline_that_nothing_meets_drops_every_frame() {
    let n = 12;
    let sink = RecordingSink::new(100, (0, 0));
    let mut c = cfg();
    c.budget = Budget::Fixed(1); // a 1 us budget: not even stage 0 fits
    let model = StubModel {
        spin_us: [200, 400, 800, 1600],
        min_size: 0,
        threads: None,
    };
    let r = run(c, model, paced(0.0, n), sink_factory(sink), n);
    let c = r.counters;
    assert_eq!(c.published, 0);
    assert_eq!(c.received, n);
    assert_eq!(c.dropped_deadline + c.dropped_superseded, n, "{c:?}");
}

#[test]
fn frame_size_the_model_cannot_take_is_a_clear_error() {
    let sink_f = sink_factory(gousm_runtime::inproc::NullSink);
    let model = StubModel {
        spin_us: [0; 4],
        min_size: 100,
        threads: None,
    };
    let e = Pipeline::start(
        cfg(),
        Box::new(model),
        Box::new(NoRefine),
        paced(0.0, 1),
        sink_f,
    )
    .err()
    .unwrap();
    assert!(
        matches!(
            e,
            RuntimeError::FrameSize {
                width: 64,
                height: 32,
                ..
            }
        ),
        "{e}"
    );
    assert!(e.to_string().contains("64x32"), "{e}");
}

#[test]
fn watchdog_reports_no_camera() {
    // a source that never delivers
    let source = paced(0.0, 0);
    let sink_f = sink_factory(gousm_runtime::inproc::NullSink);
    let mut c = cfg();
    c.camera_timeout = Some(Duration::from_millis(50));
    let p = Pipeline::start(
        c,
        Box::new(StubModel::default()),
        Box::new(NoRefine),
        source,
        sink_f,
    )
    .unwrap();
    while !p.stopping() {
        std::thread::sleep(Duration::from_millis(5));
    }
    let r = p.stop();
    let e = r.error.unwrap();
    assert!(e.contains("no camera"), "{e}");
    assert_eq!(r.counters.received, 0);
}

#[test]
fn budget_stops_the_forward_at_a_stage_that_fits() {
    // Stage 3 costs at least 50 ms (busy work), stages 0-2 almost nothing; with a 20 ms budget
    // the policy can never pick stage 3, whatever the machine's speed.
    let n = 15;
    let (sink, log) = recording(100, (0, 0));
    let mut c = cfg();
    c.budget = Budget::Fixed(20_000);
    let model = StubModel {
        spin_us: [0, 0, 0, 50_000],
        min_size: 0,
        threads: None,
    };
    let r = run(c, model, paced(200.0, n), sink_factory(sink), n);
    assert!(r.error.is_none(), "{:?}", r.error);
    assert!(r.calib_us[3] >= 50_000.0, "{:?}", r.calib_us);
    let c = r.counters;
    assert_eq!(c.accounted(), c.received, "{c:?}");
    assert_eq!(c.per_stage[3], 0, "{c:?}");
    for p in log.lock().unwrap().iter() {
        assert!(p.stage < 3, "frame {} ran stage {}", p.frame_id, p.stage);
    }
}

/// Runs `n` frames of a 50 Hz camera (20 ms period) through the stub with per-stage busy work
/// `spin_us`, under the camera-period budget; returns the counters and the published stages.
fn run_under_camera_period(spin_us: [u64; 4], n: u64) -> (CounterSnapshot, Vec<u8>) {
    let (sink, log) = recording(100, (0, 0));
    let mut c = cfg();
    c.budget = Budget::CameraPeriod;
    let model = StubModel {
        spin_us,
        min_size: 0,
        threads: None,
    };
    let r = run(c, model, paced(50.0, n), sink_factory(sink), n);
    assert!(r.error.is_none(), "{:?}", r.error);
    let stages = log.lock().unwrap().iter().map(|p| p.stage).collect();
    (r.counters, stages)
}

/// Every frame of a camera-period run came out, none dropped for the deadline, at least
/// `min_frames` were published, and from the third on each ran a stage that `stage_ok` accepts
/// (the first two measure the period).
fn assert_period_kept(
    (c, stages): (CounterSnapshot, Vec<u8>),
    min_frames: usize,
    stage_ok: fn(u8) -> bool,
) {
    assert_eq!(c.accounted(), c.received, "{c:?}");
    assert_eq!(c.dropped_deadline, 0, "{c:?}");
    assert!(stages.len() >= min_frames, "{stages:?}");
    assert!(stages[2..].iter().all(|&k| stage_ok(k)), "{stages:?}");
}

#[test]
fn camera_period_budget_picks_a_stage_that_keeps_up() {
    // Stage 3 costs 60 ms, three camera periods; stages 0-2 almost nothing. Once the period
    // is measured (two frames), no frame runs stage 3, and none is dropped for the deadline.
    assert_period_kept(run_under_camera_period([0, 0, 0, 60_000], 20), 5, |k| k < 3);
}

#[test]
fn camera_period_budget_is_soft_when_nothing_fits() {
    // Every stage costs more than the 20 ms period: frames still come out, at stage 0, where a
    // fixed budget would drop every one of them.
    assert_period_kept(
        run_under_camera_period([30_000, 40_000, 50_000, 60_000], 20),
        3,
        |k| k == 0,
    );
}

/// A camera that sends `plan` frames: (count, format) runs one after the other, ids on.
struct ResizingSource {
    plan: Vec<(u64, FrameFormat)>,
    next: u64,
}

impl FrameSource for ResizingSource {
    fn name(&self) -> String {
        "resizing test source".into()
    }
    fn receive(
        &mut self,
        slot: &mut FrameSlot,
        timeout: Duration,
    ) -> gousm_runtime::Result<Receive> {
        let mut end = 0;
        let format = self.plan.iter().find_map(|&(n, f)| {
            end += n;
            (self.next < end).then_some(f)
        });
        let Some(format) = format else {
            std::thread::sleep(timeout);
            return Ok(Receive::Timeout);
        };
        // One frame at a time, spaced so that none is superseded.
        std::thread::sleep(Duration::from_millis(3));
        slot.reformat(format);
        slot.left.fill(0);
        slot.right.fill(0);
        slot.left[0] = (self.next % 256) as u8;
        slot.meta.frame_id = self.next;
        slot.meta.focal_px = 700.0;
        slot.meta.baseline_m = 0.5;
        self.next += 1;
        Ok(Receive::Frame { superseded: 0 })
    }
}

/// (frame id, width, height, disparity at (3, 3)) of a published frame.
type Sized = (u64, usize, usize, f32);

/// Records every published frame's [`Sized`].
struct SizeSink(Arc<Mutex<Vec<Sized>>>);

impl FrameSink for SizeSink {
    fn publish(&mut self, slot: &FrameSlot) -> gousm_runtime::Result<()> {
        let f = slot.format;
        assert_eq!(slot.disparity.data.len(), f.pixels());
        assert_eq!(slot.mask.data.len(), f.pixels());
        // the published f16 disparity, as the IPC sink writes it
        let mut f16 = vec![0u16; f.pixels()];
        slot.disparity_f16_into(&mut f16);
        let d = half::f16::from_bits(f16[3 * f.width + 3]).to_f32();
        self.0
            .lock()
            .unwrap()
            .push((slot.meta.frame_id, f.width, f.height, d));
        Ok(())
    }
}

#[test]
fn resolution_changes_are_followed_and_refused_sizes_counted() {
    let small = FrameFormat {
        width: 12,
        height: 12,
    };
    let other = FrameFormat {
        width: 48,
        height: 24,
    };
    // 10 frames of F, 5 the model refuses (below its 16x16), 10 of another size.
    let plan = vec![(10, F), (5, small), (10, other)];
    let total: u64 = plan.iter().map(|p| p.0).sum();
    let log = Arc::new(Mutex::new(Vec::new()));
    let sink = SizeSink(log.clone());
    let source: SourceFactory =
        Box::new(move || Ok(Box::new(ResizingSource { plan, next: 0 }) as _));
    let sink_f = sink_factory(sink);
    let model = StubModel {
        min_size: 16,
        threads: None,
        ..Default::default()
    };
    let p = Pipeline::start(cfg(), Box::new(model), Box::new(NoRefine), source, sink_f).unwrap();
    for _ in 0..20_000 {
        let c = p.counters();
        if c.accounted() + c.wrong_size >= total || p.stopping() {
            break;
        }
        std::thread::sleep(Duration::from_millis(1));
    }
    let r = p.stop();
    assert!(r.error.is_none(), "{:?}", r.error);
    let c = r.counters;
    assert_eq!(c.resolution_changes, 2, "{c:?}");
    assert_eq!(c.wrong_size, 5, "{c:?}");
    assert_eq!(c.received, 20, "{c:?}");
    assert_eq!(c.accounted(), 20, "{c:?}");
    let log = log.lock().unwrap();
    assert_eq!(log.len() as u64, c.published);
    for &(id, w, h, d) in log.iter() {
        let want = if id < 10 { F } else { other };
        assert!(!(10..15).contains(&id), "refused frame {id} published");
        assert_eq!((w, h), (want.width, want.height), "frame {id}");
        assert_eq!(d, StubModel::disparity_for((id % 256) as u8), "frame {id}");
    }
    // The frames of the new size are published, not only received.
    assert!(log.iter().filter(|l| l.0 >= 15).count() >= 8, "{log:?}");
}

/// The stub with stage 3 costing 3 ms, reporting two tunable threads, under a load from its
/// 11th pass on that makes two threads 2x slower than calibrated and one thread 1.3x.
/// [`cfg`] with the thread tuner on, calibrating with medians of three passes.
fn adapting() -> PipelineConfig {
    let mut c = cfg();
    c.adapt_threads = true;
    c.calib_reps = 3;
    c
}

fn loaded_stub() -> StubModel {
    loaded_stub_after(10)
}

fn loaded_stub_after(load_after: u64) -> StubModel {
    StubModel {
        spin_us: [0, 0, 0, 3_000],
        min_size: 0,
        threads: Some(StubThreads {
            max: 2,
            threads: 2,
            load_after,
            slow_at_max: 2.0,
            slow_below: 1.3,
            passes: 0,
        }),
    }
}

#[test]
fn a_slowed_forward_pass_gets_fewer_threads_and_the_report_counts_them() {
    // A 100 Hz camera: a 6 ms pass keeps up, so (nearly) every frame runs a pass.
    let n = 80;
    let sink = RecordingSink::new(100, (0, 0));
    let r = run(
        adapting(),
        loaded_stub(),
        paced(100.0, n),
        sink_factory(sink),
        n,
    );
    assert!(r.error.is_none(), "{:?}", r.error);
    let st = &r.stats;
    assert_eq!(
        st.forward_threads.len(),
        gousm_runtime::threads::MAX_THREADS
    );
    let passes: u64 = st.forward_threads.iter().sum();
    assert_eq!(passes, st.forward.count() as u64);
    // One thread ran for at least a window: in a trial once the load came (and kept unless
    // the machine's own noise hid the difference), or from the start where the start-up
    // timing already saw one thread faster.
    assert!(st.forward_threads[0] >= 6, "{:?}", st.forward_threads);
    assert!(
        r.markdown().contains("forward threads: 2 x "),
        "{}",
        r.markdown()
    );
    // With the tuning off (the default), the count stays and nothing is reported.
    let c = cfg();
    assert!(!c.adapt_threads);
    let sink = RecordingSink::new(100, (0, 0));
    let r = run(c, loaded_stub(), paced(100.0, n), sink_factory(sink), n);
    assert!(r.stats.forward_threads.is_empty() && r.stats.thread_changes == 0);
    assert!(!r.markdown().contains("forward threads"));
}

#[test]
fn a_load_present_at_start_up_starts_with_fewer_threads() {
    // Loaded from the first pass: the calibration ran slow with two threads, the start-up
    // timing with one is faster, so the passes start with one thread and
    // stay there until the first probe, `probe_every` passes later.
    let n = 80;
    let c = adapting();
    let sink = RecordingSink::new(100, (0, 0));
    let r = run(
        c,
        loaded_stub_after(0),
        paced(100.0, n),
        sink_factory(sink),
        n,
    );
    assert!(r.error.is_none(), "{:?}", r.error);
    let t = &r.stats.forward_threads;
    let probe_every = gousm_runtime::threads::TunerParams::default().probe_every as u64;
    assert!(t[0] >= probe_every.min(t[0] + t[1]), "{t:?}");
}
