//! The per-pixel confidence of the default weights means something on held-out synthetic scenes:
//! removing the least confident 10 % of the pixels lowers D1 more than removing a random 10 %,
//! and the sparsification curve lies below the random one (AUSE), for the network's own measure
//! alone as for the published default; the int8 network's confidence is close to the f32 one's.

use gousm_model::confidence::{
    ConfidenceKind, ConfidenceParams, Sparsification, predict_with_confidence,
};
use gousm_model::net::WeightsSource;
use gousm_model::quant::{Precision, StereoNet, calib::load_net};
use gousm_model::synth::{StereoSample, SynthConfig, render_pair};
use gousm_tests::abs_diff_sum;

fn scenes() -> Vec<StereoSample> {
    let sc = SynthConfig::sized(320, 96);
    (0..3).map(|i| render_pair(&sc, 1_000_200 + i)).collect()
}

fn net(p: Precision) -> Box<dyn StereoNet> {
    let src = WeightsSource::Embedded;
    let cfg = src.saved_config().unwrap().unwrap();
    load_net(p, &src, &cfg, (320, 96)).unwrap().0
}

#[test]
fn least_confident_tenth_holds_more_outliers_than_a_random_tenth() {
    let f = net(Precision::F32);
    let data = scenes();
    for params in [
        ConfidenceParams::default(),
        ConfidenceParams::network_only(ConfidenceKind::Entropy),
        ConfidenceParams::network_only(ConfidenceKind::Peak),
        ConfidenceParams::network_only(ConfidenceKind::Mass),
    ] {
        let mut s = Sparsification::default();
        for p in &data {
            let (d, c) =
                predict_with_confidence(f.as_ref(), 3, &params, &p.left, &p.right).unwrap();
            s.add(&d, &p.disparity, &c).unwrap();
        }
        let r = s.report(20, 3);
        eprintln!(
            "{params:?}: D1 {:.4}, -10 % least confident {:.4}, -10 % random {:.4}, AUSE D1 {:.4} (random {:.4})",
            r.d1_all, r.d1_drop10_confidence, r.d1_drop10_random, r.d1.ause, r.d1.ause_random
        );
        assert!(r.d1_all > 0.0, "no outliers to find");
        let by_conf = r.d1_all - r.d1_drop10_confidence;
        let by_chance = r.d1_all - r.d1_drop10_random;
        assert!(
            by_conf > by_chance,
            "{params:?}: removing the least confident 10 % lowers D1 by {by_conf}, a random 10 % by {by_chance}"
        );
        assert!(r.d1.ause < r.d1.ause_random, "{params:?} D1 AUSE");
        assert!(r.epe.ause < r.epe.ause_random, "{params:?} EPE AUSE");
    }
}

#[test]
fn int8_confidence_is_close_to_f32() {
    let (f, q) = (net(Precision::F32), net(Precision::Int8));
    let params = ConfidenceParams::default();
    let mut sum = 0.0f64;
    let mut n = 0usize;
    for p in &scenes()[..2] {
        let (_, cf) = predict_with_confidence(f.as_ref(), 3, &params, &p.left, &p.right).unwrap();
        let (_, cq) = predict_with_confidence(q.as_ref(), 3, &params, &p.left, &p.right).unwrap();
        assert!(cq.data.iter().all(|v| (0.0..=1.0).contains(v)));
        sum += abs_diff_sum(&cf.data, &cq.data);
        n += cf.data.len();
        // the network's own measure (no occlusion or refinement terms) at 1/8, too
        let l = gousm_model::net::rgb_to_tensor(&p.left, &gousm_train::Device::Cpu).unwrap();
        let r = gousm_model::net::rgb_to_tensor(&p.right, &gousm_train::Device::Cpu).unwrap();
        let (_, a) = f.infer_with_confidence(&l, &r, 0, params.kind).unwrap();
        let (_, b) = q.infer_with_confidence(&l, &r, 0, params.kind).unwrap();
        assert_eq!(a.dims(), b.dims());
        assert_eq!(a.dims(), &[1, 1, 12, 40]);
        let mean_abs_diff = || (&a - &b)?.abs()?.mean_all()?.to_scalar::<f32>();
        let diff = mean_abs_diff().unwrap();
        assert!(diff < 0.05, "mean |int8 - f32| at 1/8 = {diff}");
    }
    let mean = sum / n as f64;
    eprintln!("mean |int8 - f32| confidence: {mean}");
    assert!(mean < 0.05, "mean |int8 - f32| confidence = {mean}");
}
