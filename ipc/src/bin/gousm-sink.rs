//! `gousm-sink`: subscribes to the disparity service, prints per-frame latency (capture time to
//! receipt, both CLOCK_MONOTONIC), drops and a p50/p99/max summary, and with `--save DIR` writes
//! per frame:
//! - `disp_ID.png`: the colourised disparity (`gousm_geom::io::write_color_png`);
//! - `conf_ID.png`: the confidence as an 8-bit grey PNG, 255 = most confident;
//! - `cloud_ID.ply`: binary little-endian PLY (`gousm_geom::io::ply`): x, y, z in metres in the
//!   left camera frame from the disparity and the header's focal length, baseline and principal
//!   point, coloured like `disp_ID.png`; pixels nearer than `--max-depth`, and with
//!   `--min-confidence X` only those whose confidence (`byte / 255`) is at least X.
//!
//! The confidence picture and the cloud are written for samples that carry a confidence
//! (`gousm run`'s do): a publisher without one (a test stand-in) gets the disparity picture
//! alone, so that `--min-confidence` never silently keeps every point. A sample whose intrinsics
//! cannot back-project (focal length or baseline not positive) gets no cloud, said once.

use std::path::{Path, PathBuf};

use anyhow::{Context, bail};
use clap::Parser;
use gousm_geom::DisparityMap;
use gousm_geom::io::colormap::{DisparityRange, colorize};
use gousm_geom::io::ply::{self, CloudPoint, StereoRig};
use gousm_ipc::stats::summarize;
use gousm_ipc::tool::{self, WaitArgs};
use gousm_ipc::{
    DisparityHeader, DisparitySample, DisparitySubscriber, ReceiveStats, checksum, create_node,
    monotonic_ns, stage,
};

#[derive(Parser, Debug)]
#[command(
    name = "gousm-sink",
    about = "Receive disparity (zero-copy, iceoryx2): per-frame latency, drops, p50/p99/max",
    long_about = "Subscribes to {prefix}/gousm/v2/disparity. Per frame it prints the source frame id, \
                  the latency from the camera's capture time to receipt, the anytime stage and the \
                  running drop count; at the end a summary with p50/p99/max latency. With --save \
                  it writes each frame's disparity picture and, for samples with a confidence, \
                  the confidence (8-bit PNG) and a point cloud (binary PLY)."
)]
struct Args {
    /// Stop after N disparity frames (0 = until Ctrl-C).
    #[arg(long, default_value_t = 0)]
    frames: u64,
    /// Stop once a frame from this source frame id (or later) has arrived.
    #[arg(long)]
    until_id: Option<u64>,
    /// Save per frame here: disp_ID.png (magma colour map over 0..--max-disp px, legend below);
    /// for samples with a confidence also conf_ID.png (8-bit grey, 255 = most confident) and
    /// cloud_ID.ply (binary little-endian PLY, metres, left camera frame, disparity colours).
    #[arg(long)]
    save: Option<PathBuf>,
    /// Disparity at the near (bright) end of the colour scale when saving; the range is fixed so
    /// that one colour means one disparity in every picture (default: the presets' max_disp).
    #[arg(long, default_value_t = 192.0)]
    max_disp: f32,
    /// Leave the points whose confidence (0..1) is below this out of the saved clouds.
    #[arg(long, default_value_t = 0.0)]
    min_confidence: f32,
    /// Leave the points farther than this (metres) out of the saved clouds: the tiniest
    /// disparities put points kilometres away.
    #[arg(long, default_value_t = 100.0)]
    max_depth: f32,
    #[arg(long, default_value = "")]
    service_prefix: String,
    #[command(flatten)]
    wait: WaitArgs,
    /// Only print the summary.
    #[arg(long)]
    quiet: bool,
}

struct Sink {
    args: Args,
    latencies_ns: Vec<u64>,
    received: u64,
    saver: Option<Saver>,
    done: bool,
}

/// What `--save` writes, with the buffers it reuses from frame to frame.
struct Saver {
    dir: PathBuf,
    range: DisparityRange,
    max_disp: f32,
    min_confidence: f32,
    max_depth: f32,
    map: DisparityMap,
    points: Vec<CloudPoint>,
    said_no_cloud: bool,
}

impl Sink {
    fn handle(&mut self, s: DisparitySample, stats: &ReceiveStats) -> anyhow::Result<()> {
        let now = monotonic_ns();
        let h = *s.header();
        let latency = now.saturating_sub(h.capture_time_ns);
        self.latencies_ns.push(latency);
        self.received += 1;
        if !self.args.quiet {
            let published = h.stage_done_ns[stage::PUBLISHED];
            let proc_ms = if published > 0 {
                published.saturating_sub(h.capture_time_ns) as f64 / 1e6
            } else {
                f64::NAN
            };
            let payload = s.payload();
            println!(
                "frame {} stage {} latency_ms {:.3} to_publish_ms {:.3} dropped {} rejected {} disp={:016x}",
                h.source_frame_id,
                h.anytime_stage,
                latency as f64 / 1e6,
                proc_ms,
                stats.dropped(),
                stats.rejected,
                checksum(&payload[..2 * s.layout().pixels])
            );
        }
        if let Some(saver) = &mut self.saver {
            saver.save(&s)?;
        }
        if (self.args.frames > 0 && self.received >= self.args.frames)
            || self.args.until_id.is_some_and(|u| h.source_frame_id >= u)
        {
            self.done = true;
        }
        Ok(())
    }
}

