//! `gousm-camera`: publishes stereo frames on the iceoryx2 stereo-frame service at a steady rate,
//! stamping each with its capture time (CLOCK_MONOTONIC). Sources: the synthetic drive
//! (`gousm_geom::synth::Drive`), a folder of left/right PNGs, a KITTI raw drive or KITTI
//! training folder, or a cheap test pattern. The synthetic drive is rendered once, in the
//! background, into a ring of frames published in a loop (`--ring`; 0 renders every frame on a
//! loader thread);
//! file frames are decoded ahead on a loader thread. Either is copied once into the loaned
//! shared-memory sample; the pattern is written in place. The closing line reports the camera's
//! own CPU use while publishing (`cpu_share`, in cores).

use std::path::PathBuf;
use std::time::{Duration, Instant};

use anyhow::{Context, bail};
use clap::Parser;
use gousm_geom::rectify::{Rectifier, calib};
use gousm_geom::synth::SynthConfig;
use gousm_ipc::source::{Loader, Ring, SourceKind, StereoImages, pairs_in, pattern_fill};
use gousm_ipc::{FrameGeometry, FramePublisher, ServiceNames, checksum, create_node, tool};

#[derive(Parser, Debug)]
#[command(
    name = "gousm-camera",
    about = "Publish stereo frames (zero-copy, iceoryx2) at a steady rate",
    long_about = "Publishes stereo frames on the service {prefix}/gousm/v2/stereo at a steady rate.\n\
                  SOURCE is `synthetic` (the synthetic drive), `pattern` (a cheap deterministic test \
                  pattern), or a folder: a KITTI raw drive (image_02/data, image_03/data), a KITTI \
                  training folder, or left/ + right/ PNGs."
)]
struct Args {
    /// synthetic | pattern | DIR (KITTI raw drive, KITTI training, or left/ + right/ PNGs).
    #[arg(long)]
    source: String,
    /// Frames per second (0 = as fast as possible).
    #[arg(long, default_value_t = 10.0)]
    rate: f64,
    /// Stop after N frames (0 = until the source ends, or forever for synthetic/pattern).
    #[arg(long, default_value_t = 0)]
    frames: u64,
    /// Prefix of the service names (use a unique one per test or deployment).
    #[arg(long, default_value = "")]
    service_prefix: String,
    /// Frame width (synthetic/pattern: rendered size; folders: centre crop).
    #[arg(long)]
    width: Option<u32>,
    /// Frame height (see --width).
    #[arg(long)]
    height: Option<u32>,
    /// Seed of the synthetic world or the test pattern.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Focal length in pixels for folder sources (synthetic knows its own).
    #[arg(long, default_value_t = 721.5)]
    focal: f32,
    /// Baseline in metres for folder sources.
    #[arg(long, default_value_t = 0.54)]
    baseline: f32,
    /// Folder sources from a calibrated, unrectified camera: rectify every pair before
    /// publishing (remap tables computed once from this calibration; the published focal
    /// length, baseline and principal point are the rectified rig's). KITTI
    /// calib_cam_to_cam.txt or OpenCV stereo calibration YAML; give it twice for OpenCV files
    /// that split it (intrinsics.yml, extrinsics.yml). Excludes --width/--height.
    #[arg(long, value_name = "FILE")]
    calib: Vec<PathBuf>,
    /// KITTI cameras of the pair with --calib, left,right [default: 2,3 when the file has
    /// them, else 0,1].
    #[arg(long, value_name = "A,B", value_parser = calib::parse_camera_pair)]
    calib_cameras: Option<(u8, u8)>,
    /// Repeat a folder source from the start when it ends.
    #[arg(long = "loop")]
    repeat: bool,
    /// Synthetic source: render this many frames of the drive once (in the background, at the
    /// lowest priority, publishing from the first one on), then publish them in a loop, so that
    /// publishing costs a copy per frame, as with a real camera. 0: render every frame while
    /// publishing (a new drive forever, but about a core of rendering at 1248x384 and 10 Hz).
    #[arg(long, default_value_t = 30)]
    ring: usize,
    /// Synthetic source: render the whole ring before publishing the first frame (`gousm demo`
    /// does, so that what it measures is the camera's publishing cost alone).
    #[arg(long)]
    render_first: bool,
    /// Pairs decoded ahead by the loader thread.
    #[arg(long, default_value_t = 4)]
    preload: usize,
    /// First frame id (a restarted camera may continue its numbering).
    #[arg(long, default_value_t = 0)]
    start_id: u64,
    /// Before publishing, wait until this many subscribers are connected (at most --wait-timeout-s).
    #[arg(long, default_value_t = 0)]
    wait_subscribers: usize,
    #[arg(long, default_value_t = 10.0)]
    wait_timeout_s: f64,
    /// Print one line per frame: `sent id=ID left=CHECKSUM right=CHECKSUM`.
    #[arg(long)]
    print_checksums: bool,
}

