//! `gousm-record`: records the live stereo stream into a folder of unlabelled pairs,
//! `DIR/left/ID.png` + `DIR/right/ID.png` (ID = the camera's frame id, six digits), with the
//! stream's rig in `DIR/rig.json` (the format `gousm rectify` writes). The folder is what
//! `gousm-train finetune --data DIR` adapts the network to (GOAT on the user's own camera), and
//! what `gousm-camera --source DIR` replays.
//!
//! It subscribes to the stereo-frame service beside the runtime (iceoryx2 delivers to every
//! subscriber; the runtime is not slowed down) and keeps every `--every`-th frame. PNG encoding
//! takes longer than a camera period at large sizes; frames that arrive meanwhile are dropped
//! by the latest-wins subscriber and counted in the closing line, never queued.

use std::path::{Path, PathBuf};

use anyhow::{Context, bail};
use clap::Parser;
use gousm_geom::rectify::RectifiedRig;
use gousm_ipc::tool::{self, WaitArgs};
use gousm_ipc::{FrameGeometry, FrameSubscriber, PixelFormat, StereoFrame, create_node};

#[derive(Parser, Debug)]
#[command(
    name = "gousm-record",
    about = "Record the live stereo stream (iceoryx2) into left/ + right/ PNG pairs for finetuning",
    long_about = "Subscribes to {prefix}/gousm/v2/stereo and writes every --every-th frame as \
                  DIR/left/ID.png and DIR/right/ID.png, and the stream's rig (size, focal \
                  length, principal point, baseline) as DIR/rig.json. `gousm-train finetune \
                  --data DIR` trains on such a folder; `gousm-camera --source DIR` replays it."
)]
struct Args {
    /// Output folder (created if missing; existing pairs with other ids are kept).
    #[arg(long, value_name = "DIR")]
    out: PathBuf,
    /// Stop after saving N pairs (0 = until Ctrl-C or the camera goes away with --timeout-s).
    #[arg(long, default_value_t = 0)]
    frames: u64,
    /// Keep every K-th received frame (consecutive frames of a drive are nearly the same).
    #[arg(long, default_value_t = 1)]
    every: u64,
    #[arg(long, default_value = "")]
    service_prefix: String,
    #[command(flatten)]
    wait: WaitArgs,
}

fn main() {
    tool::exit_on_error("gousm-record", run(Args::parse()));
}

/// The recording's state: the geometry of its first frame (a recording has one), counts.
struct Recorder {
    args: Args,
    geometry: Option<FrameGeometry>,
    received: u64,
    saved: u64,
}

impl Recorder {
    /// Saves the frame if it is one to keep; `Ok(false)` once enough are saved.
    fn handle(&mut self, f: StereoFrame) -> anyhow::Result<bool> {
        self.received += 1;
        if !(self.received - 1).is_multiple_of(self.args.every) {
            return Ok(true);
        }
        let g = *f.geometry();
        match self.geometry {
            None => {
                write_rig(&self.args.out.join("rig.json"), &g)?;
                self.geometry = Some(g);
            }
            Some(first) if first.width != g.width || first.height != g.height => bail!(
                "frame {} is {}x{}, the recording's first frame {}x{}: a recording has one size \
                 (record into another folder)",
                f.frame_id(),
                g.width,
                g.height,
                first.width,
                first.height
            ),
            Some(_) => {}
        }
        let name = format!("{:06}.png", f.frame_id());
        save_view(&self.args.out.join("left").join(&name), &f, |y| {
            f.left_row(y)
        })?;
        save_view(&self.args.out.join("right").join(&name), &f, |y| {
            f.right_row(y)
        })?;
        self.saved += 1;
        Ok(self.args.frames == 0 || self.saved < self.args.frames)
    }
}

/// Writes one view as an 8-bit PNG (RGB or grey, as the camera sends it), rows without the
/// stride's padding.
fn save_view<'a>(
    path: &Path,
    f: &StereoFrame,
    row: impl Fn(usize) -> &'a [u8],
) -> anyhow::Result<()> {
    let g = f.geometry();
    let (w, h) = (g.width, g.height);
    let mut bytes = Vec::with_capacity(w as usize * h as usize * g.pixel_format.bytes_per_pixel());
    for y in 0..h as usize {
        bytes.extend_from_slice(row(y));
    }
    let color = match g.pixel_format {
        PixelFormat::Rgb8 => image::ExtendedColorType::Rgb8,
        PixelFormat::Gray8 => image::ExtendedColorType::L8,
    };
    image::save_buffer_with_format(path, &bytes, w, h, color, image::ImageFormat::Png)
        .with_context(|| format!("writing {}", path.display()))
}

/// The stream's rig as `gousm rectify` writes it (rectified frames share one principal point).
fn write_rig(path: &Path, g: &FrameGeometry) -> anyhow::Result<()> {
    let rig = RectifiedRig {
        width: g.width as usize,
        height: g.height as usize,
        focal_px: g.focal_px as f64,
        cx: g.cx as f64,
        cy: g.cy as f64,
        cx_right: g.cx as f64,
        baseline_m: g.baseline_m as f64,
    };
    let json = serde_json::to_string_pretty(&rig).context("rig.json")?;
    std::fs::write(path, json + "\n").with_context(|| format!("writing {}", path.display()))
}

fn run(args: Args) -> anyhow::Result<()> {
    if args.every == 0 {
        bail!("--every 0: keep every K-th frame, K >= 1");
    }
    let (names, plan) = tool::checked_flags(&args.service_prefix, &args.wait)?;
    for side in ["left", "right"] {
        let d = args.out.join(side);
        std::fs::create_dir_all(&d).with_context(|| format!("--out: creating {}", d.display()))?;
    }
    let (node, _) = create_node("gousm-record")?;
    let mut sub = FrameSubscriber::new(&node, &names)?;
    tool::configure(&mut sub, &plan);
    eprintln!(
        "gousm-record: recording {} into {}",
        names.stereo.as_str(),
        args.out.display()
    );
    println!("ready");
    let mut rec = Recorder {
        args,
        geometry: None,
        received: 0,
        saved: 0,
    };
    let result = tool::receive_loop(
        &node,
        &mut sub,
        &plan,
        |f, _| rec.handle(f),
        |since| {
            anyhow::anyhow!(
                "no stereo frame for {:.1} s on {} (camera missing?)",
                since.as_secs_f64(),
                names.stereo.as_str()
            )
        },
    );
    let st = sub.stats();
    println!(
        "recorded saved={} received={} dropped={} rejected={} out={}",
        rec.saved,
        rec.received,
        st.dropped(),
        st.rejected,
        rec.args.out.display()
    );
    result
}
