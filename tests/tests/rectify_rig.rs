//! Rectification of a synthetic unrectified rig: two cameras with different intrinsics, a known
//! small rotation between them and radial-tangential distortion. Known 3-D points are projected
//! into both raw images as small Gaussian spots (with a projection written here, independent of the
//! library's); after rectification through the remap tables each spot's centroid must lie on the
//! same row in both images (within 0.1 px), where the rectification's geometry puts it, at the
//! disparity f B / Z. Both calibration file formats round-trip exactly.

use std::path::Path;

use glam::{DMat3, DVec3, EulerRot};
use gousm_model::rectify::calib::{parse_kitti, parse_opencv, write_kitti, write_opencv};
use gousm_model::rectify::{Rectifier, StereoCalib};
use gousm_tests::camera;

const W: usize = 480;
const H: usize = 240;
const BACKGROUND: f64 = 20.0;
const AMPLITUDE: f64 = 220.0;
const SIGMA: f64 = 1.5;

const D_LEFT: [f64; 5] = [-0.28, 0.09, 8e-4, -5e-4, -0.01];
const D_RIGHT: [f64; 5] = [-0.25, 0.07, -6e-4, 4e-4, 0.0];

fn rotation() -> DMat3 {
    // About 0.5, 0.8 and 0.3 degrees.
    DMat3::from_euler(EulerRot::XYZ, 0.009, -0.014, 0.006)
}

fn translation() -> DVec3 {
    DVec3::new(-0.54, 0.008, -0.005)
}

fn rig() -> StereoCalib {
    StereoCalib {
        left: camera(400.0, 401.5, 243.2, 117.6, &D_LEFT),
        right: camera(404.0, 403.0, 236.9, 122.3, &D_RIGHT),
        extrinsics: Some((rotation(), translation())),
        image_size: Some((W, H)),
        rectified_size: None,
        rectification: None,
        source: "synthetic rig".into(),
        size_field: "image size".into(),
    }
}

/// Pinhole projection with radial-tangential distortion, written out (not the library's).
fn project(fx: f64, fy: f64, cx: f64, cy: f64, d: &[f64; 5], p: DVec3) -> (f64, f64) {
    let (x, y) = (p.x / p.z, p.y / p.z);
    let r2 = x * x + y * y;
    let radial = 1.0 + d[0] * r2 + d[1] * r2 * r2 + d[4] * r2 * r2 * r2;
    let xd = x * radial + 2.0 * d[2] * x * y + d[3] * (r2 + 2.0 * x * x);
    let yd = y * radial + d[2] * (r2 + 2.0 * y * y) + 2.0 * d[3] * x * y;
    (fx * xd + cx, fy * yd + cy)
}

/// Known points in the left camera frame: a 9 x 5 grid of directions, one depth per grid row (so
/// that spots of one row shift together in the right view and never overlap).
fn points() -> Vec<DVec3> {
    let mut out = Vec::new();
    for (j, z) in [5.0, 9.0, 16.0, 30.0, 12.0].into_iter().enumerate() {
        for i in 0..9 {
            let x = -0.42 + 0.1 * i as f64;
            let y = -0.2 + 0.1 * j as f64;
            out.push(DVec3::new(x * z, y * z, z));
        }
    }
    out
}

fn draw(spots: &[(f64, f64)]) -> Vec<u8> {
    let mut img = vec![BACKGROUND; W * H];
    for &(sx, sy) in spots {
        let (x0, y0) = (sx.round() as i64, sy.round() as i64);
        for y in y0 - 7..=y0 + 7 {
            for x in x0 - 7..=x0 + 7 {
                if x < 0 || y < 0 || x >= W as i64 || y >= H as i64 {
                    continue;
                }
                let r2 = (x as f64 - sx).powi(2) + (y as f64 - sy).powi(2);
                img[y as usize * W + x as usize] += AMPLITUDE * (-r2 / (2.0 * SIGMA * SIGMA)).exp();
            }
        }
    }
    img.iter().map(|v| v.round().min(255.0) as u8).collect()
}

