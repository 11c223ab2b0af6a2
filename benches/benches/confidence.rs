//! Does the per-pixel confidence mean something, and what does it cost? Prints:
//! 1. the sparsification table (AUSE of D1 and EPE against the oracle and against a random
//!    order, D1 after removing the least confident 10 % vs a random 10 %) of the default weights
//!    (`$GOUSM_WEIGHTS`, else embedded) on held-out synthetic scenes (640x192, seeds from
//!    1,000,100, never used by training), for every confidence kind, with and without the
//!    occlusion mask, f32 and int8;
//! 2. the forward pass with and without the confidence at 1248x384 (median of 7 after a warm-up).
//!
//! `cargo bench -p gousm-benches --bench confidence` (`-- quick`: 8 scenes and no timing;
//! `-- timing`: the timing only; `GOUSM_CONFIDENCE_SCENES=N` for another count).

use std::time::Instant;

use candle_core::Device;
use gousm_model::confidence::{
    ConfidenceKind, ConfidenceParams, Sparsification, SparsificationReport, confidence_map,
    confidence_map_with_mask, soft_argmax_confidence,
};
use gousm_model::net::rgb_to_tensor;
use gousm_model::net::tensor_to_disparity;
use gousm_model::ops::stage_to_full;
use gousm_model::quant::{Precision, StereoNet, calib::load_net};
use gousm_model::synth::{SynthConfig, render_pair};

/// Scenes of the table; the default [`ConfidenceParams`] were chosen on seeds 1,000,000..1,000,008.
const FIRST_SEED: u64 = 1_000_100;

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    v[v.len() / 2]
}

