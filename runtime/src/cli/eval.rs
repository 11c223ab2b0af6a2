//! `gousm eval`: the paper's Sec 5.1 metrics of one predicted disparity map against ground truth,
//! over all valid, non-occluded and occluded pixels.

use std::path::PathBuf;

use anyhow::Context;
use gousm_model::{io, metrics};

#[derive(clap::Args)]
pub struct Args {
    /// Predicted disparity (KITTI 16-bit PNG or PFM).
    #[arg(long)]
    pub pred: PathBuf,
    /// Ground-truth disparity (KITTI 16-bit PNG or PFM; 0 = no value).
    #[arg(long)]
    pub gt: PathBuf,
    /// Occlusion mask (8-bit PNG, 255 = occluded); derived from the ground truth when absent.
    #[arg(long)]
    pub occ: Option<PathBuf>,
    /// Focal length in pixels, for the depth metrics (with --baseline).
    #[arg(long, requires = "baseline")]
    pub focal: Option<f32>,
    /// Baseline in metres, for the depth metrics (with --focal).
    #[arg(long, requires = "focal")]
    pub baseline: Option<f32>,
    /// Print JSON with keys all/noc/occ instead of a table.
    #[arg(long)]
    pub json: bool,
}

fn check_size(
    path: &std::path::Path,
    what: &str,
    w: usize,
    h: usize,
    gw: usize,
    gh: usize,
) -> anyhow::Result<()> {
    if (w, h) != (gw, gh) {
        anyhow::bail!(
            "{}: {what} is {w}x{h} but the ground truth is {gw}x{gh}",
            path.display()
        );
    }
    Ok(())
}

pub fn run(args: Args) -> anyhow::Result<()> {
    let pred = io::read_disparity(&args.pred)?;
    let gt = io::read_disparity(&args.gt)?;
    check_size(
        &args.pred,
        "prediction",
        pred.width,
        pred.height,
        gt.width,
        gt.height,
    )?;
    let occ = super::read_or_derive_mask(args.occ.as_deref(), &gt, "the ground truth")?;
    let calib = match (args.focal, args.baseline) {
        (Some(f), Some(b)) if f > 0.0 && b > 0.0 && f.is_finite() && b.is_finite() => Some((f, b)),
        (Some(_), Some(_)) => anyhow::bail!("--focal and --baseline must be positive"),
        _ => None,
    };
    let report = metrics::evaluate(&pred, &gt, &occ, calib).context("evaluating")?;
    if args.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        print!("{}", report.to_markdown());
        if calib.is_none() {
            println!("(depth metrics need --focal and --baseline)");
        }
    }
    Ok(())
}
