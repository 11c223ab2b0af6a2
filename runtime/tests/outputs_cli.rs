//! `gousm infer --color --overlay --cloud` and `gousm rectify`: what they write, and one clear
//! line for bad input.

use std::path::Path;
use std::process::Output;

use glam::{DMat3, DVec3, EulerRot};
use gousm_model::io::colormap::LEGEND_HEIGHT;
use gousm_model::rectify::calib::{write_kitti, write_opencv};
use gousm_model::rectify::{Camera, Distortion, Rectifier, StereoCalib};

mod common;
use common::{fails_with, gousm, infer_args, ok, pair, picture, s, tmp};

/// `gousm rectify --calib C... --left l --right r --out o EXTRA...`.
fn rectify(calibs: &[&Path], l: &Path, r: &Path, o: &Path, extra: &[&str]) -> Output {
    let mut a = vec!["rectify"];
    for c in calibs {
        a.extend(["--calib", s(c)]);
    }
    a.extend(["--left", s(l), "--right", s(r), "--out", s(o)]);
    a.extend_from_slice(extra);
    gousm(&a)
}

/// (vertex count, records) of a PLY file as `gousm infer` writes it.
fn read_ply(path: &Path) -> Vec<([f32; 3], [u8; 3])> {
    let bytes = std::fs::read(path).unwrap();
    let end = b"end_header\n";
    let at = bytes.windows(end.len()).position(|w| w == end).unwrap();
    let header = std::str::from_utf8(&bytes[..at]).unwrap();
    assert!(header.starts_with("ply\nformat binary_little_endian 1.0\n"));
    let n: usize = header
        .lines()
        .find_map(|l| l.strip_prefix("element vertex "))
        .unwrap()
        .parse()
        .unwrap();
    let data = &bytes[at + end.len()..];
    assert_eq!(data.len(), n * 15);
    data.chunks_exact(15)
        .map(|r| {
            let f = |i: usize| f32::from_le_bytes(r[i..i + 4].try_into().unwrap());
            ([f(0), f(4), f(8)], [r[12], r[13], r[14]])
        })
        .collect()
}

#[test]
fn infer_writes_picture_overlay_and_cloud() {
    let d = tmp("infer");
    let (l, r) = pair(&d, 200, 40, 1);
    let o = d.join("o.png");
    let (c, ov, p) = (d.join("c.png"), d.join("ov.png"), d.join("p.ply"));
    let flags = ["--random-weights", "--max-disp", "64", "--color", s(&c)];
    let outputs = ["--overlay", s(&ov), "--cloud", s(&p)];
    let err = ok(&gousm(
        &[&infer_args(&l, &r, &o)[..], &flags, &outputs].concat(),
    ));
    // Default rig: the synthetic one at 200 px width, 370 * 200 / 640 = 115.625 px.
    assert!(
        err.contains("focal 115.625 px, baseline 0.54 m, principal point (99.5, 19.5)"),
        "{err}"
    );
    let pic = image::open(&c).unwrap().to_rgb8();
    assert_eq!(pic.dimensions(), (200, 40 + LEGEND_HEIGHT as u32));
    let disp = gousm_model::io::read_disparity(&o).unwrap();
    let range = gousm_model::io::colormap::DisparityRange::up_to(64.0).unwrap();
    let want = gousm_model::io::colormap::colorize(&disp, &range);
    // The picture's body is the disparity read back from the 16-bit PNG (1/256 px rounding can
    // move a value across a colour level).
    let differ = want
        .pixels()
        .zip(pic.pixels())
        .filter(|(a, b)| a.0.iter().zip(b.0).any(|(x, y)| x.abs_diff(y) > 3))
        .count();
    assert_eq!(differ, 0);
    let overlay = image::open(&ov).unwrap().to_rgb8();
    assert_eq!(overlay.dimensions(), (200, 40));
    // The overlay is the left image tinted where the disparity's occlusion mask says (the mask of
    // the disparity read back from the PNG may differ at a few pixels).
    let left = image::open(&l).unwrap().to_rgb8();
    let mut mask = gousm_model::Mask::new(200, 40);
    gousm_model::occlusion::occlusion_mask(&disp, &Default::default(), &mut mask);
    let want = gousm_model::io::colormap::occlusion_overlay(&left, &mask).unwrap();
    let differ = want
        .pixels()
        .zip(overlay.pixels())
        .filter(|(a, b)| a != b)
        .count();
    assert!(differ <= 80, "{differ} of 8000 overlay pixels differ");
    // Every cloud point is the pixel it came from, at the depth of the written disparity.
    let (f, b, cx, cy) = (115.625f32, 0.54f32, 99.5f32, 19.5f32);
    let pts = read_ply(&p);
    assert!(!pts.is_empty());
    let mut seen = std::collections::HashSet::new();
    for (xyz, rgb) in &pts {
        let [x, y, z] = *xyz;
        assert!(z > 0.0 && z <= 100.0, "{xyz:?}");
        let (u, v) = (x * f / z + cx, y * f / z + cy);
        let (ui, vi) = (u.round(), v.round());
        assert!(
            (u - ui).abs() < 1e-3 && (v - vi).abs() < 1e-3,
            "{xyz:?} -> ({u}, {v})"
        );
        let (ui, vi) = (ui as u32, vi as u32);
        assert!(seen.insert((ui, vi)), "pixel ({ui}, {vi}) twice");
        assert_eq!(*rgb, left.get_pixel(ui, vi).0);
        let dpng = disp.get(ui as usize, vi as usize);
        assert!(
            (f * b / z - dpng).abs() <= 0.5 / 256.0 + 1e-3,
            "{} vs {dpng}",
            f * b / z
        );
    }
    let valid = disp
        .data
        .iter()
        .filter(|&&v| v > 0.0 && f * b / v <= 100.0)
        .count();
    assert!(
        pts.len().abs_diff(valid) <= 2,
        "{} points, {valid} valid pixels",
        pts.len()
    );
}