impl Saver {
    /// Checks the saving flags (one line naming the flag at fault) and creates `dir`.
    fn new(dir: &Path, args: &Args) -> anyhow::Result<Self> {
        if !(0.0..=1.0).contains(&args.min_confidence) {
            bail!(
                "--min-confidence {}: must be between 0 and 1",
                args.min_confidence
            );
        }
        if args.max_depth.is_nan() || args.max_depth <= 0.0 {
            bail!("--max-depth {}: must be > 0 metres", args.max_depth);
        }
        let range = DisparityRange::up_to(args.max_disp)
            .with_context(|| format!("--max-disp {}", args.max_disp))?;
        std::fs::create_dir_all(dir).with_context(|| format!("--save {}", dir.display()))?;
        Ok(Self {
            dir: dir.to_path_buf(),
            range,
            max_disp: args.max_disp,
            min_confidence: args.min_confidence,
            max_depth: args.max_depth,
            map: DisparityMap::new(0, 0),
            points: Vec::new(),
            said_no_cloud: false,
        })
    }

    fn path(&self, what: &str, id: u64, ext: &str) -> PathBuf {
        self.dir.join(format!("{what}_{id:06}.{ext}"))
    }

    fn save(&mut self, s: &DisparitySample) -> anyhow::Result<()> {
        let h = *s.header();
        let (w, ht) = (s.width(), s.height());
        if self.map.width != w || self.map.height != ht {
            self.map = DisparityMap::new(w, ht);
        }
        s.disparity_into(&mut self.map.data)?;
        let path = self.path("disp", h.source_frame_id, "png");
        gousm_geom::io::write_color_png(&path, &self.map, self.max_disp)
            .with_context(|| format!("writing {}", path.display()))?;
        let Some(conf) = s.confidence() else {
            return Ok(());
        };
        let path = self.path("conf", h.source_frame_id, "png");
        image::GrayImage::from_raw(w as u32, ht as u32, conf.to_vec())
            .context("confidence section shorter than the frame")?
            .save(&path)
            .with_context(|| format!("writing {}", path.display()))?;
        self.save_cloud(&h, conf)
    }

    /// The cloud of the disparity in `self.map`, filtered by `conf`.
    fn save_cloud(&mut self, h: &DisparityHeader, conf: &[u8]) -> anyhow::Result<()> {
        let rig = StereoRig {
            focal_px: h.focal_px,
            baseline_m: h.baseline_m,
            cx: h.cx,
            cy: h.cy,
        };
        if let Err(e) = rig.validate() {
            if !self.said_no_cloud {
                eprintln!(
                    "gousm-sink: frame {}: no point cloud: {e}",
                    h.source_frame_id
                );
                self.said_no_cloud = true;
            }
            return Ok(());
        }
        let colour = colorize(&self.map, &self.range);
        let (w, min) = (self.map.width, self.min_confidence);
        ply::cloud_into(
            &self.map,
            &colour,
            &rig,
            self.max_depth,
            |u, v| f32::from(conf[v * w + u]) / 255.0 >= min,
            &mut self.points,
        )?;
        let path = self.path("cloud", h.source_frame_id, "ply");
        ply::write_ply(&path, &self.points).with_context(|| format!("writing {}", path.display()))
    }
}

fn main() {
    tool::exit_on_error("gousm-sink", run(Args::parse()));
}

fn run(args: Args) -> anyhow::Result<()> {
    let (names, plan) = tool::checked_flags(&args.service_prefix, &args.wait)?;
    let saver = match &args.save {
        Some(dir) => Some(Saver::new(dir, &args)?),
        None => None,
    };
    let (node, _) = create_node("gousm-sink")?;
    let mut sub = DisparitySubscriber::new(&node, &names)?;
    tool::configure(&mut sub, &plan);
    eprintln!("gousm-sink: ready on {}", names.disparity.as_str());
    println!("ready");
    let cap = args.frames.min(1 << 20) as usize;
    let mut sink = Sink {
        args,
        latencies_ns: Vec::with_capacity(cap),
        received: 0,
        saver,
        done: false,
    };
    let result = tool::receive_loop(
        &node,
        &mut sub,
        &plan,
        |s, stats| {
            sink.handle(s, stats)?;
            Ok(!sink.done)
        },
        |since| {
            anyhow::anyhow!(
                "no disparity for {:.1} s on {} (publisher missing?)",
                since.as_secs_f64(),
                names.disparity.as_str()
            )
        },
    );
    let st = sub.stats();
    let sm = summarize(&mut sink.latencies_ns);
    println!(
        "summary frames={} dropped={} rejected={} restarts={} first={} last={} latency_ms p50={:.3} p99={:.3} max={:.3}",
        sink.received,
        st.dropped(),
        st.rejected,
        st.restarts,
        st.first_seq.map_or(-1, |v| v as i64),
        st.last_seq.map_or(-1, |v| v as i64),
        sm.p50 as f64 / 1e6,
        sm.p99 as f64 / 1e6,
        sm.max as f64 / 1e6
    );
    result
}
