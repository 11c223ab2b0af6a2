//! The network on pairs that went through an unrectified camera and back: rendered rectified pairs
//! are warped into the raw images of a rig with other intrinsics, rotated cameras and radial-
//! tangential distortion (by a warp written here, independent of the library), rectified again
//! with the library's remap tables, and the default weights' D1 on them must match D1 on the
//! rendered pairs within 1 point.

use glam::{DMat3, DVec3};
use gousm_model::metrics::evaluate;
use gousm_model::net;
use gousm_model::rectify::{Camera, Rectification, Rectifier, StereoCalib};
use gousm_model::synth::{SynthConfig, render_pair};
use gousm_tests::camera;
use gousm_train::predict;
use image::RgbImage;

const W: usize = 640;
const H: usize = 192;

const D_LEFT: [f64; 5] = [-0.12, 0.03, 5e-4, -3e-4, 0.0];
const D_RIGHT: [f64; 5] = [-0.10, 0.02, -4e-4, 2e-4, 0.0];

/// Raw cameras (wider than the rendered view, so that they cover it despite the rotations) and a
/// rectification whose rectified rig is the renderer's: f = 370 px, centre principal point,
/// B = 0.54 m.
fn calib(sc: &SynthConfig) -> StereoCalib {
    let (f, b) = (sc.focal_px as f64, sc.baseline_m as f64);
    let (cx, cy) = ((W as f64 - 1.0) / 2.0, (H as f64 - 1.0) / 2.0);
    let p = |tx: f64| [[f, 0.0, cx, tx], [0.0, f, cy, 0.0], [0.0, 0.0, 1.0, 0.0]];
    let rot = |x: f64, y: f64, z: f64| {
        DMat3::from_rotation_z(z) * DMat3::from_rotation_y(y) * DMat3::from_rotation_x(x)
    };
    StereoCalib {
        left: camera(335.0, 336.0, 322.0, 93.0, &D_LEFT),
        right: camera(338.0, 337.0, 316.0, 98.0, &D_RIGHT),
        extrinsics: None,
        image_size: Some((W, H)),
        rectified_size: None,
        rectification: Some(Rectification {
            r1: rot(0.006, -0.008, 0.004),
            r2: rot(-0.005, 0.009, -0.003),
            p1: p(0.0),
            p2: p(-f * b),
        }),
        source: "synthetic rig".into(),
        size_field: "image size".into(),
    }
}

/// Undistorted normalised coordinates of raw pixel `(x, y)` (fixed-point iteration).
fn undistort(kk: &DMat3, d: &[f64; 5], x: f64, y: f64) -> (f64, f64) {
    let (fx, fy, cx, cy) = (kk.x_axis.x, kk.y_axis.y, kk.z_axis.x, kk.z_axis.y);
    let (xd, yd) = ((x - cx) / fx, (y - cy) / fy);
    let (mut xu, mut yu) = (xd, yd);
    for _ in 0..40 {
        let r2 = xu * xu + yu * yu;
        let radial = 1.0 + d[0] * r2 + d[1] * r2 * r2 + d[4] * r2 * r2 * r2;
        let tx = 2.0 * d[2] * xu * yu + d[3] * (r2 + 2.0 * xu * xu);
        let ty = d[2] * (r2 + 2.0 * yu * yu) + 2.0 * d[3] * xu * yu;
        xu = (xd - tx) / radial;
        yu = (yd - ty) / radial;
    }
    (xu, yu)
}

/// The raw image of a camera seeing the rectified image `img`: each raw pixel's ray, turned into
/// the rectified frame and projected with the rectified projection, sampled bilinearly.
fn unrectify(
    img: &RgbImage,
    cam: &Camera,
    d: &[f64; 5],
    rot: DMat3,
    p: &[[f64; 4]; 3],
) -> RgbImage {
    let src = img.as_raw();
    let at = |x: i64, y: i64, c: usize| -> f64 {
        let (x, y) = (x.clamp(0, W as i64 - 1), y.clamp(0, H as i64 - 1));
        src[(y as usize * W + x as usize) * 3 + c] as f64
    };
    RgbImage::from_fn(W as u32, H as u32, |x, y| {
        let (xn, yn) = undistort(&cam.k, d, x as f64, y as f64);
        let q = rot * DVec3::new(xn, yn, 1.0);
        let u = p[0][0] * q.x / q.z + p[0][2];
        let v = p[1][1] * q.y / q.z + p[1][2];
        let (u0, v0) = (u.floor(), v.floor());
        let (a, b) = (u - u0, v - v0);
        let (u0, v0) = (u0 as i64, v0 as i64);
        let mut px = [0u8; 3];
        for (c, out) in px.iter_mut().enumerate() {
            let val = (1.0 - b) * ((1.0 - a) * at(u0, v0, c) + a * at(u0 + 1, v0, c))
                + b * ((1.0 - a) * at(u0, v0 + 1, c) + a * at(u0 + 1, v0 + 1, c));
            *out = val.round().clamp(0.0, 255.0) as u8;
        }
        image::Rgb(px)
    })
}

#[test]
fn d1_after_an_unrectified_camera_matches_the_rendered_pairs() {
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../model/weights");
    let stem = net::embedded::FILE_STEM;
    let cfg = net::load_config(&root.join(format!("{stem}.json"))).unwrap();
    let dev = gousm_train::Device::Cpu;
    let (model, _) =
        net::load_weights(&root.join(format!("{stem}.safetensors")), &cfg, &dev).unwrap();
    let sc = SynthConfig::default();
    assert_eq!((sc.width, sc.height), (W, H));
    let cal = calib(&sc);
    let rect = Rectifier::new(&cal, (W, H)).unwrap();
    let rr = cal.rectification.unwrap();
    let (mut d1_rendered, mut d1_round_trip, mut black) = (0.0, 0.0, 0usize);
    let seeds = [101u64, 202, 303, 404];
    for &seed in &seeds {
        let s = render_pair(&sc, seed);
        let raw_l = unrectify(&s.left, &cal.left, &D_LEFT, rr.r1, &rr.p1);
        let raw_r = unrectify(&s.right, &cal.right, &D_RIGHT, rr.r2, &rr.p2);
        let (l, r) = rect.rectify_rgb(&raw_l, &raw_r).unwrap();
        // The raw cameras cover the rendered view: (almost) no black border comes back.
        black += l
            .pixels()
            .chain(r.pixels())
            .filter(|p| p.0 == [0, 0, 0])
            .count();
        let a = predict(&model, 3, &s.left, &s.right, &dev).unwrap();
        let b = predict(&model, 3, &l, &r, &dev).unwrap();
        d1_rendered += evaluate(&a, &s.disparity, &s.occlusion, None)
            .unwrap()
            .all
            .d1;
        d1_round_trip += evaluate(&b, &s.disparity, &s.occlusion, None)
            .unwrap()
            .all
            .d1;
    }
    let n = seeds.len() as f64;
    let (a, b) = (100.0 * d1_rendered / n, 100.0 * d1_round_trip / n);
    eprintln!(
        "D1-all: rendered pairs {a:.2} %, through the unrectified rig and back {b:.2} % ({black} \
         black pixels)"
    );
    assert!(black < W * H / 100, "{black} black pixels");
    assert!((a - b).abs() < 1.0, "D1 {a:.2} % vs {b:.2} %");
}