#[test]
fn infer_rig_file_and_flags_set_the_cloud_geometry() {
    let d = tmp("rig");
    let (l, r) = pair(&d, 64, 32, 3);
    let (o, p) = (d.join("o.png"), d.join("p.ply"));
    let rig = d.join("rig.json");
    std::fs::write(
        &rig,
        r#"{"focal_px": 100.0, "baseline_m": 0.25, "cx": 30.0, "cy": 15.0}"#,
    )
    .unwrap();
    let base = [&infer_args(&l, &r, &o)[..], &["--random-weights"]].concat();
    let with = |extra: &[&str]| gousm(&[&base[..], extra].concat());
    let err = ok(&with(&["--cloud", s(&p), "--rig", s(&rig), "--cy", "16"]));
    assert!(
        err.contains("focal 100 px, baseline 0.25 m, principal point (30, 16)"),
        "{err}"
    );
    let bad = d.join("bad.json");
    std::fs::write(&bad, r#"{"focal_px": 100.0}"#).unwrap();
    fails_with(
        &with(&["--cloud", s(&p), "--rig", s(&bad)]),
        "bad.json: baseline_m missing",
    );
    fails_with(&with(&["--cloud", s(&p), "--baseline", "0"]), "--baseline");
    fails_with(
        &with(&["--cloud", s(&p), "--max-depth", "0"]),
        "--max-depth 0",
    );
    fails_with(
        &with(&["--color-min", "10", "--color-max", "5"]),
        "--color-min 10 --color-max 5",
    );
    // Narrow images and --no-legend: the picture has the input's size.
    let c = d.join("c.png");
    ok(&with(&["--color", s(&c)]));
    assert_eq!(image::open(&c).unwrap().height(), 32);
}

fn calib() -> StereoCalib {
    let cam = |f: f64, cx: f64, cy: f64, k1: f64| Camera {
        k: DMat3::from_cols(
            DVec3::new(f, 0.0, 0.0),
            DVec3::new(0.0, f, 0.0),
            DVec3::new(cx, cy, 1.0),
        ),
        dist: Distortion {
            k1,
            k2: 0.02,
            ..Default::default()
        },
    };
    StereoCalib {
        left: cam(150.0, 80.0, 40.0, -0.2),
        right: cam(152.0, 78.0, 41.0, -0.18),
        extrinsics: Some((
            DMat3::from_euler(EulerRot::XYZ, 0.01, -0.01, 0.003),
            DVec3::new(-0.3, 0.005, 0.0),
        )),
        image_size: Some((160, 80)),
        rectified_size: None,
        rectification: None,
        source: "".into(),
        size_field: "".into(),
    }
}

#[test]
fn rectify_writes_the_pair_and_the_rig_for_both_formats() {
    let d = tmp("rectify");
    let (l, r) = pair(&d, 160, 80, 5);
    let c = calib();
    let expected = Rectifier::new(&c, (160, 80)).unwrap();
    let (el, er) = expected
        .rectify_rgb(
            &image::open(&l).unwrap().to_rgb8(),
            &image::open(&r).unwrap().to_rgb8(),
        )
        .unwrap();
    let files = [
        ("stereo.yml", write_opencv(&c)),
        ("calib_cam_to_cam.txt", write_kitti(&c).unwrap()),
    ];
    for (name, text) in files {
        let file = d.join(name);
        std::fs::write(&file, text).unwrap();
        let out = d.join(format!("out-{name}"));
        let err = ok(&rectify(&[&file], &l, &r, &out, &[]));
        assert!(err.contains("160x80 -> 160x80"), "{err}");
        assert_eq!(
            image::open(out.join("left.png")).unwrap().to_rgb8(),
            el,
            "{name}"
        );
        assert_eq!(
            image::open(out.join("right.png")).unwrap().to_rgb8(),
            er,
            "{name}"
        );
        let rig: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(out.join("rig.json")).unwrap()).unwrap();
        assert_eq!(rig["width"], 160);
        assert!((rig["baseline_m"].as_f64().unwrap() - expected.rig().baseline_m).abs() < 1e-12);
        assert_eq!(rig["focal_px"].as_f64().unwrap(), 150.0);
    }
}