fn main() {
    println!("{}", gousm_benches::where_run());
    let quick = std::env::args().any(|a| a == "quick");
    let timing_only = std::env::args().any(|a| a == "timing");
    let scenes: usize = std::env::var("GOUSM_CONFIDENCE_SCENES")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(if quick { 8 } else { 24 });
    let source = gousm_runtime::model::default_weights();
    let cfg = source
        .saved_config()
        .expect("reading the weights' config")
        .unwrap_or_else(gousm_model::net::GousmConfig::edge);
    let sc = SynthConfig::default();
    let scenes = if timing_only { 0 } else { scenes };
    let samples: Vec<_> = (0..scenes as u64)
        .map(|i| render_pair(&sc, FIRST_SEED + i))
        .collect();
    println!(
        "weights: {}, {} scenes {}x{} (seeds {}..{}), full-resolution stage, 20 sparsification steps",
        source.describe(),
        scenes,
        sc.width,
        sc.height,
        FIRST_SEED,
        FIRST_SEED + scenes as u64
    );
    println!("{}", SparsificationReport::MARKDOWN_HEADER);
    // (kind, occluded factor, refinement tau): the network's measures alone, then each term
    // added to the chosen one, then the default
    let variants = |k: ConfidenceKind| -> Vec<ConfidenceParams> {
        let plain = ConfidenceParams::network_only(k);
        vec![
            plain,
            ConfidenceParams {
                occluded_factor: 0.5,
                ..plain
            },
            ConfidenceParams {
                refine_tau_px: Some(16.0),
                ..plain
            },
            ConfidenceParams {
                occluded_factor: 0.5,
                refine_tau_px: Some(16.0),
                ..plain
            },
        ]
    };
    let default = ConfidenceParams::default();
    let table = if timing_only {
        &[][..]
    } else {
        &[Precision::F32, Precision::Int8][..]
    };
    for &precision in table {
        let (net, _) = load_net(precision, &source, &cfg, (sc.width, sc.height)).expect("loading");
        for kind in [
            ConfidenceKind::Peak,
            ConfidenceKind::Entropy,
            ConfidenceKind::Mass,
        ] {
            // one forward per scene and kind; every variant is derived from it
            let vs = variants(kind);
            let mut acc = vec![Sparsification::default(); vs.len()];
            for p in &samples {
                let l = rgb_to_tensor(&p.left, &Device::Cpu).unwrap();
                let r = rgb_to_tensor(&p.right, &Device::Cpu).unwrap();
                let (w, h) = (sc.width, sc.height);
                let (stages, conf) = net.infer_with_confidence(&l, &r, 3, kind).unwrap();
                let d = tensor_to_disparity(&stage_to_full(&stages[3], h, w).unwrap()).unwrap();
                for (v, a) in vs.iter().zip(acc.iter_mut()) {
                    let c = confidence_map(&conf, &stages, &d, v).unwrap();
                    a.add(&d, &p.disparity, &c).unwrap();
                }
            }
            for (v, a) in vs.iter().zip(&acc) {
                let mut label = format!("{precision:?} {kind:?}");
                if v.occluded_factor != 1.0 {
                    label += &format!(", x {} if occluded", v.occluded_factor);
                }
                if let Some(t) = v.refine_tau_px {
                    label += &format!(", x exp(-|d - d0| / {t} px)");
                }
                if *v == default {
                    label += " (default)";
                }
                println!("{}", a.report(20, 1).markdown_row(&label));
            }
        }
    }
    if quick {
        return;
    }
    let big = SynthConfig {
        width: 1248,
        height: 384,
        focal_px: 721.0,
        ..SynthConfig::default()
    };
    let p = render_pair(&big, FIRST_SEED);
    let dev = Device::Cpu;
    let (l, r) = (
        rgb_to_tensor(&p.left, &dev).unwrap(),
        rgb_to_tensor(&p.right, &dev).unwrap(),
    );
    // The parts on their own (the whole forward is too noisy on a shared machine to show them):
    // the fused soft-argmax over the 1/8 score volume without and with the confidence, and the
    // full-resolution map from the network's outputs.
    let levels = cfg.levels();
    let score = candle_core::Tensor::randn(0f32, 3.0, (1, levels, 48, 156), &dev).unwrap();
    let reps = |n: usize, f: &dyn Fn()| -> f64 {
        f();
        median(
            (0..n)
                .map(|_| {
                    let t = Instant::now();
                    f();
                    t.elapsed().as_secs_f64() * 1e3
                })
                .collect(),
        )
    };
    let sa = reps(201, &|| {
        soft_argmax_confidence(&score, 8.0, None, None).unwrap();
    });
    let sc_ = reps(201, &|| {
        soft_argmax_confidence(&score, 8.0, Some(default.kind), None).unwrap();
    });
    println!(
        "\nfused soft-argmax over (1, {levels}, 48, 156), median of 201 (ms): {sa:.3} without, {sc_:.3} with the {:?} confidence",
        default.kind
    );
    {
        let (net, _) = load_net(Precision::F32, &source, &cfg, (1248, 384)).expect("loading");
        let (st, conf) = net.infer_with_confidence(&l, &r, 3, default.kind).unwrap();
        let d = tensor_to_disparity(&st[3]).unwrap();
        let plain = ConfidenceParams::network_only(default.kind);
        let up = reps(51, &|| {
            confidence_map(&conf, &st, &d, &plain).unwrap();
        });
        let full = reps(51, &|| {
            confidence_map(&conf, &st, &d, &default).unwrap();
        });
        let mut mask = gousm_model::Mask::new(d.width, d.height);
        gousm_model::occlusion::occlusion_mask(&d, &Default::default(), &mut mask);
        let given = reps(51, &|| {
            confidence_map_with_mask(&conf, &st, &d, Some(&mask), &default).unwrap();
        });
        println!(
            "confidence_map at 1248x384, median of 51 (ms): {up:.2} upsampling only, {full:.2} with the default occlusion and refinement terms, {given:.2} with the occlusion mask given"
        );
    }
    println!(
        "\nforward at 1248x384, median of 3 medians of 7 (ms): plain | with confidence (default kind) | + full-resolution map (default params)"
    );
    for precision in [Precision::F32, Precision::Int8] {
        let (net, _) = load_net(precision, &source, &cfg, (1248, 384)).expect("loading");
        let time = |f: &dyn Fn()| -> f64 {
            f();
            median(
                (0..7)
                    .map(|_| {
                        let t = Instant::now();
                        f();
                        t.elapsed().as_secs_f64() * 1e3
                    })
                    .collect(),
            )
        };
        // interleave the three so that drift in machine load hits them alike
        let net: &dyn StereoNet = net.as_ref();
        let (mut a, mut b, mut c) = (Vec::new(), Vec::new(), Vec::new());
        for _ in 0..3 {
            a.push(time(&|| {
                net.infer(&l, &r, 3).unwrap();
            }));
            b.push(time(&|| {
                net.infer_with_confidence(&l, &r, 3, default.kind).unwrap();
            }));
            c.push(time(&|| {
                let (st, conf) = net.infer_with_confidence(&l, &r, 3, default.kind).unwrap();
                let d = tensor_to_disparity(&st[3]).unwrap();
                confidence_map(&conf, &st, &d, &default).unwrap();
            }));
        }
        println!(
            "{precision:?}: {:.1} | {:.1} | {:.1}",
            median(a),
            median(b),
            median(c)
        );
    }
}
