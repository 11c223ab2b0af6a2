//! End-to-end latency of the on-vehicle pipeline on this machine.
//!
//! For each frame size (1248x384 and 640x192) and thread layout, one child process (candle fixes
//! its thread count at first use, so every layout needs a fresh process) runs, in-process but
//! over real iceoryx2 services: a camera thread publishing stereo frames, the pipeline
//! (IpcFrameSource, straight into the network input -> forward (edge preset) -> occlusion + GOAPP -> IpcDisparitySink),
//! and a consumer thread measuring capture-to-consumer latency. Before the pipeline it measures
//! the forward pass alone (same thread layout) as the reference.
//!
//! The camera runs closed loop (the next frame 2 ms after the previous result arrived), so
//! end-to-end latency is what the pipeline adds to one forward pass, not queueing; with
//! GOUSM_BENCH_PACED=1 it runs open loop at 70 % of the reference forward rate instead.
//!
//! Run: `cargo bench -p gousm-benches --bench runtime` (env: GOUSM_BENCH_FRAMES, default 100;
//! GOUSM_BENCH_LAYOUTS, default `shared,light-on-core1,split`; GOUSM_BENCH_SIZES, default
//! `1248x384,640x192`; GOUSM_WEIGHTS for other trained weights, else the embedded default weights;
//! GOUSM_BENCH_PRECISION=f32|int8, default the runtime's, int8; GOUSM_BENCH_POST_THREADS=2 for
//! the post stage in two bands, as `gousm run --post-threads 2`).
//! Writes `target/runtime-bench.{md,json}` and prints the markdown.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::time::{Duration, Instant};

use gousm_ipc::{
    DisparitySubscriber, FrameGeometry, FramePublisher, ServiceNames, Wait, create_node,
};
use gousm_runtime::affinity::{CoreLayout, pin_current_thread};
use gousm_runtime::clock::{now_ns, us_between};
use gousm_runtime::frame::FrameFormat;
use gousm_runtime::ipc_io::ipc_ends;
use gousm_runtime::model::{DepthModel, ModelChoice, StereoInput, default_weights};
use gousm_runtime::pipeline::{Pipeline, PipelineConfig};
use gousm_runtime::post::GousmRefine;
use gousm_runtime::stats::LatencyRecorder;

/// Counts allocations (all threads) to report what the forward pass allocates per frame; the
/// other stages allocate nothing (runtime/tests/alloc_steady_state.rs).
struct Counting;
static ALLOCS: AtomicU64 = AtomicU64::new(0);
static ALLOC_BYTES: AtomicU64 = AtomicU64::new(0);

