//! `gousm-camera --calib`: a folder of unrectified pairs from a calibrated camera is published
//! rectified. The frames that arrive over shared memory must equal, byte for byte, the library's
//! rectification of the same files (`Rectifier`, whose geometry `tests/rectify_rig.rs` checks
//! against a synthetic rig), and their headers must carry the rectified rig's focal length,
//! baseline and principal point. Both calibration formats; bad combinations fail with one line.

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::Duration;

use gousm_geom::rectify::calib::{parse_opencv, write_kitti};
use gousm_geom::rectify::{Rectifier, StereoCalib};
use gousm_ipc::{FrameSubscriber, ServiceNames, Wait, create_node};

const CAMERA: &str = env!("CARGO_BIN_EXE_gousm-camera");
const W: u32 = 160;
const H: u32 = 96;

/// A camera pair with different intrinsics, a small rotation between the cameras and
/// radial-tangential distortion, as OpenCV's stereoCalibrate writes it.
const OPENCV_YAML: &str = "%YAML:1.0
---
image_width: 160
image_height: 96
K1: !!opencv-matrix
   rows: 3
   cols: 3
   dt: d
   data: [ 140.0, 0., 81.3, 0., 140.6, 47.2, 0., 0., 1. ]
D1: !!opencv-matrix
   rows: 1
   cols: 5
   dt: d
   data: [ -0.21, 0.05, 8.0e-4, -5.0e-4, 0. ]
K2: !!opencv-matrix
   rows: 3
   cols: 3
   dt: d
   data: [ 142.0, 0., 78.4, 0., 141.7, 49.1, 0., 0., 1. ]
D2: !!opencv-matrix
   rows: 1
   cols: 5
   dt: d
   data: [ -0.19, 0.04, -6.0e-4, 4.0e-4, 0. ]
R: !!opencv-matrix
   rows: 3
   cols: 3
   dt: d
   data: [ 0.999910002214, -0.006095766946, -0.011951112826, 0.005999532008, 0.999949424824,
       -0.008071766205, 0.011999712002, 0.007999338680, 0.999896003339 ]
T: !!opencv-matrix
   rows: 3
   cols: 1
   dt: d
   data: [ -0.12, 0.002, -0.001 ]
";

