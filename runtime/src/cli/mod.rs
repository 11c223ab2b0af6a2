//! One module per `gousm` subcommand: its `Args` (clap) and its `run`.

pub mod demo;
pub mod eval;
pub mod goapp;
pub mod infer;
pub mod occlusion;
pub mod rectify;
pub mod run;
pub mod synth;

use std::path::Path;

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
