//! `gousm goapp`: GOAPP post-processing (paper Alg 2) of one disparity map.

use std::path::PathBuf;

use anyhow::Context;
use gousm_model::goapp::{DEFAULT_NEIGHBOURS, Goapp};
use gousm_model::occlusion::{OcclusionDetector, OcclusionParams};
use gousm_model::{Mask, io};

#[derive(clap::Args)]
pub struct Args {
    /// Left disparity map: KITTI 16-bit PNG or PFM.
    #[arg(long)]
    pub disp: PathBuf,
    /// Output disparity map (KITTI 16-bit PNG).
    #[arg(long)]
    pub out: PathBuf,
    /// Number of neighbours N averaged per filled pixel.
    #[arg(long, default_value_t = DEFAULT_NEIGHBOURS)]
    pub neighbours: usize,
    /// Occlusion mask to use (8-bit PNG, 255 = occluded); derived from --disp when absent.
    #[arg(long)]
    pub occ: Option<PathBuf>,
}

pub fn run(args: Args) -> anyhow::Result<()> {
    if args.neighbours == 0 {
        anyhow::bail!("--neighbours must be at least 1");
    }
    let mut disp = io::read_disparity(&args.disp)?;
    let mask = match &args.occ {
        Some(p) => {
            let m = io::read_mask_png(p)?;
            if !m.same_size(&disp) {
                anyhow::bail!(
                    "{}: mask is {}x{} but {} is {}x{}",
                    p.display(),
                    m.width,
                    m.height,
                    args.disp.display(),
                    disp.width,
                    disp.height
                );
            }
            m
        }
        None => {
            let mut m = Mask::new(disp.width, disp.height);
            OcclusionDetector::new(disp.width, OcclusionParams::default()).detect(&disp, &mut m);
            m
        }
    };
    Goapp::new(disp.width, args.neighbours).apply(&mut disp, &mask);
    io::write_disparity_png(&args.out, &disp).context("writing the post-processed disparity")?;
    println!(
        "{}: filled {} occluded pixels (N = {})",
        args.out.display(),
        mask.data.iter().filter(|&&m| m != 0).count(),
        args.neighbours
    );
    Ok(())
}
