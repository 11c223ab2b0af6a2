//! `gousm demo`: camera + runtime + sink as three processes over iceoryx2, for a few seconds,
//! then a latency table, and a few snapshots beside their input frames: the disparity in the
//! magma colour map with its legend over one range for all snapshots ([`snapshot_range`] of the
//! first one), the occlusion mask, and the mask as an overlay on the left image.
//!
//! The demo process starts `gousm-camera` (synthetic drive, rendered once before publishing into
//! a ring of frames published in a loop, so the camera costs about what a real one costs; its
//! CPU share while frames flow is printed beside the table), `gousm run` and `gousm-sink` (the
//! binaries next to its own executable) on a service prefix of its own, and watches the
//! disparity service itself as one more consumer: it measures capture-to-consumer latency and
//! saves the snapshots (the stereo frame of a snapshot comes from its own frame subscriber).
//! Children are stopped with SIGINT (then SIGKILL after a grace period) on every exit path,
//! including Ctrl-C.

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::time::{Duration, Instant};

use anyhow::{Context, bail};
use gousm_ipc::{
    DisparitySubscriber, FrameSubscriber, PixelFormat, ServiceNames, Wait, create_node,
};
use gousm_runtime::clock::{cpu_seconds_of, now_ns, us_between};
use gousm_runtime::deadline::Budget;
use gousm_runtime::signals;
use gousm_runtime::stats::{LatencyRecorder, Summary};

/// The presets' largest disparity: the snapshots' colour scale never reaches beyond it.
pub const SNAPSHOT_MAX_DISP: f32 = 192.0;

/// The near end of the snapshots' colour scale, from the first snapshot and then the same in
/// every one, so that one colour means one disparity: the 99th percentile of its disparities
/// (0 = no value left out), rounded up to a multiple of 16 px, within 16..=[`SNAPSHOT_MAX_DISP`].
/// The presets' full 192 px left a street at 1248x384 dark (its road reaches about 64 px), so
/// outlines could not be told there.
pub fn snapshot_range(disparity: &[f32]) -> f32 {
    let mut v: Vec<f32> = disparity
        .iter()
        .copied()
        .filter(|d| d.is_finite() && *d > 0.0)
        .collect();
    if v.is_empty() {
        return SNAPSHOT_MAX_DISP;
    }
    let k = (v.len() - 1) * 99 / 100;
    let (_, p99, _) = v.select_nth_unstable_by(k, f32::total_cmp);
    ((*p99 / 16.0).ceil() * 16.0).clamp(16.0, SNAPSHOT_MAX_DISP)
}

#[derive(clap::Args, Debug, Clone)]
#[command(
    about = "Camera + runtime + sink as separate processes for a few seconds, then a latency table",
    long_about = "Starts gousm-camera (synthetic drive), gousm run and gousm-sink as separate \
processes talking over iceoryx2 shared memory, lets them run, stops them cleanly, and prints \
per-stage p50/p99/max latency, capture-to-consumer latency, throughput and drops. Writes a few \
colourised disparity and occlusion PNGs beside their left input frames into --out. Build all \
binaries first: cargo build --release --bins && target/release/gousm demo"
)]
pub struct Args {
    /// How long frames flow (after the runtime is up).
    #[arg(long, default_value_t = 20.0)]
    pub seconds: f64,
    /// Camera frame rate (Hz).
    #[arg(long, default_value_t = 10.0)]
    pub rate: f64,
    /// Frame size of the synthetic camera.
    #[arg(long, default_value_t = 1248)]
    pub width: u32,
    #[arg(long, default_value_t = 384)]
    pub height: u32,
    /// Where the snapshots, logs and statistics go.
    #[arg(long, default_value = "gousm-demo")]
    pub out: PathBuf,
    /// Snapshots to save (disparity, occlusion mask and left image each).
    #[arg(long, default_value_t = 3)]
    pub snapshots: usize,
    /// Network weights (default: the trained default weights embedded in the binary).
    #[arg(long)]
    pub weights: Option<PathBuf>,
    /// Arithmetic of the runtime's forward pass: int8 or f32 (default: the runtime's, int8).
    #[arg(long)]
    pub precision: Option<gousm_model::net::Precision>,
    // `gousm run`'s latency and thread options, passed on to it.
    #[command(flatten)]
    pub run: super::run::Tuning,
    /// Run the runtime with the stub model (no network): plumbing tests.
    #[arg(long, hide = true)]
    pub stub_model: bool,
    /// Seconds to wait for the runtime's first output (model loading, calibration).
    #[arg(long, default_value_t = 120.0)]
    pub startup_timeout: f64,
}

