//! `gousm rectify`: rectify one stereo pair of a calibrated, unrectified camera
//! (`gousm_model::rectify`), so that `gousm infer` and `gousm run` can take it.

use std::path::PathBuf;

use anyhow::Context;
use gousm_model::io;
use gousm_model::rectify::{Rectifier, calib};

const AFTER_HELP: &str = "\
Calibration files (detected from the content):
  KITTI calib_cam_to_cam.txt   K_0i, D_0i, R_0i, T_0i, S_0i per camera, and R_rect_0i, P_rect_0i,
                               S_rect_0i when present (then used as the rectification)
  OpenCV YAML (cv::FileStorage) K1, D1, K2, D2 (or M1, M2), R, T and/or R1, R2, P1, P2;
                               image_width/image_height or imageSize when present; in one
                               file or several (--calib intrinsics.yml --calib extrinsics.yml)
Distortion: radial-tangential (k1, k2, p1, p2, k3). Without a rectification in the file, Bouguet's
(OpenCV stereoRectify, zero disparity at infinity, no alpha cropping) is computed.

Writes:
  DIR/left.png, DIR/right.png   the rectified pair (8-bit RGB, the rectified size)
  DIR/rig.json                  width, height, focal_px, cx, cy, cx_right, baseline_m of the
                                rectified rig (gousm infer --cloud --rig DIR/rig.json reads it)

Examples:
  gousm rectify --calib calib_cam_to_cam.txt --left image_02/0000000000.png \\
                --right image_03/0000000000.png --out rect
  gousm rectify --calib stereo.yml --left l.png --right r.png --out rect";

#[derive(clap::Args)]
#[command(after_help = AFTER_HELP)]
pub struct Args {
    /// Calibration: KITTI calib_cam_to_cam.txt or OpenCV stereo calibration YAML. Give it twice
    /// for OpenCV files that split it, such as intrinsics.yml and extrinsics.yml.
    #[arg(long, value_name = "FILE", required = true)]
    pub calib: Vec<PathBuf>,
    /// Left image of the unrectified pair (8-bit PNG, RGB or grey).
    #[arg(long)]
    pub left: PathBuf,
    /// Right image, same size as the left one.
    #[arg(long)]
    pub right: PathBuf,
    /// Output folder (created if missing).
    #[arg(long, value_name = "DIR")]
    pub out: PathBuf,
    /// KITTI cameras of the pair, left,right [default: 2,3 (colour) when the file has them, else
    /// 0,1].
    #[arg(long, value_name = "A,B", value_parser = calib::parse_camera_pair)]
    pub cameras: Option<(u8, u8)>,
}

pub fn run(args: Args) -> anyhow::Result<()> {
    let cal = calib::read_calib_files(&args.calib, args.cameras)?;
    let (left, right) = super::read_pair(&args.left, &args.right, "stereo")?;
    let size = (left.width() as usize, left.height() as usize);
    cal.check_image_size(&args.left.display().to_string(), size.0, size.1)?;
    let t0 = std::time::Instant::now();
    let rect = Rectifier::new(&cal, size)?;
    let built = t0.elapsed();
    let t1 = std::time::Instant::now();
    let (l, r) = rect.rectify_rgb(&left, &right)?;
    let remapped = t1.elapsed();
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("creating {}", args.out.display()))?;
    let (lp, rp) = (args.out.join("left.png"), args.out.join("right.png"));
    io::write_rgb(&lp, &l)?;
    io::write_rgb(&rp, &r)?;
    let rig = rect.rig();
    let rig_path = args.out.join("rig.json");
    let json = serde_json::to_string_pretty(rig).context("rig.json")?;
    std::fs::write(&rig_path, json + "\n")
        .with_context(|| format!("writing {}", rig_path.display()))?;
    eprintln!(
        "gousm rectify: {}x{} -> {}x{}, focal {:.2} px, baseline {:.4} m, principal point \
         ({:.2}, {:.2}); tables {:.1} ms, pair {:.1} ms -> {}",
        size.0,
        size.1,
        rig.width,
        rig.height,
        rig.focal_px,
        rig.baseline_m,
        rig.cx,
        rig.cy,
        built.as_secs_f64() * 1e3,
        remapped.as_secs_f64() * 1e3,
        args.out.display()
    );
    Ok(())
}
