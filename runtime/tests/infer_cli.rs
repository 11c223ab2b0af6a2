//! `gousm infer`: the error paths (one line, non-zero exit, no panic), successful runs and the
//! post-processing.

use std::path::Path;
use std::process::{Command, Output};

mod common;
use common::{fails_with, gousm, infer_args, pair, picture, tiny_weights, tmp};

fn infer(args: &[&str]) -> Output {
    gousm(&[&["infer"], args].concat())
}

/// `gousm infer --left l --right r --out o EXTRA...`, which must succeed; returns its stderr.
fn infer_ok(l: &Path, r: &Path, o: &Path, extra: &[&str]) -> String {
    let out = gousm(&[&infer_args(l, r, o)[..], extra].concat());
    let err = String::from_utf8_lossy(&out.stderr).to_string();
    assert!(out.status.success(), "{extra:?}: {err}");
    err
}

#[test]
fn a_missing_gousm_weights_file_is_named() {
    // $GOUSM_WEIGHTS names a file that is not there: the error names it and the way out.
    let d = tmp("noweights");
    let (l, r) = pair(&d, 32, 16, 1);
    let o = d.join("o.png");
    let missing = d.join("no-such-weights.safetensors");
    let out = Command::new(env!("CARGO_BIN_EXE_gousm"))
        .args(infer_args(&l, &r, &o))
        .env("GOUSM_WEIGHTS", &missing)
        .output()
        .unwrap();
    fails_with(&out, "$GOUSM_WEIGHTS");
    fails_with(&out, "no-such-weights.safetensors");
    fails_with(&out, "embedded default weights");
    assert!(!o.exists());
}

#[test]
fn bad_inputs_get_one_clear_line() {
    let d = tmp("bad");
    let (l, r) = pair(&d, 32, 16, 1);
    let small = picture(&d, "small.png", 24, 16, 3);
    let junk = d.join("junk.png");
    std::fs::write(&junk, b"not a png").unwrap();
    let o = d.join("o.png");
    let s = |p: &Path| p.to_str().unwrap().to_string();
    let base = |left: &Path, right: &Path| {
        vec![
            "--left".to_string(),
            s(left),
            "--right".into(),
            s(right),
            "--out".into(),
            s(&o),
            "--random-weights".into(),
        ]
    };
    let run = |a: Vec<String>| infer(&a.iter().map(|x| x.as_str()).collect::<Vec<_>>());
    fails_with(&run(base(&l, &small)), "small.png is 24x16");
    fails_with(&run(base(&d.join("missing.png"), &r)), "missing.png");
    fails_with(&run(base(&junk, &r)), "junk.png");
    let mut a = base(&l, &r);
    a.extend(["--max-disp".into(), "3".into()]);
    fails_with(&run(a), "--max-disp 3");
    // Weights of another configuration.
    let w = d.join("tiny.safetensors");
    tiny_weights(&w, 1);
    let mut a = base(&l, &r);
    a.pop();
    a.extend(["--weights".into(), s(&w), "--preset".into(), "edge".into()]);
    fails_with(&run(a), "do not fit the 'edge' configuration");
    let mut a = base(&l, &r);
    a.pop();
    a.extend(["--weights".into(), s(&d.join("none.safetensors"))]);
    fails_with(&run(a), "none.safetensors");
}

#[test]
fn writes_full_resolution_kitti_png() {
    let d = tmp("ok");
    let (l, r) = pair(&d, 45, 21, 1);
    let (o, c) = (d.join("o.png"), d.join("c.png"));
    infer_ok(
        &l,
        &r,
        &o,
        &[
            "--color",
            c.to_str().unwrap(),
            "--random-weights",
            "--max-disp",
            "64",
        ],
    );
    let disp = gousm_model::io::read_disparity(&o).unwrap();
    assert_eq!((disp.width, disp.height), (45, 21));
    assert!(disp.data.iter().all(|v| v.is_finite() && *v >= 0.0));
    let col = image::open(&c).unwrap();
    assert_eq!((col.width(), col.height()), (45, 21));

    // Weights with their config beside them: the config is taken from W.json.
    let w = d.join("tiny.safetensors");
    tiny_weights(&w, 2);
    let err = infer_ok(
        &l,
        &r,
        &o,
        &["--weights", w.to_str().unwrap(), "--stage", "1"],
    );
    assert!(err.contains("preset tiny"), "{err}");
    let disp = gousm_model::io::read_disparity(&o).unwrap();
    assert_eq!((disp.width, disp.height), (45, 21));
}