/// Child processes, stopped (SIGINT, then SIGKILL) when dropped.
struct Children(Vec<(String, Child)>);

impl Children {
    fn spawn(&mut self, name: &str, cmd: &mut Command, log: &Path) -> anyhow::Result<()> {
        let f =
            std::fs::File::create(log).with_context(|| format!("creating {}", log.display()))?;
        let f2 = f.try_clone()?;
        let child = cmd
            .stdin(Stdio::null())
            .stdout(Stdio::from(f))
            .stderr(Stdio::from(f2))
            .spawn()
            .with_context(|| format!("starting {name}"))?;
        self.0.push((name.to_string(), child));
        Ok(())
    }

    /// The first child that has exited, with its status.
    fn exited(&mut self) -> Option<(String, std::process::ExitStatus)> {
        self.0
            .iter_mut()
            .find_map(|(n, c)| c.try_wait().ok().flatten().map(|s| (n.clone(), s)))
    }

    fn pid(&self, name: &str) -> Option<u32> {
        self.0.iter().find(|(n, _)| n == name).map(|(_, c)| c.id())
    }

    /// SIGINT to `name`, wait up to `grace`, then SIGKILL. Returns its exit status.
    fn stop(&mut self, name: &str, grace: Duration) -> Option<std::process::ExitStatus> {
        let i = self.0.iter().position(|(n, _)| n == name)?;
        let (_, mut c) = self.0.remove(i);
        stop_child(&mut c, grace)
    }
}

