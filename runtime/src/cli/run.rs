//! `gousm run`: the on-vehicle runtime. Stereo frames in over iceoryx2, disparity (f16),
//! occlusion mask, confidence (u8) and depth out, through the staged pipeline of
//! `gousm_runtime::pipeline`.

use std::path::PathBuf;
use std::time::{Duration, Instant};

use anyhow::{Context, bail};
use gousm_runtime::affinity::CoreLayout;
use gousm_runtime::deadline::Budget;
use gousm_runtime::ipc_io::{IpcFrameSource, ipc_ends};
use gousm_runtime::model::ModelChoice;
use gousm_runtime::pipeline::{Pipeline, PipelineConfig};
use gousm_runtime::post::{GousmRefine, NoRefine, Refine};
use gousm_runtime::signals;

#[derive(clap::Args, Debug, Clone)]
#[command(
    about = "The on-vehicle runtime: frames from gousm-camera in, disparity/occlusion/confidence/depth out",
    long_about = "Subscribes to the stereo frame service, runs receive (straight into the network's \
input) -> forward -> occlusion mask + GOAPP -> publish as pipelined threads, and publishes f16 disparity, the occlusion \
mask, the per-pixel confidence (8 bits, 255 = most confident; lowered on occluded pixels) and depth \
in metres on the disparity service. Stops on Ctrl-C / SIGTERM, after --frames or \
--seconds, and prints per-stage latency. Without --weights it runs the trained default weights \
compiled into the binary (or the file $GOUSM_WEIGHTS)."
)]
pub struct Args {
    /// Network weights (safetensors; the config beside it names the preset). Default: the
    /// trained default weights embedded in the binary, or the file $GOUSM_WEIGHTS when set.
    #[arg(long)]
    pub weights: Option<PathBuf>,
    /// Run with random (untrained) weights: for timing and plumbing only.
    #[arg(long, conflicts_with = "weights")]
    pub random_weights: bool,
    /// Network preset for --random-weights (and for weights without a config beside them).
    #[arg(long, default_value = "edge",
          value_parser = clap::builder::PossibleValuesParser::new(gousm_model::net::GousmConfig::PRESETS))]
    pub preset: String,
    /// Arithmetic of the forward pass: int8 (post-training quantised; uses
    /// `W.int8.safetensors` beside the weights when present, else calibrates on synthetic pairs
    /// of the stream's size at start-up) or f32.
    #[arg(long, default_value = "int8")]
    pub precision: gousm_model::net::Precision,
    /// No network at all: a stub with a constant disparity and a confidence ramp along each row
    /// (tests of the process plumbing).
    #[arg(long, hide = true, conflicts_with_all = ["weights", "random_weights"])]
    pub stub_model: bool,
    /// Service name prefix (the camera and the consumers must use the same one).
    #[arg(long, default_value = "")]
    pub service_prefix: String,
    #[command(flatten)]
    pub tuning: Tuning,
    /// Highest anytime stage (0: 1/8, 1: 1/4, 2: 1/2, 3: full resolution).
    #[arg(long, default_value_t = 3)]
    pub max_stage: usize,
    /// GOAPP neighbours N (paper default 10); 0 disables occlusion mask and GOAPP.
    #[arg(long, default_value_t = 10)]
    pub neighbours: usize,
    /// Watchdog: exit with an error when no frame arrives for this many seconds.
    #[arg(long, default_value_t = 10.0)]
    pub camera_timeout: f64,
    /// Stop after this many frames were published or dropped.
    #[arg(long)]
    pub frames: Option<u64>,
    /// Stop after this many seconds.
    #[arg(long)]
    pub seconds: Option<f64>,
    /// Wake-up mode for the frame subscriber: event (sleep) or poll (spin, burns a core).
    #[arg(long, default_value = "event")]
    pub wake: String,
    /// Write the final statistics here as JSON.
    #[arg(long)]
    pub stats_json: Option<PathBuf>,
    /// Print nothing but errors and the final table.
    #[arg(long)]
    pub quiet: bool,
}