#[test]
fn int8_precision_agrees_with_f32_and_bad_precision_is_refused() {
    // A synthetic scene (real disparities) and the default trained weights: their f32 output
    // varies across the image, so that closeness to it means something. 320x96, not smaller:
    // the default normalises each frame by its own statistics, and at 160x64 (160 positions per
    // view at 1/8 resolution) they stray from the calibration's (int8 vs f32 0.84 px there,
    // 0.21-0.25 px from 320x96 to 1248x384; with running statistics 0.26-0.70 px).
    let d = tmp("int8");
    let (l, r) = (d.join("l.png"), d.join("r.png"));
    let scfg = gousm_model::synth::SynthConfig {
        width: 320,
        height: 96,
        ..gousm_model::synth::SynthConfig::default()
    };
    let s = gousm_model::synth::render_pair(&scfg, 11);
    s.left.save(&l).unwrap();
    s.right.save(&r).unwrap();
    let (of, oq) = (d.join("f32.png"), d.join("int8.png"));
    for (p, o) in [("f32", &of), ("int8", &oq)] {
        infer_ok(&l, &r, o, &["--precision", p]);
    }
    let (a, b) = (
        gousm_model::io::read_disparity(&of).unwrap(),
        gousm_model::io::read_disparity(&oq).unwrap(),
    );
    assert_eq!((b.width, b.height), (320, 96));
    let epe: f32 = a
        .data
        .iter()
        .zip(&b.data)
        .map(|(x, y)| (x - y).abs())
        .sum::<f32>()
        / a.data.len() as f32;
    // Against the f32 output's own spread (mean |f32 - mean f32|): a constant output (even the
    // right mean) or one shifted by the spread fails; the f32 output must not be flat itself.
    let mean = a.data.iter().sum::<f32>() / a.data.len() as f32;
    let spread = a.data.iter().map(|x| (x - mean).abs()).sum::<f32>() / a.data.len() as f32;
    eprintln!("int8 vs f32 {epe} px, f32 spread {spread} px");
    assert!(
        spread > 1.0,
        "f32 output is flat (spread {spread} px): the test proves nothing"
    );
    assert!(
        epe < 0.1 * spread,
        "int8 vs f32 mean difference {epe} px, f32 spread {spread} px"
    );
    let x = d.join("x.png");
    let out = gousm(&[&infer_args(&l, &r, &x)[..], &["--precision", "fp4"]].concat());
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("fp4"));
}

#[test]
fn default_trained_weights_load_without_flags() {
    let d = tmp("default");
    let (l, r) = pair(&d, 64, 32, 7);
    let o = d.join("o.png");
    infer_ok(&l, &r, &o, &[]);
    let disp = gousm_model::io::read_disparity(&o).unwrap();
    assert_eq!((disp.width, disp.height), (64, 32));
}

#[test]
fn the_disparity_is_post_processed_as_the_runtime_publishes_it() {
    // Default: the network's disparity with its own occlusions refilled by the runtime's post
    // stage (occlusion mask + GOAPP, N = 10); `--neighbours 0`: the network's disparity as it
    // is. Both equal, bit for bit after the PNG's rounding, the library's prediction of the
    // same weights (embedded, int8) without and with that stage.
    use gousm_model::confidence::{ConfidenceParams, predict_with_confidence};
    use gousm_model::net::WeightsSource;
    use gousm_model::quant::{Precision, calib::load_net};
    use gousm_runtime::post::{GousmRefine, Refine};
    let d = tmp("goapp");
    let (w, h) = (96usize, 48usize);
    let (l, r) = pair(&d, w as u32, h as u32, 11);
    let (raw, post) = (d.join("raw.png"), d.join("post.png"));
    let quiet = infer_ok(&l, &r, &raw, &["--neighbours", "0"]);
    assert!(quiet.contains("no GOAPP"), "{quiet}");
    let said = infer_ok(&l, &r, &post, &[]);
    assert!(said.contains("GOAPP (N = 10)"), "{said}");

    let src = WeightsSource::Embedded;
    let cfg = src.saved_config().unwrap().unwrap();
    let (net, _) = load_net(Precision::Int8, &src, &cfg, (w, h)).unwrap();
    let rgb = |p: &Path| image::open(p).unwrap().to_rgb8();
    let params = ConfidenceParams::default();
    let (mut disp, _) =
        predict_with_confidence(net.as_ref(), 3, &params, &rgb(&l), &rgb(&r)).unwrap();
    // What the PNG keeps of a disparity map.
    let png = |m: &gousm_model::DisparityMap, name: &str| {
        let p = d.join(name);
        gousm_model::io::write_disparity_png(&p, m).unwrap();
        gousm_model::io::read_disparity(&p).unwrap().data
    };
    let read = |p: &Path| gousm_model::io::read_disparity(p).unwrap().data;
    assert_eq!(read(&raw), png(&disp, "want-raw.png"), "--neighbours 0");
    let mut mask = gousm_model::Mask::new(w, h);
    GousmRefine::new(w, Default::default(), 10).refine(&mut disp, &mut mask);
    let filled = mask.data.iter().filter(|&&m| m != 0).count();
    assert!(filled > 0, "no occlusion to refill: the test shows nothing");
    assert!(
        said.contains(&format!("{filled} pixels refilled")),
        "{said}"
    );
    assert_eq!(read(&post), png(&disp, "want-post.png"), "default");
    assert_ne!(read(&post), read(&raw), "GOAPP changed nothing");
}
