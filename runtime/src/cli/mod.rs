//! One module per `gousm` subcommand: its `Args` (clap) and its `run`.

pub mod demo;
pub mod eval;
pub mod goapp;
pub mod infer;
pub mod occlusion;
pub mod rectify;
pub mod run;
pub mod synth;

use std::path::{Path, PathBuf};

/// The `--disp` input of the commands that post-process one disparity map.
#[derive(clap::Args)]
pub struct DisparityIn {
    /// Left disparity map: KITTI 16-bit PNG (value = d * 256) or PFM.
    #[arg(long)]
    pub disp: PathBuf,
}

impl DisparityIn {
    pub fn read(&self) -> anyhow::Result<gousm_model::DisparityMap> {
        Ok(gousm_model::io::read_disparity(&self.disp)?)
    }

    /// The file's name, for messages about it.
    pub fn name(&self) -> String {
        self.disp.display().to_string()
    }
}

/// The `left` and `right` images of a stereo pair, which must have one size (`kind` names the
/// pair the command expects in the error: "rectified", "stereo").
fn read_pair(
    left: &Path,
    right: &Path,
    kind: &str,
) -> anyhow::Result<(image::RgbImage, image::RgbImage)> {
    use anyhow::Context;
    let l = gousm_model::io::read_rgb(left).context("reading the left image")?;
    let r = gousm_model::io::read_rgb(right).context("reading the right image")?;
    if l.dimensions() != r.dimensions() {
        anyhow::bail!(
            "{} is {}x{} but {} is {}x{}: a {kind} pair must have one size",
            left.display(),
            l.width(),
            l.height(),
            right.display(),
            r.width(),
            r.height()
        );
    }
    Ok((l, r))
}

/// The occlusion mask of `disp`: read from `occ` (8-bit PNG, 255 = occluded), which must have
/// the size of `disp` (`disp_name` names it in the error), or, without a file, derived from
/// `disp` itself with the default parameters (paper Eq 7-8).
fn read_or_derive_mask(
    occ: Option<&Path>,
    disp: &gousm_model::DisparityMap,
    disp_name: &str,
) -> anyhow::Result<gousm_model::Mask> {
    use gousm_model::occlusion::{OcclusionDetector, OcclusionParams};
    let Some(p) = occ else {
        let mut m = gousm_model::Mask::new(disp.width, disp.height);
        OcclusionDetector::new(disp.width, OcclusionParams::default()).detect(disp, &mut m);
        return Ok(m);
    };
    let m = gousm_model::io::read_mask_png(p)?;
    if !m.same_size(disp) {
        anyhow::bail!(
            "{}: occlusion mask is {}x{} but {disp_name} is {}x{}",
            p.display(),
            m.width,
            m.height,
            disp.width,
            disp.height
        );
    }
    Ok(m)
}
