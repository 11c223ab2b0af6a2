//! The committed default weights (`model/weights/STEM.*`, `net::embedded::FILE_STEM`) are the
//! current version of their preset, load, and give finite, non-negative disparities whose error on
//! a synthetic scene beats a constant guess by a wide margin.

use std::path::Path;

use gousm_model::metrics::evaluate;
use gousm_model::net;
use gousm_model::synth::{SynthConfig, render_pair};
use gousm_tests::abs_diff_sum;
use gousm_train::predict;

#[test]
fn default_weights_load_and_predict() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("../model/weights");
    let stem = net::embedded::FILE_STEM;
    let w = root.join(format!("{stem}.safetensors"));
    let cfg = net::load_config(&root.join(format!("{stem}.json"))).unwrap();
    // Retrain (model/weights/README.md) when the preset changes: the runtime's default weights
    // must be the preset the rest of the code and the benchmarks mean by that name.
    assert_eq!(
        Some(&cfg),
        net::GousmConfig::preset(&cfg.name).as_ref(),
        "default weights vs the {} preset",
        cfg.name
    );
    let dev = gousm_train::Device::Cpu;
    let (model, _) = net::load_weights(&w, &cfg, &dev).unwrap();
    // four held-out scenes of the default rig (640x192), pixel-weighted over the four
    let sc = SynthConfig::default();
    let (mut net_err, mut const_err) = (0.0, 0.0);
    for seed in 424_242..424_246 {
        let s = render_pair(&sc, seed);
        let d = predict(&model, 3, &s.left, &s.right, &dev).unwrap();
        assert!(d.data.iter().all(|v| v.is_finite() && *v >= 0.0));
        let r = evaluate(&d, &s.disparity, &s.occlusion, None).unwrap();
        // constant prediction at the GT mean as the reference
        let valid: Vec<f32> = s
            .disparity
            .data
            .iter()
            .copied()
            .filter(|v| *v > 0.0)
            .collect();
        let mean = valid.iter().sum::<f32>() / valid.len() as f32;
        let c = gousm_model::plane::Plane::filled(d.width, d.height, mean);
        let rc = evaluate(&c, &s.disparity, &s.occlusion, None).unwrap();
        net_err += r.all.epe * r.all.n as f64;
        const_err += rc.all.epe * rc.all.n as f64;
    }
    eprintln!("trained EPE sum {net_err} vs constant {const_err}");
    assert!(
        net_err < 0.5 * const_err,
        "trained EPE sum {net_err} vs constant {const_err}"
    );
}

#[test]
fn shipped_int8_default_matches_the_f32_default() {
    // The int8 default ships with its calibration (no synthetic rendering at start-up) and is
    // within a small fraction of the f32 network's error on a scene neither was calibrated on.
    use gousm_model::quant::{Precision, calib::load_net};
    let src = net::WeightsSource::Embedded;
    let cfg = src.saved_config().unwrap().unwrap();
    let (q, what) = load_net(Precision::Int8, &src, &cfg, (320, 96)).unwrap();
    assert!(what.contains("shipped"), "{what}");
    let (f, _) = load_net(Precision::F32, &src, &cfg, (320, 96)).unwrap();
    let sc = SynthConfig::sized(320, 96);
    let dev = gousm_train::Device::Cpu;
    // Eight scenes: the figure moves by up to ten times from scene to scene (int8 vs f32
    // 0.08-0.92 px a scene with `wide-convex6` calibrated on 16 pairs, whose convex
    // upsampling's choice of neighbour at a depth edge flips where int8 moves two logits;
    // 0.10-0.47 px with `wide-win7`), so that three scenes measured the calibration's luck on
    // one of them.
    const SCENES: u64 = 8;
    let (mut diff, mut epe_i, mut epe_f, mut n) = (0f64, 0f64, 0f64, 0f64);
    for seed in 515_151..515_151 + SCENES {
        let s = render_pair(&sc, seed);
        let di = predict(q.as_ref(), 3, &s.left, &s.right, &dev).unwrap();
        let df = predict(f.as_ref(), 3, &s.left, &s.right, &dev).unwrap();
        let ri = evaluate(&di, &s.disparity, &s.occlusion, None).unwrap();
        let rf = evaluate(&df, &s.disparity, &s.occlusion, None).unwrap();
        // int8 against f32, pixel by pixel
        diff += abs_diff_sum(&di.data, &df.data);
        n += di.data.len() as f64;
        epe_i += ri.all.epe / SCENES as f64;
        epe_f += rf.all.epe / SCENES as f64;
    }
    let diff = diff / n;
    eprintln!("EPE int8 {epe_i} f32 {epe_f}, mean |int8 - f32| {diff}");
    assert!(
        diff < 0.1 * epe_f.max(1.0),
        "int8 departs from f32 by {diff} px (f32 EPE {epe_f})"
    );
    assert!((epe_i - epe_f).abs() < 0.1 * epe_f.max(1.0));
}
