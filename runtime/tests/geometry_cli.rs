//! `gousm occlusion | goapp | eval`: results equal the library's, bad input gets one line and exit 1.

use std::process::Output;

use gousm_model::occlusion::{OcclusionParams, occlusion_mask};
use gousm_model::{DisparityMap, Mask, io};

mod common;
use common::{gousm, ok, s, tmp};

/// Background at 8 px with a 4 px wide box at 20 px: an occluded band and a left-exclusive band.
fn scene() -> DisparityMap {
    let mut d = DisparityMap::filled(64, 6, 8.0);
    for y in 0..6 {
        for x in 40..44 {
            d.set(x, y, 20.0);
        }
    }
    d
}

fn assert_user_error(out: &Output, needles: &[&str]) {
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "stderr: {err}");
    assert!(!err.contains("panicked"), "{err}");
    assert_eq!(err.trim().lines().count(), 1, "one line expected: {err}");
    for n in needles {
        assert!(err.contains(n), "{n:?} not in {err}");
    }
}

#[test]
fn occlusion_cli_equals_library() {
    let d = tmp("occ");
    let disp = scene();
    io::write_disparity_png(d.join("d.png"), &disp).unwrap();
    let (dp, mp) = (d.join("d.png"), d.join("m.png"));
    ok(&gousm(&["occlusion", "--disp", s(&dp), "--out", s(&mp)]));
    let mut expected = Mask::new(64, 6);
    occlusion_mask(&disp, &OcclusionParams::default(), &mut expected);
    assert_eq!(io::read_mask_png(d.join("m.png")).unwrap(), expected);
    assert_eq!(expected.get(30, 0), 1);
    assert_eq!(expected.get(39, 0), 0);
}

#[test]
fn goapp_cli_fills_the_band_with_background() {
    let d = tmp("goapp");
    let mut disp = scene();
    // Corrupt the occluded band (28..32) as a network would: values between fore- and background.
    for y in 0..6 {
        for x in 28..32 {
            disp.set(x, y, 14.0);
        }
    }
    io::write_disparity_png(d.join("d.png"), &disp).unwrap();
    let mut m = Mask::new(64, 6);
    occlusion_mask(&scene(), &OcclusionParams::default(), &mut m);
    io::write_mask_png(d.join("m.png"), &m).unwrap();
    let (dp, mp, op) = (d.join("d.png"), d.join("m.png"), d.join("o.png"));
    ok(&gousm(&[
        "goapp",
        "--disp",
        s(&dp),
        "--occ",
        s(&mp),
        "--out",
        s(&op),
    ]));
    let o = io::read_disparity(d.join("o.png")).unwrap();
    assert_eq!(o.get(30, 3), 8.0);
    assert_eq!(o.get(41, 3), 20.0);
    assert_eq!(
        o.get(2, 3),
        8.0,
        "left-exclusive band filled from the right"
    );
}

#[test]
fn eval_json_has_every_key_and_hand_values() {
    let d = tmp("eval");
    let gt = scene();
    let mut pred = gt.clone();
    pred.set(10, 0, 12.0); // error 4 > 3 px and > 5 % of 8: one D1 outlier among 384 pixels
    io::write_disparity_png(d.join("gt.png"), &gt).unwrap();
    io::write_disparity_png(d.join("p.png"), &pred).unwrap();
    let (pp, gp) = (d.join("p.png"), d.join("gt.png"));
    let eval = ["eval", "--pred", s(&pp), "--gt", s(&gp)];
    let out = gousm(
        &[
            &eval[..],
            &["--focal", "700", "--baseline", "0.5", "--json"],
        ]
        .concat(),
    );
    ok(&out);
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    for region in ["all", "noc", "occ"] {
        for key in [
            "d1", "epe", "bad2", "bad3", "abs_rel", "sq_rel", "rmse", "rmse_log", "a1", "a2", "a3",
            "n",
        ] {
            assert!(v[region].get(key).is_some(), "{region}.{key} missing");
        }
    }
    assert_eq!(v["all"]["n"], 384);
    assert!((v["all"]["d1"].as_f64().unwrap() - 1.0 / 384.0).abs() < 1e-12);
    assert!((v["all"]["epe"].as_f64().unwrap() - 4.0 / 384.0).abs() < 1e-9);
    let table = gousm(&eval);
    assert!(String::from_utf8_lossy(&table.stdout).contains("| noc |"));
}

#[test]
fn bad_input_gets_one_line_naming_the_file() {
    let d = tmp("bad");
    io::write_disparity_png(d.join("gt.png"), &scene()).unwrap();
    io::write_disparity_png(d.join("small.png"), &DisparityMap::filled(10, 6, 1.0)).unwrap();
    io::write_rgb(d.join("rgb.png"), &image::RgbImage::new(64, 6)).unwrap();
    std::fs::write(d.join("junk.png"), b"not an image").unwrap();
    io::write_mask_png(d.join("small_mask.png"), &Mask::new(10, 6)).unwrap();
    let out = s(&d.join("o.png")).to_string();
    let gt = s(&d.join("gt.png")).to_string();

    assert_user_error(
        &gousm(&["occlusion", "--disp", "/nonexistent/x.png", "--out", &out]),
        &["x.png"],
    );
    assert_user_error(
        &gousm(&["occlusion", "--disp", s(&d.join("rgb.png")), "--out", &out]),
        &["rgb.png", "16-bit"],
    );
    assert_user_error(
        &gousm(&["goapp", "--disp", s(&d.join("junk.png")), "--out", &out]),
        &["junk.png"],
    );
    assert_user_error(
        &gousm(&["eval", "--pred", s(&d.join("small.png")), "--gt", &gt]),
        &["small.png", "10x6", "64x6"],
    );
    assert_user_error(
        &gousm(&[
            "eval",
            "--pred",
            &gt,
            "--gt",
            &gt,
            "--occ",
            s(&d.join("small.png")),
        ]),
        &["small.png"],
    );
    // A mask of another size than the map it belongs to: the same one line in both commands.
    let small_mask = s(&d.join("small_mask.png")).to_string();
    assert_user_error(
        &gousm(&["eval", "--pred", &gt, "--gt", &gt, "--occ", &small_mask]),
        &[
            "small_mask.png",
            "occlusion mask is 10x6",
            "the ground truth is 64x6",
        ],
    );
    assert_user_error(
        &gousm(&["goapp", "--disp", &gt, "--occ", &small_mask, "--out", &out]),
        &["small_mask.png", "occlusion mask is 10x6", "gt.png is 64x6"],
    );
    assert_user_error(
        &gousm(&["goapp", "--disp", &gt, "--out", "/nonexistent/dir/o.png"]),
        &["o.png"],
    );
}