/// The latency and thread options of `gousm run`, which `gousm demo` takes too and passes on.
#[derive(clap::Args, Debug, Clone)]
pub struct Tuning {
    /// Capture-to-publish latency budget: the forward pass stops at the last anytime stage that
    /// fits. `camera` (default): the camera's measured period, soft (when nothing fits, stage 0
    /// runs: the frame rate holds, the resolution gives); MS: a hard budget in milliseconds
    /// (frames that cannot make it are dropped); `none`: always --max-stage.
    #[arg(long, value_name = "camera|none|MS", default_value = "camera")]
    pub budget_ms: String,
    /// Thread layout on the cores (see `gousm_runtime::affinity`).
    #[arg(long, value_enum, default_value = "shared")]
    pub layout: CoreLayout,
    /// Tune the int8 network's thread count at run time: fewer threads while the passes run
    /// slower than calibrated and fewer measure faster (another process on a core), back when
    /// they no longer do (`gousm_runtime::threads`). Off by default: on the 2-core machines
    /// measured so far it gained nothing beyond the noise and its trials cost p99.
    #[arg(long)]
    pub adapt_threads: bool,
    /// Threads of the occlusion mask + GOAPP: 1 (the calling thread), or 2 (two bands of rows
    /// at once, the second on the forward pass's pool, idle between passes).
    #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u8).range(1..=2))]
    pub post_threads: u8,
}

impl Tuning {
    /// These options as `gousm run` flags.
    pub fn flags(&self) -> Vec<String> {
        let layout = match self.layout {
            CoreLayout::Shared => "shared",
            CoreLayout::LightOnCore1 => "light-on-core1",
            CoreLayout::Split => "split",
        };
        let mut f: Vec<String> = ["--layout", layout, "--budget-ms", &self.budget_ms]
            .map(String::from)
            .into();
        if self.adapt_threads {
            f.push("--adapt-threads".into());
        }
        f.extend(["--post-threads".into(), self.post_threads.to_string()]);
        f
    }
}

fn positive(name: &str, v: f64) -> anyhow::Result<f64> {
    if !(v.is_finite() && v > 0.0) {
        bail!("--{name} {v}: must be a positive number");
    }
    Ok(v)
}