unsafe impl std::alloc::GlobalAlloc for Counting {
    unsafe fn alloc(&self, l: std::alloc::Layout) -> *mut u8 {
        ALLOCS.fetch_add(1, Ordering::Relaxed);
        ALLOC_BYTES.fetch_add(l.size() as u64, Ordering::Relaxed);
        unsafe { std::alloc::System.alloc(l) }
    }
    unsafe fn dealloc(&self, p: *mut u8, l: std::alloc::Layout) {
        unsafe { std::alloc::System.dealloc(p, l) }
    }
    unsafe fn realloc(&self, p: *mut u8, l: std::alloc::Layout, n: usize) -> *mut u8 {
        ALLOCS.fetch_add(1, Ordering::Relaxed);
        ALLOC_BYTES.fetch_add(n as u64, Ordering::Relaxed);
        unsafe { std::alloc::System.realloc(p, l, n) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

fn env(k: &str, d: &str) -> String {
    std::env::var(k).unwrap_or_else(|_| d.to_string())
}

fn layout_from(s: &str) -> CoreLayout {
    match s {
        "light-on-core1" => CoreLayout::LightOnCore1,
        "split" => CoreLayout::Split,
        _ => CoreLayout::Shared,
    }
}

/// A stereo pair with texture everywhere: right = left shifted by a disparity ramp (0..48 px).
fn pattern(w: usize, h: usize) -> (Vec<u8>, Vec<u8>) {
    let mut rng = gousm_model::rng::Rng::new(7);
    let wide = w + 64;
    let tex: Vec<u8> = (0..wide * h * 3)
        .map(|_| (rng.next_u64() & 0xff) as u8)
        .collect();
    let mut l = vec![0u8; w * h * 3];
    let mut r = vec![0u8; w * h * 3];
    for y in 0..h {
        let d = 48 * y / h.max(1);
        for x in 0..w {
            for c in 0..3 {
                l[(y * w + x) * 3 + c] = tex[(y * wide + x + 64) * 3 + c];
                r[(y * w + x) * 3 + c] = tex[(y * wide + x + 64 - d) * 3 + c];
            }
        }
    }
    (l, r)
}

/// The runtime's default: $GOUSM_WEIGHTS when set, else the embedded trained weights, in the
/// precision of $GOUSM_BENCH_PRECISION (f32 by default).
fn model_choice() -> ModelChoice {
    let precision = std::env::var("GOUSM_BENCH_PRECISION")
        .ok()
        .and_then(|p| p.parse().ok())
        .unwrap_or(gousm_runtime::model::DEFAULT_PRECISION);
    ModelChoice::Net {
        weights: default_weights(),
        preset: "edge".into(),
        precision,
    }
}

/// A thread on the light cores of `layout` that makes its own iceoryx2 node `name` on the
/// services of `prefix` (iceoryx2 ports are not `Send`: they live in the thread that uses them)
/// and runs `f` with it.
fn light_ipc_thread<T: Send + 'static>(
    layout: CoreLayout,
    prefix: &str,
    name: &'static str,
    f: impl FnOnce(&gousm_ipc::service::IpcNode, &ServiceNames) -> T + Send + 'static,
) -> std::thread::JoinHandle<T> {
    let prefix = prefix.to_string();
    std::thread::spawn(move || {
        if let Some(c) = layout.light_cpus() {
            pin_current_thread(c);
        }
        let names = ServiceNames::new(&prefix).unwrap();
        let (node, _) = create_node(name).unwrap();
        f(&node, &names)
    })
}

fn child(layout: CoreLayout, w: usize, h: usize, frames: u64) -> String {
    let f = FrameFormat {
        width: w,
        height: h,
    };
    let choice = model_choice();
    // Reference: the forward pass alone, on the forward thread's cores.
    let mut fwd_alone = LatencyRecorder::new(4096);
    let mut model: Box<dyn DepthModel> = choice.load(f).expect("model");
    let (l, r) = pattern(w, h);
    let planar = |src: &[u8]| {
        let mut v = vec![0u8; 3 * w * h];
        gousm_runtime::frame::rgb8_to_planar(src, &mut v, w * h);
        v
    };
    let (lp, rp) = (planar(&l), planar(&r));
    let reference_frames = (frames / 2).max(10);
    let model = std::thread::scope(|s| {
        s.spawn(|| {
            if let Some(c) = layout.forward_cpus() {
                pin_current_thread(c);
            }
            let mut out = gousm_runtime::model::ForwardBuffers::new(w, h);
            for i in 0..reference_frames + 2 {
                let t = Instant::now();
                model
                    .forward(
                        StereoInput::new(&lp, &rp, w, h).expect("input"),
                        3,
                        out.out(),
                    )
                    .expect("forward");
                if i >= 2 {
                    fwd_alone.record_us(t.elapsed().as_micros() as u64);
                }
            }
            model
        })
        .join()
        .expect("reference thread")
    });
    let fa = fwd_alone.summary();
    let rate = 0.7 / (fa.p50_ms / 1000.0);

    let prefix = format!("gousm-bench-{}", std::process::id());
    let stop = Arc::new(AtomicBool::new(false));
    // Consumer: capture -> consumer latency.
    let got = Arc::new(AtomicU64::new(0));
    let consumer = {
        let (stop, got) = (stop.clone(), got.clone());
        light_ipc_thread(layout, &prefix, "bench-consumer", move |node, names| {
            let mut sub = DisparitySubscriber::new(node, names).unwrap();
            sub.set_watchdog(Duration::from_secs(3600));
            let mut rec = LatencyRecorder::new(1 << 16);
            while !stop.load(Ordering::Acquire) {
                if let Wait::Sample(d) = sub.wait_latest(Duration::from_millis(20)).unwrap() {
                    rec.record_us(us_between(d.header().capture_time_ns, now_ns()));
                    got.fetch_add(1, Ordering::AcqRel);
                }
            }
            rec
        })
    };
    // Camera. Closed loop by default: the next frame is captured 2 ms after the consumer got the
    // previous one, so every frame meets an idle pipeline and end-to-end latency is what the
    // pipeline adds to one forward pass (an open-loop camera near the forward rate measures
    // queueing whenever the shared machine slows the forward down). GOUSM_BENCH_PACED=1: a
    // steady camera at 70 % of the reference forward rate instead.
    let paced = std::env::var("GOUSM_BENCH_PACED").is_ok_and(|v| v == "1");
    let camera = {
        let (stop, got) = (stop.clone(), got.clone());
        light_ipc_thread(layout, &prefix, "bench-camera", move |node, names| {
            let mut cam =
                FramePublisher::new(node, names, FrameGeometry::rgb(w as u32, h as u32)).unwrap();
            while cam.subscriber_count() < 1 && !stop.load(Ordering::Acquire) {
                std::thread::sleep(Duration::from_millis(5));
            }
            let period = Duration::from_secs_f64(1.0 / rate);
            let mut next = Instant::now();
            let mut sent = 0u64;
            while !stop.load(Ordering::Acquire) {
                cam.publish_with(|_h, a, b| {
                    a.copy_from_slice(&l);
                    b.copy_from_slice(&r);
                })
                .unwrap();
                sent += 1;
                if paced {
                    next += period;
                    if let Some(d) = next.checked_duration_since(Instant::now()) {
                        std::thread::sleep(d);
                    }
                } else {
                    let t = Instant::now();
                    while got.load(Ordering::Acquire) < sent
                        && !stop.load(Ordering::Acquire)
                        && t.elapsed() < Duration::from_secs(10)
                    {
                        std::thread::sleep(Duration::from_micros(200));
                    }
                    std::thread::sleep(Duration::from_millis(2));
                }
            }
            sent
        })
    };
    let mut cfg = PipelineConfig::new(f);
    cfg.layout = layout;
    let (source, sink) = ipc_ends(
        &prefix,
        "bench-rx".into(),
        "bench-tx".into(),
        gousm_ipc::WakeMode::Event,
        f,
    );
    // GOUSM_BENCH_POST_THREADS=2: the post stage in two bands of rows (`gousm run --post-threads 2`).
    let banded = env("GOUSM_BENCH_POST_THREADS", "1") == "2";
    let refine = Box::new(GousmRefine::new(w, Default::default(), 10).banded(banded));
    let pipeline = Pipeline::start(cfg, model, refine, source, sink).expect("pipeline");
    let warm = 5;
    while got.load(Ordering::Acquire) < warm && !pipeline.stopping() {
        std::thread::sleep(Duration::from_millis(5));
    }
    let (a0, b0, f0) = (
        ALLOCS.load(Ordering::SeqCst),
        ALLOC_BYTES.load(Ordering::SeqCst),
        pipeline.counters().published,
    );
    while got.load(Ordering::Acquire) < warm + frames && !pipeline.stopping() {
        std::thread::sleep(Duration::from_millis(20));
    }
    let (a1, b1, f1) = (
        ALLOCS.load(Ordering::SeqCst),
        ALLOC_BYTES.load(Ordering::SeqCst),
        pipeline.counters().published,
    );
    // Resident memory after warm-up and at the end of the run: the process holds the camera and
    // consumer threads and the iceoryx2 services too, as `gousm run` does.
    let rss_mb = gousm_runtime::clock::rss_bytes() as f64 / 1e6;
    let nf = (f1 - f0).max(1) as f64;
    let (allocs_per_frame, mb_per_frame) = ((a1 - a0) as f64 / nf, (b1 - b0) as f64 / nf / 1e6);
    let report = pipeline.stop();
    stop.store(true, Ordering::Release);
    let sent = camera.join().unwrap();
    let e2e_consumer = consumer.join().unwrap().summary();
    let fwd = report.stats.forward.summary();
    let e2e = report.stats.end_to_end.summary();
    let ratio = e2e_consumer.p99_ms / fwd.p99_ms;
    let mut rows = report.stats.rows();
    rows.insert(0, ("forward alone (reference)".into(), fa));
    rows.push((
        "capture -> consumer (other thread, over iceoryx2)".into(),
        e2e_consumer,
    ));
    let md = format!(
        "### {w}x{h}, layout {layout:?} (candle threads {}), {}\n\ncamera {}, {} frames sent\n\n{}\n{}\
         e2e (capture->consumer) p99 / forward p99 = {ratio:.3} (goal <= 1.05); capture->publish p99 / forward p99 = {:.3}\n\
         allocations per frame in steady state (all from the forward pass's candle tensors): \
         {allocs_per_frame:.0} ({mb_per_frame:.1} MB); resident after the run {rss_mb:.1} MB (goal <= 120)\n",
        layout.candle_threads(),
        choice_name(),
        if paced {
            format!("{rate:.1} Hz (70 % of the reference forward rate)")
        } else {
            "closed loop (next frame 2 ms after the previous one arrived)".to_string()
        },
        sent,
        gousm_runtime::stats::markdown_table(&rows),
        report.markdown().split("\n\n").nth(1).unwrap_or(""),
        e2e.p99_ms / fwd.p99_ms,
    );
    let mut j = report.to_json();
    j["width"] = w.into();
    j["height"] = h.into();
    j["layout"] = format!("{layout:?}").into();
    j["camera_hz"] = if paced { rate } else { 0.0 }.into();
    j["forward_alone"] = fa.to_json();
    j["capture_to_consumer"] = e2e_consumer.to_json();
    j["e2e_p99_over_forward_p99"] = ratio.into();
    j["allocations_per_frame"] = allocs_per_frame.into();
    j["allocated_mb_per_frame"] = mb_per_frame.into();
    j["rss_mb"] = rss_mb.into();
    format!("{md}\u{1}{j}")
}

fn choice_name() -> String {
    model_choice().describe()
}

fn main() {
    if let Ok(spec) = std::env::var("GOUSM_BENCH_CHILD") {
        let parts: Vec<&str> = spec.split(',').collect();
        let layout = layout_from(parts[0]);
        let (w, h) = parts[1].split_once('x').unwrap();
        let frames: u64 = parts[2].parse().unwrap();
        // SAFETY: single-threaded here.
        unsafe { layout.export_candle_threads() };
        // As `gousm run` does at start-up.
        gousm_model::quant::tune_allocator();
        print!(
            "{}",
            child(layout, w.parse().unwrap(), h.parse().unwrap(), frames)
        );
        return;
    }
    if std::env::args().any(|a| a == "--list") {
        return;
    }
    println!("{}", gousm_benches::where_run());
    let frames = env("GOUSM_BENCH_FRAMES", "100");
    let layouts = env("GOUSM_BENCH_LAYOUTS", "shared,light-on-core1,split");
    let sizes = env("GOUSM_BENCH_SIZES", "1248x384,640x192");
    let exe = std::env::current_exe().unwrap();
    let mut md = String::from("## Runtime end-to-end latency\n\n");
    let mut js = Vec::new();
    for size in sizes.split(',') {
        for layout in layouts.split(',') {
            eprintln!("runtime bench: {size} layout {layout} ...");
            let out = std::process::Command::new(&exe)
                .env("GOUSM_BENCH_CHILD", format!("{layout},{size},{frames}"))
                .output()
                .unwrap();
            let s = String::from_utf8_lossy(&out.stdout);
            match s.split_once('\u{1}') {
                Some((m, j)) if out.status.success() => {
                    println!("{m}");
                    md.push_str(m);
                    md.push('\n');
                    js.push(j.to_string());
                }
                _ => eprintln!(
                    "runtime bench: {size} {layout} failed: {}",
                    String::from_utf8_lossy(&out.stderr)
                ),
            }
        }
    }
    let dir = exe
        .parent()
        .and_then(|d| d.parent())
        .and_then(|d| d.parent())
        .unwrap()
        .to_path_buf();
    let _ = std::fs::write(dir.join("runtime-bench.md"), &md);
    let _ = std::fs::write(
        dir.join("runtime-bench.json"),
        format!("[{}]", js.join(",\n")),
    );
    eprintln!(
        "runtime bench: wrote {}",
        dir.join("runtime-bench.{md,json}").display()
    );
}
