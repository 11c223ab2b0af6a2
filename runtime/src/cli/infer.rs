//! `gousm infer`: run the GOUSM network (paper Sec 4.2) on one rectified stereo pair and write the
//! full-resolution disparity as a KITTI 16-bit PNG (value = round(d * 256)), optionally a colour
//! picture, an occlusion overlay and a point cloud.
//!
//! The disparity is post-processed as `gousm run` publishes it: the pixels that the network's
//! own disparity marks occluded or left-exclusive (paper Eq 7-8) are refilled by GOAPP (Alg 2,
//! `--neighbours N`, default 10); `--neighbours 0` writes the network's disparity as it is. The
//! same stage as the runtime's ([`gousm_runtime::post::GousmRefine`]), so one pair gives the
//! same answer through either.
//!
//! Weights: `--weights`, else the file `$GOUSM_WEIGHTS` when set, else the trained default weights
//! embedded in the binary; `--random-weights` for an untrained network (testing only).
//! Configuration: `--preset` if given, else the config saved with the weights (embedded, or
//! `W.json` beside a file), else `edge`. `--max-disp` overrides the disparity range (the cost
//! volume's level count; the weights do not depend on it) and the top of the colour range.
//!
//! Outputs beside the disparity:
//! - `--color C.png`: the magma map (dark = far, bright = near) over the fixed range
//!   `--color-min..--color-max` (default `0..max-disp`), with a legend strip below it (the colour
//!   bar, ticks and labels in pixels of disparity) unless `--no-legend` or the image is narrower than
//!   160 px; pixels with no value are grey. See `gousm_model::io::colormap`.
//! - `--overlay O.png`: the left image with the pixels that the predicted disparity marks occluded
//!   or left-exclusive (paper Eq 7-8) tinted magenta.
//! - `--cloud P.ply`: binary little-endian PLY, x y z in metres in the left camera frame (x right,
//!   y down, z forward), coloured from the left image; the rig from `--rig FILE` (the JSON that
//!   `gousm rectify` or `gousm synth` writes) and/or `--focal --baseline --cx --cy`, defaulting to
//!   the synthetic world's rig (370 px of focal length per 640 px of width, 0.54 m, principal point
//!   at the image centre). `--max-depth` (default 100 m) drops the far points that tiny
//!   disparities give, `--min-confidence X` the points whose confidence is below X.
//! - `--confidence C.png`: the per-pixel confidence as an 8-bit grey PNG at the input's size,
//!   255 = most confident (see `gousm_model::confidence`: the sharpness of the network's
//!   soft-argmax distribution over the 1/8 cost volume, lowered on predicted occlusions and where
//!   the refinement moved the disparity far).

use std::path::PathBuf;

use anyhow::{Context, bail};
use candle_core::Device;
use gousm_model::confidence;
use gousm_model::io;
use gousm_model::io::colormap::{self, DisparityRange};
use gousm_model::io::ply::{self, StereoRig};
use gousm_model::net::{self, GousmConfig, WeightsSource};
use gousm_runtime::post::{GousmRefine, Refine};