fn main() {
    tool::exit_on_error("gousm-camera", run(Args::parse()));
}

fn run(a: Args) -> anyhow::Result<()> {
    if !(a.rate >= 0.0 && a.rate.is_finite()) {
        bail!("--rate {}: must be a finite number >= 0", a.rate);
    }
    if a.width == Some(0) || a.height == Some(0) {
        bail!("--width/--height must be positive");
    }
    if !a.calib.is_empty() {
        if !std::path::Path::new(&a.source).is_dir() {
            bail!(
                "--calib needs a folder source (--source DIR): synthetic and pattern frames are \
                 rectified already"
            );
        }
        if a.width.is_some() || a.height.is_some() {
            bail!("--calib excludes --width/--height (a crop would not match the calibration)");
        }
    }
    let names = ServiceNames::new(&a.service_prefix)
        .with_context(|| format!("--service-prefix {:?}", a.service_prefix))?;

    // The source: pattern is generated in place, the synthetic ring rendered once in the
    // background; everything else comes from the loader thread.
    let pattern = a.source == "pattern";
    let mut ring: Option<Ring> = None;
    let loader = if pattern {
        None
    } else if a.source == "synthetic" && a.ring > 0 {
        let config = synth_config(&a)?;
        let t = Instant::now();
        let mut r = Ring::render(&config, a.seed, a.start_id, a.ring)
            .context("starting the synthetic renderer")?;
        if a.render_first {
            r.wait_all();
            eprintln!(
                "gousm-camera: rendered {} synthetic frames in {:.1} s; publishing them in a loop",
                r.rendered(),
                t.elapsed().as_secs_f64()
            );
        } else {
            eprintln!(
                "gousm-camera: rendering {} synthetic frames once, in the background, then publishing them in a loop",
                a.ring
            );
        }
        ring = Some(r);
        None
    } else if a.source == "synthetic" {
        let config = synth_config(&a)?;
        Some(Loader::spawn(
            SourceKind::Synthetic {
                config,
                seed: a.seed,
            },
            a.start_id,
            a.preload,
        ))
    } else {
        let dir = std::path::Path::new(&a.source);
        if !dir.is_dir() {
            bail!(
                "--source {}: not `synthetic`, `pattern` or an existing folder",
                a.source
            );
        }
        let pairs = pairs_in(dir)?;
        let size = match (a.width, a.height) {
            (Some(w), Some(h)) => Some((w, h)),
            (None, None) => None,
            _ => bail!("give both --width and --height, or neither"),
        };
        eprintln!(
            "gousm-camera: {} stereo pairs in {}",
            pairs.len(),
            dir.display()
        );
        Some(Loader::spawn(
            SourceKind::Pairs {
                pairs,
                size,
                repeat: a.repeat,
            },
            0,
            a.preload,
        ))
    };

    // The first pair fixes the geometry (and, with --calib, the remap tables).
    let mut pending: Option<StereoImages> = None;
    let mut rect: Option<Rectifier> = None;
    let geometry = match &loader {
        None if ring.is_some() => {
            let first = ring
                .as_ref()
                .map(Ring::first)
                .context("the ring's first frame")?;
            let mut g = FrameGeometry::rgb(first.width, first.height);
            g.focal_px = first.focal_px.unwrap_or(a.focal);
            g.baseline_m = first.baseline_m.unwrap_or(a.baseline);
            g
        }
        None => FrameGeometry::rgb(a.width.unwrap_or(640), a.height.unwrap_or(192)),
        Some(l) => {
            let first = match l.next() {
                Some(r) => r?,
                None => bail!("--source {}: no frames", a.source),
            };
            let mut g = FrameGeometry::rgb(first.width, first.height);
            g.focal_px = first.focal_px.unwrap_or(a.focal);
            g.baseline_m = first.baseline_m.unwrap_or(a.baseline);
            if !a.calib.is_empty() {
                let (r, rectified) = rectifier(&a, &first)?;
                g = rectified;
                rect = Some(r);
            }
            pending = Some(first);
            g
        }
    };

    let (node, cleaned) = create_node("gousm-camera")?;
    if cleaned > 0 {
        eprintln!("gousm-camera: cleaned {cleaned} stale node(s)");
    }
    let mut publisher = FramePublisher::new(&node, &names, geometry)?;
    publisher.set_next_frame_id(a.start_id);
    eprintln!(
        "gousm-camera: publishing {}x{} on {} ({} bytes per frame)",
        geometry.width,
        geometry.height,
        names.stereo.as_str(),
        geometry.payload_bytes()
    );

    if a.wait_subscribers > 0 {
        let t = Instant::now();
        while publisher.subscriber_count() < a.wait_subscribers {
            if t.elapsed().as_secs_f64() > a.wait_timeout_s {
                bail!(
                    "only {} of {} subscribers after {} s (--wait-subscribers)",
                    publisher.subscriber_count(),
                    a.wait_subscribers,
                    a.wait_timeout_s
                );
            }
            if node.wait(Duration::from_millis(5)).is_err() {
                return Ok(());
            }
        }
    }

    let period = (a.rate > 0.0).then(|| Duration::from_secs_f64(1.0 / a.rate));
    let start = Instant::now();
    let cpu_start = process_cpu_seconds();
    let mut next_tick = start;
    let (mut published, mut late) = (0u64, 0u64);
    loop {
        if a.frames > 0 && published >= a.frames {
            break;
        }
        // The pair for this tick (decoded ahead; waiting here means the loader is behind).
        let images = match &loader {
            None => None,
            Some(l) => match pending.take() {
                Some(p) => Some(p),
                None => {
                    if period.is_some() && !l.ready() && published > 0 {
                        late += 1;
                    }
                    match l.next() {
                        Some(r) => Some(r?),
                        None => break, // end of a finite source
                    }
                }
            },
        };
        if let Some(p) = period {
            let now = Instant::now();
            if next_tick > now {
                if node.wait(next_tick - now).is_err() {
                    break; // SIGINT / SIGTERM
                }
            } else if now - next_tick > p {
                next_tick = now; // far behind: restart the schedule instead of bursting
            }
            next_tick += p;
        }
        let id = publisher.next_frame_id();
        let mut sums = (0, 0);
        let from_ring = ring.as_mut().map(|r| r.frame(published, period.is_none()));
        if let (Some(r), Some(img)) = (&rect, &images) {
            check_calibrated_size(r, img, &a.source)?;
        }
        let mut remapped = Ok(());
        publisher.publish_with(|h, left, right| {
            match (images.as_ref().or(from_ring), &rect) {
                (None, _) => pattern_fill(a.seed, h.frame_id, left, right),
                // The sizes were checked above; an error here still stops the camera.
                (Some(img), Some(r)) => {
                    remapped = r.rectify_pair(&img.left, &img.right, 3, left, right);
                }
                (Some(img), None) => {
                    left.copy_from_slice(&img.left);
                    right.copy_from_slice(&img.right);
                }
            }
            if a.print_checksums {
                sums = (checksum(left), checksum(right));
            }
        })?;
        remapped.with_context(|| format!("rectifying frame {id}"))?;
        if let (Some(l), Some(img)) = (&loader, images) {
            l.recycle(img);
        }
        published += 1;
        if a.print_checksums {
            println!("sent id={id} left={:016x} right={:016x}", sums.0, sums.1);
        }
    }
    let secs = start.elapsed().as_secs_f64();
    let cpu_s = process_cpu_seconds() - cpu_start;
    let per_s = |v: f64| if secs > 0.0 { v / secs } else { 0.0 };
    println!(
        "camera published={published} late={late} seconds={secs:.3} rate_hz={:.1} cpu_s={cpu_s:.3} cpu_share={:.4} ring_rendered={}",
        per_s(published as f64),
        per_s(cpu_s),
        ring.as_ref().map_or(0, Ring::rendered)
    );
    Ok(())
}

