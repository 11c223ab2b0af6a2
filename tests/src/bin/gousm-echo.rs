//! `gousm-echo`: a stand-in for the runtime in the process tests. Subscribes to stereo frames,
//! checks them (checksums, optionally the camera's test pattern), and publishes a dummy
//! disparity per frame (green channel / 4 as disparity, red > 127 as the mask), so the whole
//! camera -> frames -> disparity -> sink path runs end to end without the network.

use clap::Parser;
use gousm_ipc::source::pattern_fill;
use gousm_ipc::tool::{self, WaitArgs};
use gousm_ipc::{
    DisparityMeta, DisparityPublisher, FrameSubscriber, ReceiveStats, ServiceNames, StereoFrame,
    checksum, create_node, monotonic_ns, stage,
};
use half::f16;
use half::slice::HalfFloatSliceExt;

#[derive(Parser, Debug)]
#[command(
    name = "gousm-echo",
    about = "Test stand-in for the runtime: frames in, dummy disparity out"
)]
struct Args {
    #[arg(long, default_value = "")]
    service_prefix: String,
    /// Stop after receiving N frames (0 = no limit).
    #[arg(long, default_value_t = 0)]
    frames: u64,
    /// Stop once a frame with this id (or larger) has been received.
    #[arg(long)]
    until_id: Option<u64>,
    #[command(flatten)]
    wait: WaitArgs,
    /// Check every frame against the camera's `--source pattern --seed SEED`.
    #[arg(long)]
    verify_pattern: Option<u64>,
    /// Print one line per frame: `recv id=ID left=CHECKSUM right=CHECKSUM disp=CHECKSUM`.
    #[arg(long)]
    print: bool,
    /// Publish depth as well.
    #[arg(long)]
    with_depth: bool,
    /// Do not publish disparity.
    #[arg(long)]
    no_publish: bool,
}

struct Echo {
    args: Args,
    out: Option<DisparityPublisher>,
    disp: Vec<f32>,
    mask: Vec<u8>,
    bits: Vec<f16>,
    left_tmp: Vec<u8>,
    right_tmp: Vec<u8>,
    received: u64,
    bad_content: u64,
    done: bool,
}

impl Echo {
    fn handle(
        &mut self,
        node: &iceoryx2::prelude::Node<iceoryx2::prelude::ipc::Service>,
        names: &ServiceNames,
        f: StereoFrame,
    ) -> anyhow::Result<()> {
        let received_ns = monotonic_ns();
        let h = *f.header();
        let g = *f.geometry();
        let n = g.width as usize * g.height as usize;
        self.received += 1;
        let (cl, cr) = (checksum(f.left()), checksum(f.right()));
        if let Some(seed) = self.args.verify_pattern {
            self.left_tmp.resize(f.left().len(), 0);
            self.right_tmp.resize(f.right().len(), 0);
            pattern_fill(seed, h.frame_id, &mut self.left_tmp, &mut self.right_tmp);
            if self.left_tmp != f.left() || self.right_tmp != f.right() {
                self.bad_content += 1;
                eprintln!(
                    "gousm-echo: frame {} does not match the test pattern",
                    h.frame_id
                );
            }
        }
        let mut disp_sum = 0;
        if !self.args.no_publish {
            let resize = self.out.as_ref().is_none_or(|p| p.layout().pixels != n);
            if resize {
                self.out = None; // release the old publisher first
                self.out = Some(DisparityPublisher::new(
                    node,
                    names,
                    g.width,
                    g.height,
                    self.args.with_depth,
                )?);
                self.disp.resize(n, 0.0);
                self.mask.resize(n, 0);
                self.bits.resize(n, f16::ZERO);
            }
            let bpp = g.pixel_format.bytes_per_pixel();
            for y in 0..g.height as usize {
                let row = f.left_row(y);
                for x in 0..g.width as usize {
                    let px = &row[x * bpp..(x + 1) * bpp];
                    let (r, gch) = (px[0], px[bpp.min(2) - 1]);
                    self.disp[y * g.width as usize + x] = gch as f32 / 4.0;
                    self.mask[y * g.width as usize + x] = (r > 127) as u8;
                }
            }
            self.bits.convert_from_f32_slice(&self.disp);
            disp_sum = checksum_f16(&self.bits);
            let mut meta = DisparityMeta {
                source_frame_id: h.frame_id,
                capture_time_ns: h.capture_time_ns,
                anytime_stage: 3,
                focal_px: h.focal_px,
                baseline_m: h.baseline_m,
                ..Default::default()
            };
            meta.stage_done_ns[stage::RECEIVED] = received_ns;
            meta.stage_done_ns[stage::POSTPROCESSED] = monotonic_ns();
            if let Some(out) = self.out.as_mut() {
                out.publish(&meta, &self.disp, Some(&self.mask))?;
            }
        }
        if self.args.print {
            println!(
                "recv id={} left={cl:016x} right={cr:016x} disp={disp_sum:016x}",
                h.frame_id
            );
        }
        if (self.args.frames > 0 && self.received >= self.args.frames)
            || self.args.until_id.is_some_and(|u| h.frame_id >= u)
        {
            self.done = true;
        }
        Ok(())
    }
}

/// Checksum of f16 bits as little-endian bytes (what the sink sees in shared memory).
pub fn checksum_f16(v: &[f16]) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for x in v {
        for b in x.to_bits().to_le_bytes() {
            h ^= b as u64;
            h = h.wrapping_mul(0x0000_0100_0000_01b3);
        }
    }
    h
}

fn summary(s: &ReceiveStats, e: &Echo) {
    println!(
        "summary received={} dropped={} lost={} superseded={} rejected={} restarts={} first={} last={} bad_content={} watchdog={}",
        e.received,
        s.dropped(),
        s.lost,
        s.superseded,
        s.rejected,
        s.restarts,
        s.first_seq.map_or(-1, |v| v as i64),
        s.last_seq.map_or(-1, |v| v as i64),
        e.bad_content,
        s.watchdog_reports
    );
}

fn main() {
    tool::exit_on_error("gousm-echo", run(Args::parse()));
}

fn run(args: Args) -> anyhow::Result<()> {
    let (names, plan) = tool::checked_flags(&args.service_prefix, &args.wait)?;
    let (node, _) = create_node("gousm-echo")?;
    let mut frames = FrameSubscriber::new(&node, &names)?;
    tool::configure(&mut frames, &plan);
    eprintln!("gousm-echo: ready on {}", names.stereo.as_str());
    println!("ready");
    let mut echo = Echo {
        args,
        out: None,
        disp: Vec::new(),
        mask: Vec::new(),
        bits: Vec::new(),
        left_tmp: Vec::new(),
        right_tmp: Vec::new(),
        received: 0,
        bad_content: 0,
        done: false,
    };
    let result = tool::receive_loop(
        &node,
        &mut frames,
        &plan,
        |f, _| {
            echo.handle(&node, &names, f)?;
            Ok(!echo.done)
        },
        |since_last| {
            anyhow::anyhow!(
                "no stereo frame for {:.1} s on {} (camera missing?)",
                since_last.as_secs_f64(),
                names.stereo.as_str()
            )
        },
    );
    summary(&frames.stats(), &echo);
    result
}