#[derive(clap::Args)]
pub struct Args {
    /// Left image (8-bit PNG, RGB or grey).
    #[arg(long)]
    pub left: PathBuf,
    /// Right image, same size as the left one.
    #[arg(long)]
    pub right: PathBuf,
    /// Output disparity, KITTI 16-bit PNG at the input's resolution.
    #[arg(long)]
    pub out: PathBuf,
    /// Trained weights (safetensors, as `gousm-train` writes them; a W.json config beside them
    /// names the preset). Default: $GOUSM_WEIGHTS when set, else the embedded default weights.
    #[arg(long)]
    pub weights: Option<PathBuf>,
    /// Network configuration for weights without a config beside them: edge (runtime default),
    /// wide, wide-corr (wide with a local correlation in the refinement), wide-sgm (wide with
    /// semi-global aggregation of its cost volume), wide-plain (wide-sgm with refinement stages
    /// without batch norm: the default weights' network), paper (Tables 4-5) or tiny.
    #[arg(long, value_parser = clap::builder::PossibleValuesParser::new(gousm_model::net::GousmConfig::PRESETS))]
    pub preset: Option<String>,
    /// Also write a colour picture of the disparity here (PNG): the magma map, dark = far,
    /// bright = near, over the fixed range --color-min..--color-max, with a legend strip below
    /// (colour bar, ticks, labels in px of disparity) when the image is at least 160 px wide.
    /// Pixels with no value are grey.
    #[arg(long)]
    pub color: Option<PathBuf>,
    /// Disparity (px) at the dark end of the --color map.
    #[arg(long, default_value_t = 0.0)]
    pub color_min: f32,
    /// Disparity (px) at the bright end of the --color map [default: the largest disparity,
    /// --max-disp or the configuration's].
    #[arg(long)]
    pub color_max: Option<f32>,
    /// No legend strip under the --color picture (the picture then has the input's size).
    #[arg(long)]
    pub no_legend: bool,
    /// Also write the left image with the occluded and left-exclusive pixels of the predicted
    /// disparity (paper Eq 7-8) tinted magenta (PNG).
    #[arg(long)]
    pub overlay: Option<PathBuf>,
    /// Also write a point cloud: binary little-endian PLY, x y z in metres in the left camera
    /// frame (x right, y down, z forward), coloured from the left image.
    #[arg(long)]
    pub cloud: Option<PathBuf>,
    /// Rig of --cloud from a JSON file with focal_px, baseline_m and optionally cx, cy (as
    /// `gousm rectify` writes rig.json and `gousm synth` calib.json); the flags below override it.
    #[arg(long)]
    pub rig: Option<PathBuf>,
    /// Focal length in px for --cloud [default: the synthetic rig's, 370 px per 640 px of width].
    #[arg(long)]
    pub focal: Option<f32>,
    /// Baseline in metres for --cloud [default: the synthetic rig's, 0.54].
    #[arg(long)]
    pub baseline: Option<f32>,
    /// Principal point column in px for --cloud [default: the image centre, (width - 1) / 2].
    #[arg(long)]
    pub cx: Option<f32>,
    /// Principal point row in px for --cloud [default: the image centre, (height - 1) / 2].
    #[arg(long)]
    pub cy: Option<f32>,
    /// Points farther than this (metres) are left out of --cloud.
    #[arg(long, default_value_t = 100.0)]
    pub max_depth: f32,
    /// Also write the per-pixel confidence (8-bit grey PNG, 255 = most confident).
    #[arg(long)]
    pub confidence: Option<PathBuf>,
    /// Points whose confidence (0..1) is below this are left out of --cloud.
    #[arg(long, requires = "cloud")]
    pub min_confidence: Option<f32>,
    /// Largest disparity in pixels (default: the configuration's, 192).
    #[arg(long)]
    pub max_disp: Option<usize>,
    /// Run with untrained, randomly initialised weights (for testing the pipeline only).
    #[arg(long)]
    pub random_weights: bool,
    /// Seed of --random-weights.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Last anytime stage to compute (0: 1/8, 1: 1/4, 2: 1/2, 3: full); coarser stages are upsampled.
    #[arg(long, default_value_t = 3, value_parser = clap::value_parser!(u8).range(0..=3))]
    pub stage: u8,
    /// Arithmetic of the forward pass: int8 (the default, as `gousm run`: post-training
    /// quantised, loads `W.int8.safetensors` beside the weights when present, else quantises
    /// after calibrating on synthetic pairs), or f32.
    #[arg(long, default_value = "int8")]
    pub precision: gousm_model::net::Precision,
    /// GOAPP neighbours N (paper default 10), as `gousm run`: the occluded and left-exclusive
    /// pixels of the network's disparity are refilled from N visible neighbours; 0 writes the
    /// network's disparity as it is.
    #[arg(long, default_value_t = gousm_model::goapp::DEFAULT_NEIGHBOURS)]
    pub neighbours: usize,
}