/// The remap tables for pairs of the first pair's size, and the geometry of the frames they
/// give: the rectified size, focal length, baseline and principal point.
fn rectifier(a: &Args, first: &StereoImages) -> anyhow::Result<(Rectifier, FrameGeometry)> {
    let files = || {
        a.calib
            .iter()
            .map(|p| p.display().to_string())
            .collect::<Vec<_>>()
            .join(" + ")
    };
    let cal = calib::read_calib_files(&a.calib, a.calib_cameras)?;
    let size = (first.width as usize, first.height as usize);
    let t = Instant::now();
    let r = Rectifier::new(&cal, size).with_context(|| format!("--calib {}", files()))?;
    let rig = *r.rig();
    // The frame header carries one principal point: the runtime's depth f B / d assumes the
    // rectified cameras share it (Bouguet's rectification and KITTI's P_rect do).
    if (rig.cx - rig.cx_right).abs() > 1e-3 {
        bail!(
            "--calib {}: the rectified principal points differ ({:.3} vs {:.3} px); the frame \
             layout carries one (use a rectification with a shared principal point)",
            files(),
            rig.cx,
            rig.cx_right
        );
    }
    let mut g = FrameGeometry::rgb(rig.width as u32, rig.height as u32);
    g.focal_px = rig.focal_px as f32;
    g.baseline_m = rig.baseline_m as f32;
    g.cx = rig.cx as f32;
    g.cy = rig.cy as f32;
    eprintln!(
        "gousm-camera: rectifying {}x{} -> {}x{} (tables {:.1} ms), focal {:.2} px, baseline {:.4} m",
        size.0,
        size.1,
        rig.width,
        rig.height,
        t.elapsed().as_secs_f64() * 1e3,
        rig.focal_px,
        rig.baseline_m
    );
    Ok((r, g))
}