/// Background-subtracted centroid in a window of radius 5 around `(u, v)`.
fn centroid(img: &[u8], w: usize, h: usize, (u, v): (f64, f64)) -> (f64, f64) {
    let (x0, y0) = (u.round() as i64, v.round() as i64);
    let (mut s, mut sx, mut sy) = (0.0, 0.0, 0.0);
    for y in y0 - 5..=y0 + 5 {
        for x in x0 - 5..=x0 + 5 {
            assert!(
                x >= 0 && y >= 0 && x < w as i64 && y < h as i64,
                "spot at the border"
            );
            let m = (img[y as usize * w + x as usize] as f64 - BACKGROUND).max(0.0);
            s += m;
            sx += m * x as f64;
            sy += m * y as f64;
        }
    }
    assert!(s > 1000.0, "no spot near ({u:.1}, {v:.1})");
    (sx / s, sy / s)
}

#[test]
fn rectified_spots_share_rows_and_have_the_right_disparity() {
    let calib = rig();
    let (r, t) = (rotation(), translation());
    let pts = points();
    let left_spots: Vec<_> = pts
        .iter()
        .map(|&p| project(400.0, 401.5, 243.2, 117.6, &D_LEFT, p))
        .collect();
    let right_spots: Vec<_> = pts
        .iter()
        .map(|&p| project(404.0, 403.0, 236.9, 122.3, &D_RIGHT, r * p + t))
        .collect();
    let (left, right) = (draw(&left_spots), draw(&right_spots));

    let rect = Rectifier::new(&calib, (W, H)).unwrap();
    let (mut lo, mut ro) = (vec![0u8; W * H], vec![0u8; W * H]);
    rect.rectify_pair(&left, &right, 1, &mut lo, &mut ro)
        .unwrap();
    let rig = *rect.rig();
    let rr = *rect.rectification();
    assert!((rig.baseline_m - t.length()).abs() < 1e-9);

    let (mut worst_row, mut worst_pos, mut worst_disp) = (0.0f64, 0.0f64, 0.0f64);
    let mut raw_rows = 0.0f64;
    for (i, &p) in pts.iter().enumerate() {
        // Where the rectification's geometry puts the point in the rectified left image.
        let q = rr.r1 * p;
        let want = (
            rig.focal_px * q.x / q.z + rig.cx,
            rig.focal_px * q.y / q.z + rig.cy,
        );
        let want_disp = rig.focal_px * rig.baseline_m / q.z;
        let l = centroid(&lo, W, H, want);
        let r = centroid(&ro, W, H, (want.0 - want_disp, want.1));
        worst_row = worst_row.max((l.1 - r.1).abs());
        worst_pos = worst_pos
            .max((l.0 - want.0).abs())
            .max((l.1 - want.1).abs());
        worst_disp = worst_disp.max(((l.0 - r.0) - want_disp).abs());
        raw_rows = raw_rows.max((left_spots[i].1 - right_spots[i].1).abs());
    }
    eprintln!(
        "row difference {worst_row:.4} px (raw images: {raw_rows:.2} px), position {worst_pos:.4} \
         px, disparity {worst_disp:.4} px"
    );
    // The raw pair is far from rectified, the rectified one within 0.1 px.
    assert!(raw_rows > 3.0, "{raw_rows}");
    assert!(worst_row < 0.1, "rows differ by {worst_row} px");
    assert!(
        worst_pos < 0.1,
        "spots {worst_pos} px from their rectified position"
    );
    assert!(worst_disp < 0.1, "disparity off by {worst_disp} px");
}

#[test]
fn both_file_formats_round_trip_exactly() {
    let mut calib = rig();
    // With the computed rectification stored too, so R1 R2 P1 P2 / R_rect P_rect go through.
    calib.rectification = Some(calib.rectification((W, H)).unwrap());

    let path = Path::new("stereo.yml");
    let back = parse_opencv(&write_opencv(&calib), path).unwrap();
    let want = StereoCalib {
        source: path.into(),
        size_field: "image_width, image_height".into(),
        ..calib.clone()
    };
    assert_eq!(back, want);

    let path = Path::new("calib_cam_to_cam.txt");
    let back = parse_kitti(&write_kitti(&calib).unwrap(), path, None).unwrap();
    let want = StereoCalib {
        source: path.into(),
        size_field: "S_00".into(),
        rectified_size: Some((W, H)),
        ..calib.clone()
    };
    assert_eq!(back, want);

    // Without the rectification, and without R T (only R1 R2 P1 P2) in the YAML.
    let mut plain = rig();
    plain.extrinsics = None;
    plain.rectification = calib.rectification;
    let back = parse_opencv(&write_opencv(&plain), Path::new("r.yml")).unwrap();
    assert_eq!(back.extrinsics, None);
    assert_eq!(back.rectification, calib.rectification);
}