fn choose_config(args: &Args, weights: &WeightsSource) -> anyhow::Result<GousmConfig> {
    let saved = || {
        weights
            .saved_config()
            .with_context(|| format!("reading the config of {}", weights.describe()))
    };
    let mut cfg = match &args.preset {
        Some(p) => GousmConfig::preset(p).with_context(|| format!("unknown preset {p}"))?,
        None => saved()?.unwrap_or_else(GousmConfig::edge),
    };
    if let Some(m) = args.max_disp {
        if !(8..=1024).contains(&m) {
            bail!("--max-disp {m}: must be between 8 and 1024 pixels");
        }
        cfg.max_disp = m;
    }
    Ok(cfg)
}

/// `--weights`, `--random-weights`, else the runtime's default (`$GOUSM_WEIGHTS` or embedded).
fn choose_weights(args: &Args) -> anyhow::Result<WeightsSource> {
    let source = match (&args.weights, args.random_weights) {
        (Some(_), true) => bail!("--weights and --random-weights exclude each other"),
        (_, true) => WeightsSource::Random(args.seed),
        (Some(w), false) => WeightsSource::File(w.clone()),
        (None, false) => gousm_runtime::model::default_weights(),
    };
    if let WeightsSource::File(w) = &source
        && !w.is_file()
    {
        let from_env = args.weights.is_none();
        bail!(
            "{} {}: no such file{}",
            if from_env {
                "$GOUSM_WEIGHTS"
            } else {
                "--weights"
            },
            w.display(),
            if from_env {
                " (unset it to use the embedded default weights)"
            } else {
                ""
            }
        );
    }
    Ok(source)
}

/// The --cloud rig: the synthetic default, then --rig's file, then the flags.
fn choose_rig(args: &Args, width: usize, height: usize) -> anyhow::Result<StereoRig> {
    let mut rig = StereoRig::synthetic(width, height);
    if let Some(path) = &args.rig {
        let text = std::fs::read_to_string(path)
            .with_context(|| format!("--rig {}: cannot read", path.display()))?;
        let v: serde_json::Value = serde_json::from_str(&text)
            .with_context(|| format!("--rig {}: not JSON", path.display()))?;
        let field = |name: &str, required: bool| -> anyhow::Result<Option<f32>> {
            match v.get(name) {
                Some(x) => x
                    .as_f64()
                    .map(|x| Some(x as f32))
                    .with_context(|| format!("--rig {}: {name} is not a number", path.display())),
                None if required => bail!("--rig {}: {name} missing", path.display()),
                None => Ok(None),
            }
        };
        rig.focal_px = field("focal_px", true)?.unwrap_or(rig.focal_px);
        rig.baseline_m = field("baseline_m", true)?.unwrap_or(rig.baseline_m);
        rig.cx = field("cx", false)?.unwrap_or(rig.cx);
        rig.cy = field("cy", false)?.unwrap_or(rig.cy);
    }
    rig.focal_px = args.focal.unwrap_or(rig.focal_px);
    rig.baseline_m = args.baseline.unwrap_or(rig.baseline_m);
    rig.cx = args.cx.unwrap_or(rig.cx);
    rig.cy = args.cy.unwrap_or(rig.cy);
    rig.validate().context("--focal, --baseline, --cx, --cy")?;
    Ok(rig)
}

fn color_range(args: &Args, cfg: &GousmConfig) -> anyhow::Result<DisparityRange> {
    let max = args.color_max.unwrap_or(cfg.max_disp as f32);
    DisparityRange::new(args.color_min, max)
        .with_context(|| format!("--color-min {} --color-max {max}", args.color_min))
}