/// Every pair of a calibrated source must have the calibrated size.
fn check_calibrated_size(r: &Rectifier, img: &StereoImages, source: &str) -> anyhow::Result<()> {
    let (w, h) = r.tables().0.source_size();
    if (img.width as usize, img.height as usize) != (w, h) {
        bail!(
            "--source {source}: pair {} is {}x{}, but the calibrated camera's pairs are {w}x{h}",
            img.index,
            img.width,
            img.height
        );
    }
    Ok(())
}

fn synth_config(a: &Args) -> anyhow::Result<SynthConfig> {
    let mut config = SynthConfig::default();
    if let Some(w) = a.width {
        config.width = w as usize;
    }
    if let Some(h) = a.height {
        config.height = h as usize;
    }
    config
        .validate()
        .with_context(|| format!("synthetic source {}x{}", config.width, config.height))?;
    Ok(config)
}

/// CPU seconds (user + system) of this process, all threads.
fn process_cpu_seconds() -> f64 {
    // SAFETY: `ru` is a valid, writable rusage.
    let mut ru: libc::rusage = unsafe { std::mem::zeroed() };
    unsafe {
        libc::getrusage(libc::RUSAGE_SELF, &mut ru);
    }
    let tv = |t: libc::timeval| t.tv_sec as f64 + t.tv_usec as f64 * 1e-6;
    tv(ru.ru_utime) + tv(ru.ru_stime)
}
