//! `gousm infer --confidence C.png` and `--min-confidence X` for `--cloud`, with the default
//! weights on a synthetic scene: the picture is the library's confidence map, the cloud keeps
//! exactly the confident points, and bad values get one line.

use std::path::Path;

use gousm_model::confidence::{ConfidenceParams, confidence_to_gray, predict_with_confidence};
use gousm_model::net::WeightsSource;
use gousm_model::quant::{Precision, calib::load_net};
use gousm_model::synth::{SynthConfig, render_pair};
use gousm_runtime::post::{GousmRefine, Refine};

mod common;
use common::{gousm, infer_args, s, tmp};

fn vertices(path: &Path) -> usize {
    let bytes = std::fs::read(path).unwrap();
    let head = String::from_utf8_lossy(&bytes[..bytes.len().min(400)]).to_string();
    head.lines()
        .find_map(|l| l.strip_prefix("element vertex "))
        .unwrap()
        .parse()
        .unwrap()
}

#[test]
fn infer_writes_confidence_and_filters_the_cloud() {
    let d = tmp("infer");
    let sc = SynthConfig::sized(320, 96);
    let pair = render_pair(&sc, 1_000_500);
    let (l, r, o) = (d.join("l.png"), d.join("r.png"), d.join("o.png"));
    let (c, p_all, p_conf) = (d.join("c.png"), d.join("all.ply"), d.join("conf.ply"));
    pair.left.save(&l).unwrap();
    pair.right.save(&r).unwrap();
    let base = infer_args(&l, &r, &o);
    let run = |extra: &[&str]| {
        let out = gousm(&[&base[..], extra].concat());
        let err = String::from_utf8_lossy(&out.stderr).to_string();
        assert!(out.status.success(), "{err}");
    };
    run(&["--confidence", s(&c), "--cloud", s(&p_all)]);
    run(&["--cloud", s(&p_conf), "--min-confidence", "0.5"]);

    // The picture is the library's map of the same network (int8, infer's default), 255 = most
    // confident.
    let pic = image::open(&c).unwrap().to_luma8();
    assert_eq!(pic.dimensions(), (320, 96));
    let src = WeightsSource::Embedded;
    let cfg = src.saved_config().unwrap().unwrap();
    let (net, _) = load_net(Precision::Int8, &src, &cfg, (320, 96)).unwrap();
    let params = ConfidenceParams::default();
    let (disp, conf) =
        predict_with_confidence(net.as_ref(), 3, &params, &pair.left, &pair.right).unwrap();
    let want = confidence_to_gray(&conf);
    // The cloud is made of the disparity infer writes: GOAPP's refill of its occlusions.
    let mut disp = disp;
    let mut mask = gousm_model::Mask::new(320, 96);
    GousmRefine::new(320, Default::default(), 10).refine(&mut disp, &mut mask);
    let differ = want
        .pixels()
        .zip(pic.pixels())
        .filter(|(a, b)| a.0[0].abs_diff(b.0[0]) > 1)
        .count();
    assert_eq!(differ, 0, "confidence picture vs the library's map");
    // a real signal: not constant
    let (lo, hi) = pic
        .pixels()
        .fold((255u8, 0u8), |(lo, hi), p| (lo.min(p.0[0]), hi.max(p.0[0])));
    assert!(hi > lo + 100, "confidence spans {lo}..{hi}");

    // --min-confidence keeps the points of the pixels at or above it (within the depth limit).
    let rig = gousm_model::io::ply::StereoRig::synthetic(320, 96);
    let keep = |min: f32| {
        (0..96)
            .flat_map(|v| (0..320).map(move |u| (u, v)))
            .filter(|&(u, v)| {
                rig.point(u as f32, v as f32, disp.get(u, v))
                    .is_some_and(|xyz| xyz[2] <= 100.0)
                    && conf.get(u, v) >= min
            })
            .count()
    };
    let (n_all, n_conf) = (vertices(&p_all), vertices(&p_conf));
    assert!(n_conf < n_all, "{n_conf} of {n_all} points kept");
    assert!(n_all.abs_diff(keep(0.0)) <= 2, "{n_all} vs {}", keep(0.0));
    assert!(n_conf.abs_diff(keep(0.5)) <= 2, "{n_conf} vs {}", keep(0.5));

    // Bad values: one line, no panic; --min-confidence needs --cloud.
    for (extra, needle) in [
        (
            vec!["--cloud", s(&p_conf), "--min-confidence", "1.5"],
            "--min-confidence 1.5",
        ),
        (vec!["--min-confidence", "0.5"], "--cloud"),
    ] {
        let out = gousm(&[&base[..], &extra[..]].concat());
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success(), "{err}");
        assert!(err.contains(needle), "{err}");
        assert!(!err.contains("panicked"), "{err}");
    }
}