pub fn run(args: Args) -> anyhow::Result<()> {
    let weights = choose_weights(&args)?;
    let cfg = choose_config(&args, &weights)?;
    let (left, right) = super::read_pair(&args.left, &args.right, "rectified")?;
    let (h, w) = (left.height() as usize, left.width() as usize);
    // Check every option before the forward pass.
    let range = color_range(&args, &cfg)?;
    let rig = if args.cloud.is_some() {
        Some(choose_rig(&args, w, h)?)
    } else {
        None
    };
    if args.max_depth.is_nan() || args.max_depth <= 0.0 {
        bail!("--max-depth {}: must be > 0 metres", args.max_depth);
    }
    if let Some(m) = args.min_confidence
        && !(0.0..=1.0).contains(&m)
    {
        bail!("--min-confidence {m}: must be between 0 and 1");
    }
    let dev = Device::Cpu;
    let size = (w, h);
    let (model, _what) = gousm_model::quant::calib::load_net(args.precision, &weights, &cfg, size)
        .with_context(|| format!("loading weights for the '{}' configuration", cfg.name))?;
    let l = net::rgb_to_tensor(&left, &dev)?;
    let r = net::rgb_to_tensor(&right, &dev)?;
    let stage = args.stage as usize;
    let t0 = std::time::Instant::now();
    let want_conf = args.confidence.is_some() || args.min_confidence.is_some();
    let params = confidence::ConfidenceParams::default();
    let (out, conf) = if want_conf {
        let (out, c) = model
            .infer_with_confidence(&l, &r, stage, params.kind)
            .context("running the network")?;
        (out, Some(c))
    } else {
        (
            model.infer(&l, &r, stage).context("running the network")?,
            None,
        )
    };
    let elapsed = t0.elapsed();
    let last = out.last().context("the network returned no stage")?;
    // Values are already in full-resolution pixels; a coarse stage only needs resampling.
    let full = gousm_model::ops::resize_bilinear(last, h, w)?;
    let mut disp = net::tensor_to_disparity(&full)?;
    let conf = match &conf {
        Some(c) => Some(
            confidence::confidence_map(c, &out, &disp, &params)
                .context("computing the confidence")?,
        ),
        None => None,
    };
    if let (Some(p), Some(c)) = (&args.confidence, &conf) {
        confidence::confidence_to_gray(c)
            .save(p)
            .with_context(|| format!("writing {}", p.display()))?;
    }
    // The mask of the network's own disparity: the overlay shows it, GOAPP refills it.
    let mut mask = gousm_model::Mask::new(w, h);
    let post = if args.neighbours > 0 {
        let t = std::time::Instant::now();
        GousmRefine::new(w, Default::default(), args.neighbours).refine(&mut disp, &mut mask);
        let filled = mask.data.iter().filter(|&&m| m != 0).count();
        format!(
            ", GOAPP (N = {}) {:.1} ms, {filled} pixels refilled",
            args.neighbours,
            t.elapsed().as_secs_f64() * 1e3
        )
    } else {
        if args.overlay.is_some() {
            gousm_model::occlusion::occlusion_mask(&disp, &Default::default(), &mut mask);
        }
        ", no GOAPP".to_string()
    };
    io::write_disparity_png(&args.out, &disp)
        .with_context(|| format!("writing {}", args.out.display()))?;
    if let Some(c) = &args.color {
        let picture = colormap::disparity_picture(&disp, &range, !args.no_legend);
        io::write_rgb(c, &picture).with_context(|| format!("writing {}", c.display()))?;
    }
    if let Some(o) = &args.overlay {
        let picture = colormap::occlusion_overlay(&left, &mask)?;
        io::write_rgb(o, &picture).with_context(|| format!("writing {}", o.display()))?;
    }
    if let (Some(p), Some(rig)) = (&args.cloud, &rig) {
        let mut points = Vec::new();
        let min = args.min_confidence.unwrap_or(0.0);
        ply::cloud_into(
            &disp,
            &left,
            rig,
            args.max_depth,
            |u, v| conf.as_ref().is_none_or(|c| c.get(u, v) >= min),
            &mut points,
        )?;
        ply::write_ply(p, &points).with_context(|| format!("writing {}", p.display()))?;
        eprintln!(
            "gousm infer: {} points (focal {} px, baseline {} m, principal point ({}, {})) -> {}",
            points.len(),
            rig.focal_px,
            rig.baseline_m,
            rig.cx,
            rig.cy,
            p.display()
        );
    }
    eprintln!(
        "gousm infer: {w}x{h}, preset {}, {:?}, stage {stage}, forward {:.1} ms{post} -> {}",
        cfg.name,
        args.precision,
        elapsed.as_secs_f64() * 1e3,
        args.out.display()
    );
    Ok(())
}