fn stop_child(c: &mut Child, grace: Duration) -> Option<std::process::ExitStatus> {
    if let Ok(Some(s)) = c.try_wait() {
        return Some(s);
    }
    // SAFETY: kill(2) on our own child's pid.
    unsafe {
        libc::kill(c.id() as libc::pid_t, libc::SIGINT);
    }
    let t = Instant::now();
    while t.elapsed() < grace {
        if let Ok(Some(s)) = c.try_wait() {
            return Some(s);
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    let _ = c.kill();
    c.wait().ok()
}

impl Drop for Children {
    fn drop(&mut self) {
        for (_, c) in self.0.iter_mut().rev() {
            stop_child(c, Duration::from_secs(3));
        }
    }
}

fn sibling(name: &str) -> anyhow::Result<PathBuf> {
    let exe = std::env::current_exe().context("locating the gousm executable")?;
    let dir = exe
        .parent()
        .context("the gousm executable has no directory")?;
    let p = dir.join(name);
    if !p.is_file() {
        bail!(
            "{name} not found next to {} (build every binary first: cargo build --release --bins)",
            exe.display()
        );
    }
    Ok(p)
}

/// What the demo's own consumer saw.
#[derive(Default)]
struct Watch {
    received: AtomicU64,
    first_ns: AtomicU64,
    last_ns: AtomicU64,
}

struct Snapshot {
    frame_id: u64,
    width: usize,
    height: usize,
    left: Vec<u8>,
}

#[allow(clippy::too_many_arguments)]
fn watch_loop(
    prefix: String,
    out: PathBuf,
    snapshots: usize,
    snap_every: Duration,
    stop: Arc<AtomicBool>,
    watch: Arc<Watch>,
    e2e: Arc<std::sync::Mutex<LatencyRecorder>>,
    saved: Arc<std::sync::Mutex<Vec<String>>>,
) -> anyhow::Result<()> {
    let names = ServiceNames::new(&prefix)?;
    let (node, _) = create_node(&format!("gousm-demo-watch-{}", std::process::id()))?;
    let mut disp = DisparitySubscriber::new(&node, &names)?;
    let mut frames = FrameSubscriber::new(&node, &names)?;
    // The runtime takes a while to start; the processes' own logs report real outages.
    disp.set_watchdog(Duration::from_secs(3600));
    frames.set_watchdog(Duration::from_secs(3600));
    let mut pending: Option<Snapshot> = None;
    let mut range = None::<f32>;
    let mut next_snap = None::<Instant>;
    let mut done = 0usize;
    while !stop.load(Ordering::Acquire) {
        // Keep the frame subscriber drained; take a copy of the left image when a snapshot is due.
        if let Some(f) = frames.receive_latest()? {
            let due = next_snap.is_some_and(|t| Instant::now() >= t);
            if pending.is_none() && done < snapshots && due {
                let g = *f.geometry();
                let (w, h) = (g.width as usize, g.height as usize);
                let mut left = Vec::with_capacity(3 * w * h);
                for y in 0..h {
                    let row = f.left_row(y);
                    match g.pixel_format {
                        PixelFormat::Rgb8 => left.extend_from_slice(row),
                        PixelFormat::Gray8 => {
                            row.iter().for_each(|&v| left.extend_from_slice(&[v, v, v]))
                        }
                    }
                }
                pending = Some(Snapshot {
                    frame_id: f.frame_id(),
                    width: w,
                    height: h,
                    left,
                });
            }
        }
        match disp.wait_latest(Duration::from_millis(20))? {
            Wait::Sample(s) => {
                let now = now_ns();
                let h = *s.header();
                if watch.received.fetch_add(1, Ordering::AcqRel) == 0 {
                    watch.first_ns.store(now, Ordering::Release);
                    next_snap = Some(Instant::now() + snap_every / 2);
                }
                watch.last_ns.store(now, Ordering::Release);
                if let Ok(mut r) = e2e.lock() {
                    r.record_us(us_between(h.capture_time_ns, now));
                }
                let matches = pending
                    .as_ref()
                    .is_some_and(|p| p.frame_id == h.source_frame_id);
                let stale = pending
                    .as_ref()
                    .is_some_and(|p| h.source_frame_id > p.frame_id);
                if matches && let Some(p) = pending.take() {
                    let (w, hh) = (s.width(), s.height());
                    let mut d = vec![0.0f32; w * hh];
                    s.disparity_into(&mut d)?;
                    let disp_map =
                        gousm_model::Plane::from_vec(w, hh, d).context("disparity size")?;
                    let mask = gousm_model::Plane::from_vec(w, hh, s.mask().to_vec())
                        .context("mask size")?;
                    let base = out.join(format!("frame{:06}", p.frame_id));
                    let left = image::RgbImage::from_raw(p.width as u32, p.height as u32, p.left)
                        .context("left image size")?;
                    gousm_model::io::write_rgb(base.with_extension("left.png"), &left)?;
                    let max = *range.get_or_insert_with(|| snapshot_range(&disp_map.data));
                    gousm_model::io::write_color_png(
                        base.with_extension("disparity.png"),
                        &disp_map,
                        max,
                    )?;
                    gousm_model::io::write_mask_png(base.with_extension("occlusion.png"), &mask)?;
                    let overlay = gousm_model::io::colormap::occlusion_overlay(&left, &mask)?;
                    gousm_model::io::write_rgb(base.with_extension("overlay.png"), &overlay)?;
                    if let Ok(mut v) = saved.lock() {
                        v.push(format!(
                            "{}.{{left,disparity,occlusion,overlay}}.png (stage {}, colours over 0..{max} px)",
                            base.display(),
                            h.anytime_stage
                        ));
                    }
                    done += 1;
                    next_snap = Some(Instant::now() + snap_every);
                } else if stale {
                    pending = None; // the runtime dropped that frame: take the next one
                }
            }
            Wait::Timeout | Wait::Missing { .. } => {}
        }
    }
    Ok(())
}

fn positive(name: &str, v: f64) -> anyhow::Result<f64> {
    if !(v.is_finite() && v > 0.0) {
        bail!("--{name} {v}: must be a positive number");
    }
    Ok(v)
}

pub fn run(args: Args) -> anyhow::Result<()> {
    signals::install();
    let seconds = positive("seconds", args.seconds)?;
    let rate = positive("rate", args.rate)?;
    let startup = positive("startup-timeout", args.startup_timeout)?;
    // Checked here, so that a bad value is one line from the demo, not from its child.
    args.run
        .budget_ms
        .parse::<Budget>()
        .map_err(|e| anyhow::anyhow!("--budget-ms {e}"))?;
    if args.width < 16 || args.height < 16 {
        bail!(
            "--width/--height {}x{}: at least 16x16",
            args.width,
            args.height
        );
    }
    let camera = sibling("gousm-camera")?;
    let sink = sibling("gousm-sink")?;
    let gousm = std::env::current_exe().context("locating the gousm executable")?;
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("creating {}", args.out.display()))?;
    let out = args.out.canonicalize().unwrap_or(args.out.clone());
    let prefix = format!("gousm-demo-{}", std::process::id());

    // Model flags for `gousm run` (without any, it runs the embedded default weights).
    let mut model_flags: Vec<String> = Vec::new();
    if args.stub_model {
        model_flags.push("--stub-model".into());
    } else if let Some(w) = &args.weights {
        model_flags.extend(["--weights".into(), w.display().to_string()]);
    }
    if let Some(p) = args.precision.filter(|_| !args.stub_model) {
        let p = match p {
            gousm_model::net::Precision::F32 => "f32",
            gousm_model::net::Precision::Int8 => "int8",
        };
        model_flags.extend(["--precision".into(), p.into()]);
    }

    let run_stats = out.join("run-stats.json");
    let _ = std::fs::remove_file(&run_stats);
    let mut kids = Children(Vec::new());
    let mut run_cmd = Command::new(&gousm);
    run_cmd
        .arg("run")
        .args(["--service-prefix", &prefix])
        .args(["--stats-json", &run_stats.display().to_string()])
        .args(["--camera-timeout", &format!("{}", startup.max(30.0))])
        .args(args.run.flags())
        .args(&model_flags);
    kids.spawn("gousm run", &mut run_cmd, &out.join("run.log"))?;
    kids.spawn(
        "gousm-sink",
        Command::new(&sink).args(["--service-prefix", &prefix, "--quiet"]),
        &out.join("sink.log"),
    )?;

    let stop = Arc::new(AtomicBool::new(false));
    let watch = Arc::new(Watch::default());
    let e2e = Arc::new(std::sync::Mutex::new(LatencyRecorder::new(1 << 16)));
    let saved = Arc::new(std::sync::Mutex::new(Vec::new()));
    let snap_every = Duration::from_secs_f64(seconds / (args.snapshots.max(1) as f64 + 0.5));
    let watcher = {
        let (p, o, st, w, e, s) = (
            prefix.clone(),
            out.clone(),
            stop.clone(),
            watch.clone(),
            e2e.clone(),
            saved.clone(),
        );
        let n = args.snapshots;
        std::thread::spawn(move || watch_loop(p, o, n, snap_every, st, w, e, s))
    };

    kids.spawn(
        "gousm-camera",
        Command::new(&camera)
            .args(["--source", "synthetic", "--render-first"])
            .args(["--rate", &rate.to_string()])
            .args([
                "--width",
                &args.width.to_string(),
                "--height",
                &args.height.to_string(),
            ])
            .args(["--service-prefix", &prefix]),
        &out.join("camera.log"),
    )?;
    println!(
        "gousm demo: camera {}x{} at {rate} Hz -> gousm run -> gousm-sink (prefix {prefix}); logs in {}",
        args.width,
        args.height,
        out.display()
    );

    // Wait for the runtime's first output, then let it run for `seconds`.
    let camera_pid = kids.pid("gousm-camera");
    let mut camera_cpu_start = None;
    let t0 = Instant::now();
    let mut flowing_since: Option<Instant> = None;
    let mut failure = None;
    loop {
        std::thread::sleep(Duration::from_millis(50));
        signals::install();
        if signals::requested() {
            println!("gousm demo: interrupted, stopping the processes");
            break;
        }
        if let Some((name, status)) = kids.exited() {
            failure = Some(format!(
                "{name} exited early ({status}); see its log in {}",
                out.display()
            ));
            break;
        }
        if flowing_since.is_none() && watch.received.load(Ordering::Acquire) > 0 {
            flowing_since = Some(Instant::now());
            camera_cpu_start = camera_pid.and_then(cpu_seconds_of);
            println!(
                "gousm demo: disparity flowing after {:.1} s; running {seconds} s",
                t0.elapsed().as_secs_f64()
            );
        }
        match flowing_since {
            Some(t) if t.elapsed().as_secs_f64() >= seconds => break,
            None if t0.elapsed().as_secs_f64() > startup => {
                failure = Some(format!(
                    "no disparity from gousm run within {startup} s; see {}",
                    out.join("run.log").display()
                ));
                break;
            }
            _ => {}
        }
    }
    let flow_s = flowing_since.map_or(0.0, |t| t.elapsed().as_secs_f64());
    // The camera's own CPU use while frames flowed (cores): what the runtime had to share.
    let camera_cores = match (camera_cpu_start, camera_pid.and_then(cpu_seconds_of)) {
        (Some(a), Some(b)) if flow_s > 0.0 => Some((b - a) / flow_s),
        _ => None,
    };
    kids.stop("gousm-camera", Duration::from_secs(3));
    let run_status = kids.stop("gousm run", Duration::from_secs(15));
    kids.stop("gousm-sink", Duration::from_secs(3));
    stop.store(true, Ordering::Release);
    if let Ok(Err(e)) = watcher.join() {
        eprintln!("gousm demo: the demo's own consumer failed: {e:#}");
    }
    if let Some(f) = failure {
        // The runtime's last status lines usually say why (e.g. every frame dropped because not
        // even the coarsest stage fits --budget-ms).
        let tail = std::fs::read_to_string(out.join("run.log"))
            .map(|l| {
                let v: Vec<&str> = l.lines().collect();
                v[v.len().saturating_sub(3)..].join(" | ")
            })
            .unwrap_or_default();
        bail!("{f}; gousm run's last words: {tail}");
    }
    if run_status.is_some_and(|s| !s.success()) && !signals::requested() {
        eprintln!(
            "gousm demo: gousm run exited with {run_status:?}; see {}",
            out.join("run.log").display()
        );
    }
    print_table(&run_stats, &e2e, &watch, flow_s, &saved)?;
    match camera_cores {
        Some(c) => println!(
            "camera (gousm-camera, synthetic drive rendered up front): {:.1} % of one core while frames flowed",
            100.0 * c
        ),
        None => println!("camera CPU: not measured (its /proc entry was not readable)"),
    }
    if let Ok(log) = std::fs::read_to_string(out.join("sink.log")) {
        let lines: Vec<&str> = log.lines().filter(|l| !l.trim().is_empty()).collect();
        if lines.iter().any(|l| l.contains("p50")) {
            println!("\ngousm-sink's own summary (capture -> sink):");
            for l in &lines[lines.len().saturating_sub(6)..] {
                println!("  {l}");
            }
        }
    }
    Ok(())
}

fn print_table(
    run_stats: &Path,
    e2e: &std::sync::Mutex<LatencyRecorder>,
    watch: &Watch,
    flow_s: f64,
    saved: &std::sync::Mutex<Vec<String>>,
) -> anyhow::Result<()> {
    let s = std::fs::read_to_string(run_stats)
        .with_context(|| format!("reading the runtime's statistics {}", run_stats.display()))?;
    let j: serde_json::Value =
        serde_json::from_str(&s).with_context(|| format!("parsing {}", run_stats.display()))?;
    let mut rows: Vec<(String, Summary)> = Vec::new();
    if let Some(stages) = j["stages"].as_object() {
        for (k, v) in stages {
            if let Ok(sum) = serde_json::from_value::<Summary>(v.clone())
                && sum.n > 0
            {
                rows.push((k.clone(), sum));
            }
        }
    }
    let order = |k: &str| {
        [
            "capture->receive",
            "receive",
            "queue",
            "forward",
            "post",
            "occlusion",
            "GOAPP",
            "publish",
            "end to end",
        ]
        .iter()
        .position(|p| k.starts_with(p))
        .unwrap_or(99)
    };
    rows.sort_by_key(|(k, _)| order(k));
    let e2e = e2e.lock().map(|r| r.summary()).unwrap_or_default();
    rows.push(("capture -> consumer (demo, another process)".into(), e2e));
    println!("\n{}", gousm_runtime::stats::markdown_table(&rows));
    let c = &j["counters"];
    let n = watch.received.load(Ordering::Acquire);
    let span = us_between(
        watch.first_ns.load(Ordering::Acquire),
        watch.last_ns.load(Ordering::Acquire),
    ) as f64
        / 1e6;
    println!(
        "throughput: {:.2} Hz published by gousm run ({} frames), {:.2} Hz at the demo's consumer over {:.1} s",
        j["throughput_hz"].as_f64().unwrap_or(0.0),
        c["published"],
        if span > 0.0 {
            (n.saturating_sub(1)) as f64 / span
        } else {
            0.0
        },
        flow_s
    );
    let rejected =
        serde_json::from_value::<gousm_runtime::pipeline::Rejected>(c["rejected"].clone())
            .unwrap_or_default();
    println!(
        "drops: superseded {} (newest frame wins), deadline {}, skipped at source {}, lost upstream {}, errors {}, rejected malformed {} ({})",
        c["dropped_superseded"],
        c["dropped_deadline"],
        c["skipped_at_source"],
        c["lost_upstream"],
        c["dropped_error"],
        rejected.total(),
        rejected.counts()
    );
    println!(
        "anytime stages used: {} | runtime CPU {:.2} cores | GOAPP p99/p50 {:.2}",
        c["per_stage"],
        j["cpu_cores"].as_f64().unwrap_or(0.0),
        j["goapp_p99_over_p50"].as_f64().unwrap_or(0.0)
    );
    if let Some(t) = j["forward_threads"].as_object().filter(|t| !t.is_empty()) {
        let used: Vec<String> = t.iter().rev().map(|(n, k)| format!("{n} x {k}")).collect();
        println!(
            "forward threads (tuned): {} passes, {} changes",
            used.join(", "),
            j["thread_changes"]
        );
    }
    if let Ok(v) = saved.lock() {
        for s in v.iter() {
            println!("snapshot: {s}");
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn snapshot_range_is_the_rounded_99th_percentile_within_bounds() {
        // 1000 values 0.1 .. 100.0 px and no-value zeros: the 99th percentile of the valid ones
        // is the 990th value, 99.0 px, rounded up to 112.
        let mut d: Vec<f32> = (1..=1000).map(|i| i as f32 * 0.1).collect();
        d.extend([0.0; 500]);
        assert_eq!(snapshot_range(&d), 112.0);
        // A near-empty scene keeps the smallest scale, a very near one the presets' largest.
        assert_eq!(snapshot_range(&[1.0, 2.0, 0.0]), 16.0);
        assert_eq!(snapshot_range(&[500.0; 10]), SNAPSHOT_MAX_DISP);
        // Nothing valid (sky, NaN): the presets' scale.
        assert_eq!(snapshot_range(&[0.0, f32::NAN, -1.0]), SNAPSHOT_MAX_DISP);
    }
}
