//! `gousm-sink`: subscribes to the disparity service, prints per-frame latency (capture time to
//! receipt, both CLOCK_MONOTONIC), drops and a p50/p99/max summary, and can save colourised
//! disparity PNGs (`gousm_geom::io::write_color_png`).

use std::path::PathBuf;

use anyhow::Context;
use clap::Parser;
use gousm_geom::DisparityMap;
use gousm_ipc::stats::summarize;
use gousm_ipc::tool::{self, WaitArgs};
use gousm_ipc::{
    DisparitySample, DisparitySubscriber, ReceiveStats, ServiceNames, checksum, create_node,
    monotonic_ns, stage,
};

#[derive(Parser, Debug)]
#[command(
    name = "gousm-sink",
    about = "Receive disparity (zero-copy, iceoryx2): per-frame latency, drops, p50/p99/max",
    long_about = "Subscribes to {prefix}/gousm/v1/disparity. Per frame it prints the source frame id, \
                  the latency from the camera's capture time to receipt, the anytime stage and the \
                  running drop count; at the end a summary with p50/p99/max latency."
)]
struct Args {
    /// Stop after N disparity frames (0 = until Ctrl-C).
    #[arg(long, default_value_t = 0)]
    frames: u64,
    /// Stop once a frame from this source frame id (or later) has arrived.
    #[arg(long)]
    until_id: Option<u64>,
    /// Save disparity pictures here (disp_ID.png: magma colour map over 0..--max-disp px, legend
    /// below).
    #[arg(long)]
    save: Option<PathBuf>,
    /// Disparity at the near (bright) end of the colour scale when saving; the range is fixed so
    /// that one colour means one disparity in every picture (default: the presets' max_disp).
    #[arg(long, default_value_t = 192.0)]
    max_disp: f32,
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
    map: DisparityMap,
    done: bool,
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
        if let Some(dir) = &self.args.save {
            let (w, ht) = (s.width(), s.height());
            if self.map.width != w || self.map.height != ht {
                self.map = DisparityMap::new(w, ht);
            }
            s.disparity_into(&mut self.map.data)?;
            let path = dir.join(format!("disp_{:06}.png", h.source_frame_id));
            gousm_geom::io::write_color_png(&path, &self.map, self.args.max_disp)
                .with_context(|| format!("writing {}", path.display()))?;
        }
        if (self.args.frames > 0 && self.received >= self.args.frames)
            || self.args.until_id.is_some_and(|u| h.source_frame_id >= u)
        {
            self.done = true;
        }
        Ok(())
    }
}

fn main() {
    if let Err(e) = run(Args::parse()) {
        eprintln!("gousm-sink: {e:#}");
        std::process::exit(1);
    }
}

fn run(args: Args) -> anyhow::Result<()> {
    let names = ServiceNames::new(&args.service_prefix)
        .with_context(|| format!("--service-prefix {:?}", args.service_prefix))?;
    let plan = args.wait.plan().map_err(anyhow::Error::msg)?;
    if let Some(dir) = &args.save {
        std::fs::create_dir_all(dir).with_context(|| format!("--save {}", dir.display()))?;
    }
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
        map: DisparityMap::new(0, 0),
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