fn temp_dir(test: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("gousm-camera-calib-{}-{test}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(d.join("left")).unwrap();
    std::fs::create_dir_all(d.join("right")).unwrap();
    d
}

/// A textured unrectified pair (hash noise plus gradients, different per view).
fn write_pair(dir: &Path) -> (image::RgbImage, image::RgbImage) {
    let img = |salt: u32| {
        image::RgbImage::from_fn(W, H, |x, y| {
            let h = (x.wrapping_mul(73_856_093) ^ y.wrapping_mul(19_349_663) ^ salt)
                .wrapping_mul(2_654_435_761);
            image::Rgb([(h >> 24) as u8, (x * 255 / W) as u8, (y * 255 / H) as u8])
        })
    };
    let (l, r) = (img(1), img(2));
    l.save(dir.join("left/000000.png")).unwrap();
    r.save(dir.join("right/000000.png")).unwrap();
    (l, r)
}

fn calib() -> StereoCalib {
    parse_opencv(OPENCV_YAML, Path::new("stereo.yml")).unwrap()
}

struct Camera(Child);

impl Drop for Camera {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

/// Runs the camera on `dir` with `calib_file` and returns the first frame it publishes.
fn first_frame(
    test: &str,
    dir: &Path,
    calib_file: &Path,
) -> (gousm_ipc::FrameHeader, Vec<u8>, Vec<u8>) {
    let prefix = format!("gousmtest/{}/{test}", std::process::id());
    let (node, _) = create_node(test).unwrap();
    let mut sub = FrameSubscriber::new(&node, &ServiceNames::new(&prefix).unwrap()).unwrap();
    let _camera = Camera(
        Command::new(CAMERA)
            .args(["--source", dir.to_str().unwrap(), "--loop", "--rate", "50"])
            .arg("--calib")
            .arg(calib_file)
            .args(["--service-prefix", &prefix, "--wait-subscribers", "1"])
            .stdout(Stdio::null())
            .spawn()
            .unwrap(),
    );
    for _ in 0..600 {
        if let Wait::Sample(f) = sub.wait_latest(Duration::from_millis(100)).unwrap() {
            return (*f.header(), f.left().to_vec(), f.right().to_vec());
        }
    }
    panic!(
        "no frame from gousm-camera --calib {}",
        calib_file.display()
    );
}

fn check_rectified(
    test: &str,
    calib_file: &Path,
    dir: &Path,
    l: &image::RgbImage,
    r: &image::RgbImage,
) {
    let rect = Rectifier::new(&calib(), (W as usize, H as usize)).unwrap();
    let (want_l, want_r) = rect.rectify_rgb(l, r).unwrap();
    let (h, got_l, got_r) = first_frame(test, dir, calib_file);
    let rig = rect.rig();
    assert_eq!(
        (h.width as usize, h.height as usize),
        (rig.width, rig.height)
    );
    assert_eq!(h.row_stride, 3 * h.width);
    assert!(
        got_l == want_l.as_raw()[..],
        "left frame differs from the library's rectification"
    );
    assert!(
        got_r == want_r.as_raw()[..],
        "right frame differs from the library's rectification"
    );
    assert_eq!(h.focal_px, rig.focal_px as f32);
    assert_eq!(h.baseline_m, rig.baseline_m as f32);
    assert_eq!((h.cx, h.cy), (rig.cx as f32, rig.cy as f32));
    // The rig is the calibration's, not the camera's defaults.
    assert!(
        (h.baseline_m - 0.12).abs() < 0.005,
        "baseline {}",
        h.baseline_m
    );
}

#[test]
fn opencv_calibration_publishes_the_rectified_pair_and_rig() {
    let dir = temp_dir("opencv");
    let (l, r) = write_pair(&dir);
    let file = dir.join("stereo.yml");
    std::fs::write(&file, OPENCV_YAML).unwrap();
    check_rectified("calib-opencv", &file, &dir, &l, &r);
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn kitti_calibration_publishes_the_rectified_pair_and_rig() {
    let dir = temp_dir("kitti");
    let (l, r) = write_pair(&dir);
    let file = dir.join("calib_cam_to_cam.txt");
    std::fs::write(&file, write_kitti(&calib()).unwrap()).unwrap();
    check_rectified("calib-kitti", &file, &dir, &l, &r);
    let _ = std::fs::remove_dir_all(&dir);
}

/// Runs the camera to its end and returns (success, stderr).
fn run_camera(args: &[&str]) -> (bool, String) {
    let out = Command::new(CAMERA).args(args).output().unwrap();
    (
        out.status.success(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

#[test]
fn bad_calibrated_sources_fail_with_one_line() {
    let dir = temp_dir("bad");
    write_pair(&dir);
    let file = dir.join("stereo.yml");
    std::fs::write(&file, OPENCV_YAML).unwrap();
    let (d, f) = (dir.to_str().unwrap(), file.to_str().unwrap());
    let cases: [(&[&str], &str); 4] = [
        (
            &["--source", "synthetic", "--calib", f],
            "needs a folder source",
        ),
        (
            &[
                "--source", d, "--calib", f, "--width", "64", "--height", "32",
            ],
            "excludes --width",
        ),
        (
            &["--source", d, "--calib", "/nonexistent/stereo.yml"],
            "/nonexistent/stereo.yml",
        ),
        // A calibration of another image size.
        (
            &["--source", d, "--calib", &write_other_size(&dir)],
            "160x96",
        ),
    ];
    for (args, want) in cases {
        let (ok, err) = run_camera(&[args, &["--frames", "1", "--rate", "0"]].concat());
        assert!(!ok, "{args:?} succeeded");
        // The error is the last line (the lines before it are the camera's progress log).
        let last = err.trim().lines().last().unwrap_or_default();
        assert!(last.starts_with("gousm-camera: "), "{args:?}: {err:?}");
        assert!(last.contains(want), "{args:?}: {last:?} lacks {want:?}");
        assert!(!err.contains("panicked"), "{err}");
    }
    let _ = std::fs::remove_dir_all(&dir);
}

fn write_other_size(dir: &Path) -> String {
    let p = dir.join("other.yml");
    let text = OPENCV_YAML.replace("image_width: 160", "image_width: 320");
    std::fs::write(&p, text).unwrap();
    p.to_str().unwrap().to_string()
}