#[test]
fn rectify_bad_calibration_gets_one_line_naming_file_and_field() {
    let d = tmp("rectify-bad");
    let (l, r) = pair(&d, 160, 80, 5);
    let small = picture(&d, "small.png", 100, 50, 7);
    let out = d.join("out");
    let run = |calib: &Path, left: &Path, right: &Path| rectify(&[calib], left, right, &out, &[]);
    let yml = d.join("stereo.yml");
    std::fs::write(&yml, write_opencv(&calib())).unwrap();
    let kitti = d.join("calib_cam_to_cam.txt");
    std::fs::write(&kitti, write_kitti(&calib()).unwrap()).unwrap();

    // Size mismatch, both formats: the file and the field that holds the size.
    fails_with(
        &run(&yml, &small, &small),
        "stereo.yml: image_width, image_height: calibrated for 160x80 images, but",
    );
    fails_with(
        &run(&kitti, &small, &small),
        "calib_cam_to_cam.txt: S_00: calibrated for 160x80",
    );
    fails_with(&run(&yml, &l, &small), "small.png is 100x50");

    // A field missing, malformed, of the wrong shape.
    let edit = |name: &str, from: &str, to: &str| {
        let p = d.join(name);
        let src = if name.ends_with(".yml") { &yml } else { &kitti };
        let text = std::fs::read_to_string(src).unwrap();
        assert!(text.contains(from), "{from}");
        std::fs::write(&p, text.replacen(from, to, 1)).unwrap();
        p
    };
    let f = edit("no-k2.yml", "K2:", "X2:");
    fails_with(&run(&f, &l, &r), "no-k2.yml: K2: missing");
    let f = edit("bad-number.yml", "data: [ 1.5e2", "data: [ 1.5q2");
    fails_with(
        &run(&f, &l, &r),
        "bad-number.yml: K1.data: \"1.5q2\" is not a number",
    );
    let f = edit("short.txt", "D_01: ", "D_01: 1 ");
    fails_with(
        &run(&f, &l, &r),
        "short.txt: D_01: expected 5 numbers, found 6",
    );
    let f = edit("no-t.txt", "T_01:", "Q_01:");
    fails_with(&run(&f, &l, &r), "no-t.txt: T_01: missing");
    let junk = d.join("junk.txt");
    std::fs::write(&junk, "hello\n").unwrap();
    fails_with(&run(&junk, &l, &r), "junk.txt: not a KITTI");
    // OpenCV's sample splits the calibration into intrinsics and extrinsics: two --calib.
    let text = std::fs::read_to_string(&yml).unwrap();
    let at = text.find("R: !!opencv-matrix").unwrap();
    let (intr, extr) = (d.join("intrinsics.yml"), d.join("extrinsics.yml"));
    std::fs::write(&intr, &text[..at]).unwrap();
    std::fs::write(&extr, format!("%YAML:1.0\n---\n{}", &text[at..])).unwrap();
    let two = d.join("two");
    ok(&rectify(&[&intr, &extr], &l, &r, &two, &[]));
    assert!(two.join("rig.json").exists());
    fails_with(
        &rectify(&[&intr, &kitti], &l, &r, &two, &[]),
        "calib_cam_to_cam.txt: not an OpenCV YAML file",
    );
    fails_with(&run(&d.join("none.yml"), &l, &r), "none.yml");
    let out = rectify(&[&kitti], &l, &r, &d, &["--cameras", "2,2"]);
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("2,2"));
    assert!(!d.join("out").exists());
}
