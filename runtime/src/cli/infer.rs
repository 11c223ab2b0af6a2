//! `gousm infer`: run the GOUSM network (paper Sec 4.2) on one rectified stereo pair and write the
//! full-resolution disparity as a KITTI 16-bit PNG (value = round(d * 256)), optionally a colour
//! rendering.
//!
//! Weights: `--weights`, else the file `$GOUSM_WEIGHTS` when set, else the trained default weights
//! embedded in the binary; `--random-weights` for an untrained network (testing only).
//! Configuration: `--preset` if given, else the config saved with the weights (embedded, or
//! `W.json` beside a file), else `edge`. `--max-disp` overrides the disparity range (the cost
//! volume's level count; the weights do not depend on it) and the colour scale.

use std::path::{Path, PathBuf};

use anyhow::{Context, bail};
use candle_core::Device;
use gousm_model::io;
use gousm_model::net::{self, GousmConfig, WeightsSource};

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
    /// Network configuration: edge (runtime default) or paper (Tables 4-5).
    #[arg(long, value_parser = ["edge", "paper"])]
    pub preset: Option<String>,
    /// Also write a colour rendering of the disparity here (PNG).
    #[arg(long)]
    pub color: Option<PathBuf>,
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
    /// Arithmetic of the forward pass: f32, or int8 (post-training quantised: loads
    /// `W.int8.safetensors` beside the weights when present, else quantises after calibrating on
    /// synthetic pairs).
    #[arg(long, default_value = "f32")]
    pub precision: gousm_model::quant::Precision,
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

fn read(path: &Path, what: &str) -> anyhow::Result<image::RgbImage> {
    io::read_rgb(path).with_context(|| format!("reading the {what} image"))
}

pub fn run(args: Args) -> anyhow::Result<()> {
    let weights = choose_weights(&args)?;
    let cfg = choose_config(&args, &weights)?;
    let left = read(&args.left, "left")?;
    let right = read(&args.right, "right")?;
    if left.dimensions() != right.dimensions() {
        bail!(
            "{} is {}x{} but {} is {}x{}: a rectified pair must have one size",
            args.left.display(),
            left.width(),
            left.height(),
            args.right.display(),
            right.width(),
            right.height()
        );
    }
    let dev = Device::Cpu;
    let size = (left.width() as usize, left.height() as usize);
    let (model, _what) = gousm_model::quant::calib::load_net(args.precision, &weights, &cfg, size)
        .with_context(|| format!("loading weights for the '{}' configuration", cfg.name))?;
    let l = net::rgb_to_tensor(&left, &dev)?;
    let r = net::rgb_to_tensor(&right, &dev)?;
    let stage = args.stage as usize;
    let t0 = std::time::Instant::now();
    let out = model.infer(&l, &r, stage).context("running the network")?;
    let elapsed = t0.elapsed();
    let last = out.last().context("the network returned no stage")?;
    let (h, w) = (left.height() as usize, left.width() as usize);
    // Values are already in full-resolution pixels; a coarse stage only needs resampling.
    let full = gousm_model::ops::resize_bilinear(last, h, w)?;
    let disp = net::tensor_to_disparity(&full)?;
    io::write_disparity_png(&args.out, &disp)
        .with_context(|| format!("writing {}", args.out.display()))?;
    if let Some(c) = &args.color {
        io::write_color_png(c, &disp, cfg.max_disp as f32)
            .with_context(|| format!("writing {}", c.display()))?;
    }
    eprintln!(
        "gousm infer: {w}x{h}, preset {}, {:?}, stage {stage}, forward {:.1} ms -> {}",
        cfg.name,
        args.precision,
        elapsed.as_secs_f64() * 1e3,
        args.out.display()
    );
    Ok(())
}
