//! `gousm occlusion`: the occlusion mask of paper Sec 3.1 (Eq 7-8) from one left disparity map.

use std::path::PathBuf;

use anyhow::Context;
use gousm_model::occlusion::{OcclusionDetector, OcclusionParams};
use gousm_model::{Mask, io};

#[derive(clap::Args)]
pub struct Args {
    #[command(flatten)]
    pub input: super::DisparityIn,
    /// Output mask: 8-bit PNG, 255 = occluded or left-exclusive.
    #[arg(long)]
    pub out: PathBuf,
    /// Disparity (px) by which a covering pixel must be nearer to occlude.
    #[arg(long, default_value_t = OcclusionParams::default().margin)]
    pub margin: f32,
    /// Sub-cells per pixel of the right-view z-buffer.
    #[arg(long, default_value_t = OcclusionParams::default().subcells)]
    pub subcells: usize,
}

pub fn run(args: Args) -> anyhow::Result<()> {
    let disp = args.input.read()?;
    let params = OcclusionParams {
        subcells: args.subcells,
        margin: args.margin,
    };
    if args.subcells == 0 || !args.margin.is_finite() || args.margin < 0.0 {
        anyhow::bail!("--subcells must be >= 1 and --margin a finite value >= 0");
    }
    let mut mask = Mask::new(disp.width, disp.height);
    OcclusionDetector::new(disp.width, params).detect(&disp, &mut mask);
    io::write_mask_png(&args.out, &mask).context("writing the occlusion mask")?;
    println!(
        "{}: {:.2} % occluded or left-exclusive ({}x{})",
        args.out.display(),
        100.0 * gousm_model::occlusion::occluded_fraction(&mask),
        disp.width,
        disp.height
    );
    Ok(())
}