pub fn run(args: Args) -> anyhow::Result<()> {
    // Before any other thread exists: candle reads its thread count once, on first use.
    // SAFETY: single-threaded at this point (clap parsing only).
    unsafe { args.tuning.layout.export_candle_threads() };
    // Keep the forward pass's multi-megabyte activations in the process between frames instead
    // of page-faulting them in again every frame (measured: both precisions get faster).
    gousm_model::quant::tune_allocator();
    signals::install();
    let camera_timeout = Duration::from_secs_f64(positive("camera-timeout", args.camera_timeout)?);
    let budget: Budget = args
        .tuning
        .budget_ms
        .parse()
        .map_err(|e| anyhow::anyhow!("--budget-ms {e}"))?;
    let seconds = args.seconds.map(|s| positive("seconds", s)).transpose()?;
    if args.max_stage > 3 {
        bail!(
            "--max-stage {}: the network has stages 0..=3",
            args.max_stage
        );
    }
    let wake: gousm_ipc::WakeMode = args
        .wake
        .parse()
        .map_err(|e: String| anyhow::anyhow!("--wake: {e}"))?;

    let choice = ModelChoice::from_flags(
        args.weights.clone(),
        args.random_weights,
        &args.preset,
        args.stub_model,
        args.precision,
    )?;
    let log = |msg: String| {
        if !args.quiet {
            eprintln!("gousm run: {msg}");
        }
    };

    // Learn the stream's size from the first frame, then size everything for it.
    let prefix = args.service_prefix.clone();
    let mut probe = IpcFrameSource::new(
        &prefix,
        &format!("gousm-run-probe-{}", std::process::id()),
        wake,
    )
    .context("opening the stereo frame service")?;
    log(format!(
        "waiting for frames on {} ...",
        gousm_runtime::pipeline::FrameSource::name(&probe)
    ));
    let mut first = None;
    let t0 = Instant::now();
    while first.is_none() && t0.elapsed() < camera_timeout && !signals::requested() {
        first = probe.probe(Duration::from_millis(200))?;
        signals::install();
    }
    if signals::requested() {
        log("interrupted before the first frame".into());
        return Ok(());
    }
    let Some((format, focal, baseline)) = first else {
        bail!(
            "no camera: no frame on {} within {:.1} s (is gousm-camera running with --service-prefix {:?}?)",
            gousm_runtime::pipeline::FrameSource::name(&probe),
            camera_timeout.as_secs_f64(),
            prefix
        );
    };
    drop(probe);
    log(format!(
        "stream {}x{} (focal {focal} px, baseline {baseline} m)",
        format.width, format.height
    ));

    let model = choice.load(format).context("loading the network")?;
    log(format!("model: {}", model.describe()));
    let refine: Box<dyn Refine> = if args.neighbours == 0 {
        Box::new(NoRefine)
    } else {
        Box::new(
            GousmRefine::new(format.width, Default::default(), args.neighbours)
                .banded(args.tuning.post_threads == 2),
        )
    };

    let mut cfg = PipelineConfig::new(format);
    cfg.budget = budget;
    cfg.max_stage = args.max_stage;
    cfg.layout = args.tuning.layout;
    cfg.adapt_threads = args.tuning.adapt_threads;
    cfg.camera_timeout = Some(camera_timeout);
    let pid = std::process::id();
    let (source, sink) = ipc_ends(
        &prefix,
        format!("gousm-run-rx-{pid}"),
        format!("gousm-run-tx-{pid}"),
        wake,
        format,
    );
    let pipeline =
        Pipeline::start(cfg, model, refine, source, sink).context("starting the pipeline")?;
    log(format!(
        "running (layout {:?}, budget {}, calibrated forward ms per stage {:?})",
        args.tuning.layout,
        match budget {
            Budget::Fixed(us) => format!("{:.1} ms", us as f64 / 1e3),
            Budget::CameraPeriod => "the camera period".into(),
            Budget::None => "none".into(),
        },
        pipeline.calib_us().map(|v| (v / 100.0).round() / 10.0)
    ));

    let started = Instant::now();
    let mut last_log = Instant::now();
    loop {
        std::thread::sleep(Duration::from_millis(50));
        signals::install();
        let c = pipeline.counters();
        if signals::requested() || pipeline.stopping() {
            break;
        }
        if args.frames.is_some_and(|n| c.accounted() >= n) {
            break;
        }
        if seconds.is_some_and(|s| started.elapsed().as_secs_f64() >= s) {
            break;
        }
        if last_log.elapsed() >= Duration::from_secs(5) {
            last_log = Instant::now();
            log(format!(
                "published {} dropped {} (superseded {}, deadline {}) stages {:?}",
                c.published,
                c.dropped_total(),
                c.dropped_superseded + c.skipped_at_source,
                c.dropped_deadline,
                c.per_stage
            ));
        }
    }
    let report = pipeline.stop();
    println!("{}", report.markdown());
    if let Some(p) = &args.stats_json {
        let mut j = report.to_json();
        j["format"] = serde_json::json!({"width": format.width, "height": format.height});
        j["rss_bytes"] = serde_json::json!(gousm_runtime::clock::rss_bytes());
        std::fs::write(p, serde_json::to_string_pretty(&j)?)
            .with_context(|| format!("writing {}", p.display()))?;
    }
    if let Some(e) = report.error {
        bail!("{e}");
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::Parser;

    #[derive(clap::Parser)]
    struct RunFlags {
        #[command(flatten)]
        tuning: Tuning,
    }

    #[test]
    fn tuning_flags_parse_back_to_the_same_options() {
        // What `gousm demo` passes on is what `gousm run` then reads.
        for (layout, adapt_threads, post_threads, budget_ms) in [
            (CoreLayout::Shared, false, 1, "camera"),
            (CoreLayout::LightOnCore1, true, 2, "none"),
            (CoreLayout::Split, false, 2, "12.5"),
        ] {
            let t = Tuning {
                budget_ms: budget_ms.into(),
                layout,
                adapt_threads,
                post_threads,
            };
            let args = std::iter::once("gousm-run".to_string()).chain(t.flags());
            let back = RunFlags::try_parse_from(args).unwrap().tuning;
            assert_eq!(format!("{back:?}"), format!("{t:?}"));
        }
    }
}
