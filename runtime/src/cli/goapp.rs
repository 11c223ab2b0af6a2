//! `gousm goapp`: GOAPP post-processing (paper Alg 2) of one disparity map.

use std::path::PathBuf;

use anyhow::Context;
use gousm_model::goapp::{DEFAULT_NEIGHBOURS, Goapp};
use gousm_model::io;

#[derive(clap::Args)]
pub struct Args {
    #[command(flatten)]
    pub input: super::DisparityIn,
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
    let mut disp = args.input.read()?;
    let mask = super::read_or_derive_mask(args.occ.as_deref(), &disp, &args.input.name())?;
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
