//! Tests of the quantised ops and model: the int8 conv against an f32 reference within its quantisation error
//! bound, the f32 mirror graph against `Gousm::forward`, calibration, int8 forward close to f32,
//! save/load round trip without the f32 weights.

use crate::net::{GousmConfig, build, rgb_to_tensor};
use crate::ops::{Conv2dCfg, Conv3dCfg, conv2d, conv3d};
use crate::quant::ops::{
    Act, OutKind, QAct, QConv, QParams, QuantizedWeights, Residual, quantize_weights,
};
use crate::quant::{QuantGousm, StereoNet};
use crate::synth::{SynthConfig, render_pair};
use candle_core::{Device, Tensor};
use candle_nn::VarMap;

fn max_abs(t: &Tensor) -> f32 {
    let m = || t.abs()?.flatten_all()?.max(0)?.to_scalar::<f32>();
    m().unwrap()
}

fn max_abs_diff(a: &Tensor, b: &Tensor) -> f32 {
    max_abs(&(a - b).unwrap())
}

fn mean_abs_diff(a: &Tensor, b: &Tensor) -> f32 {
    let m = || (a - b)?.abs()?.mean_all()?.to_scalar::<f32>();
    m().unwrap()
}

/// The int8 convolution of f32 weights `wt` and bias `b` with `[stride, padding, dilation]`.
fn median_abs_diff(a: &Tensor, b: &Tensor) -> f32 {
    let d = (a - b).unwrap().abs().unwrap().flatten_all().unwrap();
    let mut v: Vec<f32> = d.to_vec1().unwrap();
    v.sort_by(f32::total_cmp);
    v[v.len() / 2]
}

fn qconv(
    wt: &Tensor,
    b: Option<&Tensor>,
    [stride, pad, dilation]: [usize; 3],
    input_q: QParams,
    act: Act,
    out: OutKind,
) -> QConv {
    let weights = QuantizedWeights::from_f32(wt, b).unwrap();
    QConv::new(weights, stride, pad, dilation, input_q, act, out).unwrap()
}

/// Worst-case error of a quantised conv output against f32: per output channel
/// `s_in/2 * sum|w| + s_w/2 * sum|x|` over its receptive field, bounded here by the whole input.
fn error_bound(w: &Tensor, x: &Tensor, q: QParams) -> f32 {
    let cout = w.dim(0).unwrap();
    let wv: Vec<f32> = w.flatten_all().unwrap().to_vec1().unwrap();
    let per = wv.len() / cout;
    let (_, scales) = quantize_weights(&wv, cout);
    let xmax = max_abs(x);
    (0..cout)
        .map(|n| {
            let sw: f32 = wv[n * per..(n + 1) * per].iter().map(|v| v.abs()).sum();
            q.scale / 2.0 * sw + scales[n] / 2.0 * per as f32 * xmax + 1e-4
        })
        .fold(0.0, f32::max)
}

#[test]
fn qconv2d_within_quantisation_error() {
    let dev = Device::Cpu;
    for (cin, cout, h, w, stride, pad, dil) in [
        (32, 32, 9, 17, 1, 1, 1),
        (5, 7, 8, 9, 2, 1, 1),
        (6, 20, 10, 11, 1, 2, 2),
    ] {
        let x = Tensor::rand(-1f32, 2.0, (1, cin, h, w), &dev).unwrap();
        let wt = Tensor::randn(0f32, 0.1, (cout, cin, 3, 3), &dev).unwrap();
        let b = Tensor::randn(0f32, 0.1, cout, &dev).unwrap();
        let cfg = Conv2dCfg {
            stride: (stride, stride),
            padding: (pad, pad),
            dilation: (dil, dil),
        };
        let want = conv2d(&x, &wt, Some(&b), cfg).unwrap();
        let q = QParams::from_range(-1.0, 2.0);
        let conv = qconv(
            &wt,
            Some(&b),
            [stride, pad, dil],
            q,
            Act::None,
            OutKind::F32,
        );
        // f32 input quantised inside the op, and a pre-quantised u8 input: the same result.
        let got = conv.forward(&x, None).unwrap();
        let xq = QAct::quantize(&x, q).unwrap();
        let got_q = conv.forward_q(&xq, None).unwrap();
        assert_eq!(got.dims(), want.dims());
        assert_eq!(max_abs_diff(&got, &got_q), 0.0);
        let err = max_abs_diff(&got, &want);
        let bound = error_bound(&wt, &x, q);
        assert!(err <= bound, "err {err} > bound {bound}");
        // Typical error is far below the worst case.
        let rms = ((&got - &want).unwrap().sqr().unwrap().mean_all().unwrap())
            .to_scalar::<f32>()
            .unwrap()
            .sqrt();
        let ref_rms = want
            .sqr()
            .unwrap()
            .mean_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap()
            .sqrt();
        assert!(rms < 0.02 * ref_rms + 1e-3, "rms {rms} vs signal {ref_rms}");
    }
}

#[test]
fn qconv3d_leaky_residual_requantised() {
    let dev = Device::Cpu;
    let (cin, cout) = (8, 8);
    let x = Tensor::rand(-1f32, 1.0, (1, cin, 5, 6, 7), &dev).unwrap();
    let wt = Tensor::randn(0f32, 0.1, (cout, cin, 3, 3, 3), &dev).unwrap();
    let cfg = Conv3dCfg::same(3);
    let y = conv3d(&x, &wt, None, cfg).unwrap();
    let want = (candle_nn::ops::leaky_relu(&y, 0.2).unwrap() + &x).unwrap();
    let qi = QParams::from_range(-1.0, 1.0);
    let all = want.flatten_all().unwrap();
    let lo = all.min(0).unwrap().to_scalar::<f32>().unwrap();
    let hi = all.max(0).unwrap().to_scalar::<f32>().unwrap();
    let qo = QParams::from_range(lo, hi);
    let conv = qconv(&wt, None, [1, 1, 1], qi, Act::Leaky(0.2), OutKind::U8(qo));
    let xq = QAct::quantize(&x, qi).unwrap();
    let out = conv
        .forward_q(&xq, Some(&Residual::U8(xq.clone())))
        .unwrap();
    assert_eq!(out.dims(), &[1, 5, 6, 7, 8]);
    let got = QAct {
        t: out,
        q: qo,
        c: cout,
    }
    .dequantize()
    .unwrap();
    let err = max_abs_diff(&got, &want);
    let bound = error_bound(&wt, &x, qi) + qi.scale / 2.0 + qo.scale / 2.0 + 1e-4;
    assert!(err <= bound, "err {err} > bound {bound}");
}

fn pairs(n: usize, seed: u64, w: usize, h: usize) -> Vec<(Tensor, Tensor)> {
    let cfg = SynthConfig {
        width: w,
        height: h,
        max_disp: 32.0,
        ..SynthConfig::default()
    };
    (0..n)
        .map(|i| {
            let s = render_pair(&cfg, seed + i as u64);
            (
                rgb_to_tensor(&s.left, &Device::Cpu).unwrap(),
                rgb_to_tensor(&s.right, &Device::Cpu).unwrap(),
            )
        })
        .collect()
}

#[test]
fn mirror_graph_equals_gousm_and_int8_is_close() {
    let mut with_corr = GousmConfig::tiny();
    for r in &mut with_corr.refine {
        r.corr_radius = 1;
    }
    let mut with_sgm = GousmConfig::tiny();
    with_sgm.semi_global = true;
    // Both kinds of batch norm statistics: folded running ones, the batch's own after the conv.
    let mut running = GousmConfig::tiny();
    running.norm_stats = crate::net::NormStats::Running;
    // Refinement convs with biases in place of batch norms.
    let plain = crate::net::tests::tiny_plain();
    // The first stage's soft-argmax over a window of levels.
    let mut window = GousmConfig::tiny();
    window.soft_argmax_radius = Some(1);
    // Convex upsampling in every refinement stage.
    let mut convex = GousmConfig::tiny();
    for r in &mut convex.refine {
        r.convex_upsample = true;
    }
    for cfg in [
        GousmConfig::tiny(),
        with_corr,
        with_sgm,
        running,
        plain,
        window,
        convex,
    ] {
        mirror_graph_equals_gousm_and_int8_is_close_for(&cfg);
    }
}

fn mirror_graph_equals_gousm_and_int8_is_close_for(cfg: &GousmConfig) {
    let (net, vm) = build(cfg, 3, &Device::Cpu).unwrap();
    if cfg.semi_global {
        // Penalties of the order of the random network's score differences (about 0.1), as a
        // trained network's are of its own: far larger ones make every path sum the scores,
        // and with them the quantisation errors, over the whole row.
        crate::net::tests::set_semi_global_gain(&vm, 1.5);
        crate::net::tests::set_semi_global_scalar(
            &vm,
            crate::net::spec::SemiGlobalParams::PENALTIES,
            &[0.05, 0.2],
        );
    }
    if cfg.refine.iter().any(|r| r.convex_upsample) {
        // Gates and logits of a random layer's scale, as trained ones are: times CONVEX_SCALE,
        // random weights would make every gate extrapolate far beyond its neighbours.
        let data = vm.data().lock().unwrap();
        for s in 1..=3 {
            let v = &data[&format!("refine{s}.conv_out.weight")];
            let t = v.as_tensor();
            let n = crate::ops::CONVEX_CHANNELS - 1;
            let rest = (t.narrow(0, 1, n).unwrap() / crate::ops::CONVEX_SCALE).unwrap();
            v.set(&Tensor::cat(&[&t.narrow(0, 0, 1).unwrap(), &rest], 0).unwrap())
                .unwrap();
        }
    }
    let mut q = QuantGousm::from_varmap(cfg, &vm).unwrap();
    let data = pairs(3, 10, 70, 37);
    let (l, r) = &data[2];
    let want = net.forward(l, r, 3, false).unwrap();
    let mirror = q.forward_f32(l, r, 3).unwrap();
    assert_eq!(want.len(), 4);
    for (a, b) in want.iter().zip(&mirror) {
        assert_eq!(a.dims(), b.dims());
        assert!(max_abs_diff(a, b) < 1e-3, "{}", max_abs_diff(a, b));
    }
    assert!(q.forward(l, r, 3).is_err(), "uncalibrated must fail");
    q.calibrate(&data[..2]).unwrap();
    let got = q.infer(l, r, 3).unwrap();
    for (s, (a, b)) in want.iter().zip(&got).enumerate() {
        assert_eq!(a.dims(), b.dims());
        if cfg.soft_argmax_radius.is_some() {
            // A random network's scores are nearly flat, so the quantisation error moves the
            // best level, and the window with it, at some pixels: most must agree closely.
            let med = median_abs_diff(a, b);
            assert!(med < 0.25, "stage {s}: median |int8 - f32| = {med}");
            continue;
        }
        let mean_err = mean_abs_diff(a, b);
        // Disparities here span 0..32 px; int8 must stay within a fraction of a pixel on average.
        assert!(mean_err < 0.5, "stage {s}: mean |int8 - f32| = {mean_err}");
    }
    // last_stage is honoured.
    assert_eq!(q.infer(l, r, 1).unwrap().len(), 2);
}

/// The tiny network with weights of `seed`, quantised, calibrated on two 48x24 pairs of
/// `pairs_seed`; with its config, its f32 weights and the pairs.
fn calibrated_tiny(
    seed: u64,
    pairs_seed: u64,
) -> (GousmConfig, VarMap, QuantGousm, Vec<(Tensor, Tensor)>) {
    calibrated(GousmConfig::tiny(), seed, pairs_seed)
}

fn calibrated(
    cfg: GousmConfig,
    seed: u64,
    pairs_seed: u64,
) -> (GousmConfig, VarMap, QuantGousm, Vec<(Tensor, Tensor)>) {
    let (_, vm) = build(&cfg, seed, &Device::Cpu).unwrap();
    let mut q = QuantGousm::from_varmap(&cfg, &vm).unwrap();
    let data = pairs(2, pairs_seed, 48, 24);
    q.calibrate(&data).unwrap();
    (cfg, vm, q, data)
}

/// Saves `q` into `dir`, loads it back and checks that the loaded model gives the same outputs
/// bit for bit on `data[0]`; returns it.
fn saved_and_loaded(
    q: &QuantGousm,
    cfg: &GousmConfig,
    data: &[(Tensor, Tensor)],
    dir: &std::path::Path,
) -> QuantGousm {
    let path = dir.join("tiny.int8.safetensors");
    q.save(&path).unwrap();
    let loaded = QuantGousm::load(&path).unwrap();
    assert_eq!(loaded.config(), cfg);
    let (l, r) = &data[0];
    let a = q.forward(l, r, 3).unwrap();
    let b = loaded.forward(l, r, 3).unwrap();
    for (x, y) in a.iter().zip(&b) {
        assert_eq!(max_abs_diff(x, y), 0.0);
    }
    loaded
}

#[test]
fn save_load_round_trip_without_f32() {
    // Both kinds of batch norm statistics: folded running ones, the batch's own after the conv.
    let mut running = GousmConfig::tiny();
    running.norm_stats = crate::net::NormStats::Running;
    let (cfg, _, q, data) = calibrated(running, 5, 20);
    let dir = std::env::temp_dir().join(format!("gousm-quant-r{}", std::process::id()));
    saved_and_loaded(&q, &cfg, &data, &dir);
    let _ = std::fs::remove_dir_all(&dir);

    let (cfg, vm, q, data) = calibrated_tiny(5, 20);
    let dir = std::env::temp_dir().join(format!("gousm-quant-{}", std::process::id()));
    let loaded = saved_and_loaded(&q, &cfg, &data, &dir);
    let (l, r) = &data[0];
    assert!(loaded.forward_f32(l, r, 3).is_err());
    // An f32 weights file is refused with a message naming it.
    let f32_path = dir.join("f32.safetensors");
    vm.save(&f32_path).unwrap();
    let e = QuantGousm::load(&f32_path).unwrap_err().to_string();
    assert!(
        e.contains("f32.safetensors") && e.contains("gousm_quant"),
        "{e}"
    );
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn int8_file_of_another_configuration_is_refused() {
    use crate::net::WeightsSource;
    use crate::quant::{Precision, calib::load_net};
    let (cfg, _, q, _) = calibrated_tiny(6, 30);
    let dir = std::env::temp_dir().join(format!("gousm-quant-cfg-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    q.save(&dir.join("w.int8.safetensors")).unwrap();
    let src = WeightsSource::File(dir.join("w.safetensors"));
    assert!(load_net(Precision::Int8, &src, &cfg, (48, 24)).is_ok());
    // The same name, another inference rule: the int8 file would silently run the old one.
    let mut other = cfg.clone();
    other.soft_argmax_radius = Some(1);
    let e = load_net(Precision::Int8, &src, &other, (48, 24))
        .err()
        .unwrap()
        .to_string();
    assert!(
        e.contains("w.int8.safetensors") && e.contains("re-quantise"),
        "{e}"
    );
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn semi_global_values_are_saved_with_the_int8_model() {
    let mut cfg = GousmConfig::tiny();
    cfg.semi_global = true;
    let (_, vm) = build(&cfg, 2, &Device::Cpu).unwrap();
    crate::net::tests::set_semi_global_gain(&vm, 3.0);
    let mut q = QuantGousm::from_varmap(&cfg, &vm).unwrap();
    let data = pairs(2, 40, 48, 24);
    q.calibrate(&data).unwrap();
    let dir = std::env::temp_dir().join(format!("gousm-quant-sgm-{}", std::process::id()));
    let path = dir.join("sgm.int8.safetensors");
    q.save(&path).unwrap();
    let loaded = QuantGousm::load(&path).unwrap();
    let (l, r) = &data[0];
    let a = q.forward(l, r, 3).unwrap();
    let b = loaded.forward(l, r, 3).unwrap();
    for (x, y) in a.iter().zip(&b) {
        assert_eq!(max_abs_diff(x, y), 0.0);
    }
    // Without its aggregation the same int8 layers answer differently.
    let mut plain = q.clone();
    plain.net.semi_global = None;
    let c = plain.forward(l, r, 0).unwrap();
    assert!(max_abs_diff(&a[0], &c[0]) > 1e-3);
    let _ = std::fs::remove_dir_all(&dir);
}

/// Bit patterns of a u8 or f32 tensor (-0.0 folded into 0.0).
fn bits(t: &Tensor) -> Vec<u32> {
    match t.dtype() {
        candle_core::DType::U8 => t
            .flatten_all()
            .unwrap()
            .to_vec1::<u8>()
            .unwrap()
            .into_iter()
            .map(u32::from)
            .collect(),
        _ => t
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap()
            .into_iter()
            .map(|v| (v + 0.0).to_bits())
            .collect(),
    }
}

/// The row-kernel paths this CPU has (each test of the row kernels runs on all of them); a
/// line on stderr names the ones skipped.
fn row_paths(test: &str) -> Vec<crate::quant::Path> {
    use crate::quant::Path;
    let (have, lack): (Vec<Path>, Vec<Path>) = [Path::Avx2Rows, Path::Avx512Rows]
        .into_iter()
        .partition(|p| p.is_available());
    for p in lack {
        crate::quant::kernel::report_skip(&format!(
            "{test}: int8 path {} skipped, this CPU lacks its instructions",
            p.name()
        ));
    }
    have
}

/// Runs `case` on every row path this CPU has ([`row_paths`]).
fn on_row_paths(test: &str, case: fn(crate::quant::Path)) {
    for path in row_paths(test) {
        case(path);
    }
}

#[test]
fn fused_epilogue_equals_scalar_epilogue() {
    on_row_paths("fused_epilogue_equals_scalar_epilogue", fused_epilogue_case);
}

fn fused_epilogue_case(path: crate::quant::Path) {
    let dev = Device::Cpu;
    let q_in = QParams::from_range(-1.0, 2.0);
    let q_out = QParams::from_range(-0.5, 3.0);
    for (i, (cin, cout, w, dil)) in [
        (4, 4, 150, 1),
        (8, 8, 75, 2),
        (16, 16, 40, 1),
        (8, 1, 140, 1),
        (12, 20, 30, 1),
        (3, 6, 33, 1),
    ]
    .into_iter()
    .enumerate()
    {
        let x = Tensor::rand(-1f32, 2.0, (1, cin, 5, w), &dev).unwrap();
        let wt = Tensor::randn(0f32, 0.2, (cout, cin, 3, 3), &dev).unwrap();
        let b = Tensor::randn(0f32, 0.1, cout, &dev).unwrap();
        let xq = QAct::quantize(&x, q_in).unwrap();
        let res_f = Tensor::randn(0f32, 1.0, (1, cout, 5, w), &dev).unwrap();
        let res_q = QAct::quantize(&res_f, q_out).unwrap();
        for act in [Act::None, Act::Relu, Act::Leaky(0.2)] {
            for out in [OutKind::F32, OutKind::U8(q_out)] {
                for res in [
                    None,
                    Some(Residual::F32(res_f.clone())),
                    Some(Residual::U8(res_q.clone())),
                ] {
                    let mut conv = qconv(&wt, Some(&b), [1, dil, dil], q_in, act, out);
                    conv.post_act = if i % 2 == 0 { Act::Relu } else { Act::None };
                    conv.path = crate::quant::Path::Scalar;
                    // u8 input, and f32 input quantised inside the op.
                    let want = conv.forward_q(&xq, res.as_ref()).unwrap();
                    let want_f = conv.forward(&x, res.as_ref()).unwrap();
                    conv.path = path;
                    let got = conv.forward_q(&xq, res.as_ref()).unwrap();
                    let got_f = conv.forward(&x, res.as_ref()).unwrap();
                    let p = path.name();
                    assert_eq!(bits(&want_f), bits(&got_f), "{p}: f32 input {cin}->{cout}");
                    assert_eq!(want.dims(), got.dims());
                    let (a, g) = (bits(&want), bits(&got));
                    if let Some(k) = (0..a.len()).find(|&k| a[k] != g[k]) {
                        panic!(
                            "{p}: {cin}->{cout} w {w} {act:?} {out:?} residual {}: element {k}: {} vs {}",
                            res.is_some(),
                            a[k],
                            g[k]
                        );
                    }
                }
            }
        }
    }
}

#[test]
fn forward_parts_equals_forward_on_the_concatenation() {
    on_row_paths(
        "forward_parts_equals_forward_on_the_concatenation",
        forward_parts_case,
    );
}

/// An f32 part taken as it is (no affine map).
fn plain_part(t: &Tensor) -> crate::quant::ops::Part<'_> {
    crate::quant::ops::Part::F32 {
        t,
        mul: 1.0,
        add: 0.0,
    }
}

/// `forward_parts` runs on the row kernels (`None` on a tile path).
fn forward_parts_case(path: crate::quant::Path) {
    use crate::quant::ops::Part;
    let dev = Device::Cpu;
    let q_in = QParams::from_range(-2.0, 3.0);
    // Along the batch: identical maps, so bit-identical to quantising the cat.
    let a = Tensor::rand(-1f32, 2.0, (1, 3, 7, 37), &dev).unwrap();
    let b = Tensor::rand(-1f32, 2.0, (1, 3, 7, 37), &dev).unwrap();
    let wt = Tensor::randn(0f32, 0.2, (8, 3, 5, 5), &dev).unwrap();
    let mut conv = qconv(&wt, None, [2, 2, 1], q_in, Act::Leaky(0.2), OutKind::F32);
    conv.path = path;
    let want = conv
        .forward(&Tensor::cat(&[&a, &b], 0).unwrap(), None)
        .unwrap();
    let parts = [plain_part(&a), plain_part(&b)];
    let got = conv
        .forward_parts(&parts, true, OutKind::F32)
        .unwrap()
        .expect("a row path runs forward_parts");
    assert_eq!(bits(&want), bits(&got));
    // Along the channels: an affine f32 part, a u8 part with a second (unused) batch item,
    // a plain f32 part; equal up to one quantisation step of a few inputs.
    let x1 = Tensor::rand(0f32, 1.0, (1, 2, 6, 40), &dev).unwrap();
    let f = Tensor::rand(-1f32, 2.0, (2, 5, 6, 40), &dev).unwrap();
    let fq = QAct::quantize(&f, QParams::from_range(-1.0, 2.0)).unwrap();
    let x3 = Tensor::rand(-1f32, 1.0, (1, 3, 6, 40), &dev).unwrap();
    let wt = Tensor::randn(0f32, 0.2, (8, 10, 3, 3), &dev).unwrap();
    let mut conv = qconv(&wt, None, [1, 1, 1], q_in, Act::None, OutKind::F32);
    conv.path = path;
    let cat = Tensor::cat(
        &[
            &((&x1 * 2.0).unwrap() - 1.0).unwrap(),
            &fq.dequantize().unwrap().narrow(0, 0, 1).unwrap(),
            &x3,
        ],
        1,
    )
    .unwrap();
    let want = conv.forward(&cat, None).unwrap();
    let parts = [
        Part::F32 {
            t: &x1,
            mul: 2.0,
            add: -1.0,
        },
        Part::U8(&fq),
        plain_part(&x3),
    ];
    let got = conv
        .forward_parts(&parts, false, OutKind::F32)
        .unwrap()
        .unwrap();
    assert_eq!(want.dims(), got.dims());
    let wmax: f32 = wt.abs().unwrap().max_all().unwrap().to_scalar().unwrap();
    // One input off by one step in up to a couple of taps.
    let tol = 3.0 * wmax * q_in.scale;
    assert!(
        max_abs_diff(&want, &got) <= tol,
        "{} > {tol}",
        max_abs_diff(&want, &got)
    );
}

#[test]
fn fused_soft_argmax_matches_ops() {
    let dev = Device::Cpu;
    let s = Tensor::randn(0f32, 3.0, (2, 24, 5, 7), &dev).unwrap();
    let want = crate::ops::soft_argmax(&s, 8.0).unwrap();
    let got = super::model::soft_argmax_fused(&s, 8.0, None, None)
        .unwrap()
        .0;
    assert_eq!(want.dims(), got.dims());
    assert!(max_abs_diff(&want, &got) < 1e-3);
}

#[test]
fn layers_kept_f32_are_saved_and_loaded() {
    let (_, _, mut q, data) = calibrated_tiny(6, 21);
    let (l, r) = &data[0];
    let all_int8 = q.forward(l, r, 3).unwrap();
    let keep = ["feature.conv1", "aggregation.out", "refine1.atrous1.conv"];
    q.set_f32_layers(&keep).unwrap();
    assert_eq!(q.f32_layers(), keep.map(String::from).to_vec());
    assert!(q.set_f32_layers(&["no.such.layer"]).is_err());
    q.set_f32_layers(&keep).unwrap();
    let mixed = q.forward(l, r, 3).unwrap();
    // Mixed precision is a different computation, close to all-int8 and to f32.
    let f32 = q.forward_f32(l, r, 3).unwrap();
    let scale = max_abs(&f32[3]) + 1.0;
    assert!(max_abs_diff(&mixed[3], &f32[3]) < 0.5 * scale);
    assert!(max_abs_diff(&mixed[3], &all_int8[3]) > 0.0);
    let dir = std::env::temp_dir().join(format!("gousm-quant-mixed-{}", std::process::id()));
    let path = dir.join("tiny.int8.safetensors");
    q.save(&path).unwrap();
    let loaded = QuantGousm::load(&path).unwrap();
    assert_eq!(loaded.f32_layers(), q.f32_layers());
    let b = loaded.forward(l, r, 3).unwrap();
    for (x, y) in mixed.iter().zip(&b) {
        assert_eq!(max_abs_diff(x, y), 0.0);
    }
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn gwc_part_equals_conv_of_the_f32_volume() {
    on_row_paths("gwc_part_equals_conv_of_the_f32_volume", gwc_part_case);
}

/// `forward_parts` runs on the row kernels (`None` on a tile path).
fn gwc_part_case(path: crate::quant::Path) {
    use crate::quant::ops::Part;
    let dev = Device::Cpu;
    let fl = Tensor::randn(0f32, 1.0, (1, 8, 6, 23), &dev).unwrap();
    let fr = Tensor::randn(0f32, 1.0, (1, 8, 6, 23), &dev).unwrap();
    let (groups, levels) = (4, 5);
    let q_in = QParams::from_range(-1.5, 2.5);
    let wt = Tensor::randn(0f32, 0.2, (8, groups, 3, 3, 3), &dev).unwrap();
    let mut conv = qconv(
        &wt,
        None,
        [1, 1, 1],
        q_in,
        Act::Leaky(0.2),
        OutKind::U8(q_in),
    );
    conv.path = path;
    let vol = crate::ops::gwc_volume(&fl, &fr, groups, levels).unwrap();
    let want = conv.forward(&vol, None).unwrap();
    let parts = [Part::Gwc {
        left: &fl,
        right: &fr,
        groups,
        levels,
    }];
    let got = conv
        .forward_parts(&parts, false, conv.out)
        .unwrap()
        .expect("a row path runs forward_parts");
    assert_eq!(want.dims(), got.dims());
    assert_eq!(bits(&want), bits(&got));
}

/// Outputs of the default weight files (`model/weights/{wide,edge}.*`, f32 and int8) on one
/// synthetic pair, pinned: a change of the code (tensor names, the int8 file format, the graph,
/// a kernel) must keep them. The values were printed by the code before the network's
/// description was rewritten as one layer list, and the rewrite reproduced them bit for bit; a new
/// set of weights updates its rows in the same commit (`-- --nocapture` prints them).
/// Sum, sum of squares (f64) and FNV-1a of the bits (printed; this machine only: a kernel path
/// of another CPU may round differently) of stages 0 and 3 at 96x64.
#[test]
fn default_weight_files_give_the_pinned_outputs() {
    use crate::net::{load_weights_bytes, parse_config};
    use std::path::Path;
    fn stats(t: &Tensor) -> (f64, f64, u64) {
        let v: Vec<f32> = t.flatten_all().unwrap().to_vec1().unwrap();
        let s: f64 = v.iter().map(|&x| x as f64).sum();
        let s2: f64 = v.iter().map(|&x| (x as f64) * (x as f64)).sum();
        let mut h = 0xcbf29ce484222325u64;
        for x in &v {
            h = (h ^ x.to_bits() as u64).wrapping_mul(0x100000001b3);
        }
        (s, s2, h)
    }
    let files: [(&str, &[u8], &str, &[u8]); 16] = [
        (
            "wide-convex6",
            include_bytes!("../../weights/wide-convex6.safetensors"),
            include_str!("../../weights/wide-convex6.json"),
            include_bytes!("../../weights/wide-convex6.int8.safetensors"),
        ),
        (
            "wide-win7",
            include_bytes!("../../weights/wide-win7.safetensors"),
            include_str!("../../weights/wide-win7.json"),
            include_bytes!("../../weights/wide-win7.int8.safetensors"),
        ),
        (
            "wide-flip3",
            include_bytes!("../../weights/wide-flip3.safetensors"),
            include_str!("../../weights/wide-flip3.json"),
            include_bytes!("../../weights/wide-flip3.int8.safetensors"),
        ),
        (
            "wide-plain7",
            include_bytes!("../../weights/wide-plain7.safetensors"),
            include_str!("../../weights/wide-plain7.json"),
            include_bytes!("../../weights/wide-plain7.int8.safetensors"),
        ),
        (
            "wide-plain",
            include_bytes!("../../weights/wide-plain.safetensors"),
            include_str!("../../weights/wide-plain.json"),
            include_bytes!("../../weights/wide-plain.int8.safetensors"),
        ),
        (
            "wide-long5",
            include_bytes!("../../weights/wide-long5.safetensors"),
            include_str!("../../weights/wide-long5.json"),
            include_bytes!("../../weights/wide-long5.int8.safetensors"),
        ),
        (
            "wide-long",
            include_bytes!("../../weights/wide-long.safetensors"),
            include_str!("../../weights/wide-long.json"),
            include_bytes!("../../weights/wide-long.int8.safetensors"),
        ),
        (
            "wide-dense",
            include_bytes!("../../weights/wide-dense.safetensors"),
            include_str!("../../weights/wide-dense.json"),
            include_bytes!("../../weights/wide-dense.int8.safetensors"),
        ),
        (
            "wide-rooms2",
            include_bytes!("../../weights/wide-rooms2.safetensors"),
            include_str!("../../weights/wide-rooms2.json"),
            include_bytes!("../../weights/wide-rooms2.int8.safetensors"),
        ),
        (
            "wide-pairs",
            include_bytes!("../../weights/wide-pairs.safetensors"),
            include_str!("../../weights/wide-pairs.json"),
            include_bytes!("../../weights/wide-pairs.int8.safetensors"),
        ),
        (
            "wide-refine",
            include_bytes!("../../weights/wide-refine.safetensors"),
            include_str!("../../weights/wide-refine.json"),
            include_bytes!("../../weights/wide-refine.int8.safetensors"),
        ),
        (
            "wide-real",
            include_bytes!("../../weights/wide-real.safetensors"),
            include_str!("../../weights/wide-real.json"),
            include_bytes!("../../weights/wide-real.int8.safetensors"),
        ),
        (
            "wide-proxy",
            include_bytes!("../../weights/wide-proxy.safetensors"),
            include_str!("../../weights/wide-proxy.json"),
            include_bytes!("../../weights/wide-proxy.int8.safetensors"),
        ),
        (
            "wide-sgm",
            include_bytes!("../../weights/wide-sgm.safetensors"),
            include_str!("../../weights/wide-sgm.json"),
            include_bytes!("../../weights/wide-sgm.int8.safetensors"),
        ),
        (
            "wide",
            include_bytes!("../../weights/wide.safetensors"),
            include_str!("../../weights/wide.json"),
            include_bytes!("../../weights/wide.int8.safetensors"),
        ),
        (
            "edge",
            include_bytes!("../../weights/edge.safetensors"),
            include_str!("../../weights/edge.json"),
            include_bytes!("../../weights/edge.int8.safetensors"),
        ),
    ];
    let data = pairs(1, 77, 96, 64);
    let (l, r) = &data[0];
    let mut got = Vec::new();
    for (name, f32_bytes, json, int8_bytes) in files {
        let cfg = parse_config(json, Path::new(name)).unwrap();
        let (net, _) = load_weights_bytes(f32_bytes, Path::new(name), &cfg, &Device::Cpu).unwrap();
        let q = QuantGousm::load_bytes(int8_bytes, Path::new(name)).unwrap();
        let f = net.forward(l, r, 3, false).unwrap();
        let i = q.forward(l, r, 3).unwrap();
        for (p, out) in [("f32", &f), ("int8", &i)] {
            for s in [0, 3] {
                let (a, b, h) = stats(&out[s]);
                println!("{name} {p} stage {s}: sum {a:.6} sumsq {b:.6} fnv {h:#018x}");
                got.push((name, p, s, a, b));
            }
        }
    }
    // Printed by this test, with the FNV-1a of the bits in the comments. Every int8 row was
    // calibrated with the 1e-3 clip except `wide` (3e-3), on 16 pairs except `wide-convex6`
    // (48). The rows from `wide-convex6` to
    // `wide-proxy` (the defaults from 2026-12-21 to now, newest first; since 2026-12-23 with
    // batch norm by the batch's statistics) were printed on an AMD EPYC Zen 5 with each of the
    // six int8 paths forced by `GOUSM_QUANT_PATH`, the same bits on all; `wide-sgm` on an AMD
    // EPYC Zen 4 (a Zen 3 prints the same bits); `wide` on the AMD EPYC (avx2-rows and
    // avx512-rows the same); `edge` on a 2-core Xeon with AVX-512 VNNI (a Zen 4 the same).
    let want: [(&str, &str, usize, f64, f64); 64] = [
        ("wide-convex6", "f32", 0, 2392.092569, 62854.968280), // 0x7967e6ca28443004
        ("wide-convex6", "f32", 3, 156145.470089, 4123860.503486), // 0xd657ff68886c9650
        ("wide-convex6", "int8", 0, 2414.767689, 63809.958667), // 0xd303f1a111b27c5a
        ("wide-convex6", "int8", 3, 157668.794487, 4185582.701796), // 0xb1118f5be33b1cc4
        ("wide-win7", "f32", 0, 2359.344035, 61484.489112),    // 0x38f565b5f0b1bb47
        ("wide-win7", "f32", 3, 153684.175192, 4018935.674980), // 0x73aeb0cc65f43219
        ("wide-win7", "int8", 0, 2369.159153, 61777.188343),   // 0xf14db0d3c61b5cda
        ("wide-win7", "int8", 3, 154249.842733, 4038602.244213), // 0x618e53fffa6446dc
        ("wide-flip3", "f32", 0, 2578.598604, 74683.088937),   // 0xceaa5f1a1adf0782
        ("wide-flip3", "f32", 3, 166386.404118, 4834678.416652), // 0x32d52029956f1368
        ("wide-flip3", "int8", 0, 2575.345042, 74538.148126),  // 0x95973686fc6d080d
        ("wide-flip3", "int8", 3, 166345.607818, 4831354.611470), // 0x34f332b74046d580
        ("wide-plain7", "f32", 0, 2544.959891, 72210.981837),  // 0x63b70dfd4c8dbbb3
        ("wide-plain7", "f32", 3, 166501.245225, 4792583.438310), // 0x800501fcac314c8a
        ("wide-plain7", "int8", 0, 2530.040661, 71367.427351), // 0xaa7112dad98f05d8
        ("wide-plain7", "int8", 3, 165587.833670, 4739458.273886), // 0xc67666ff81459acd
        ("wide-plain", "f32", 0, 2330.209311, 59785.331989),   // 0x2653ede7bc6f78d4
        ("wide-plain", "f32", 3, 149811.411900, 3845567.001672), // 0xe4992ba2120fbf48
        ("wide-plain", "int8", 0, 2285.917194, 57638.574415),  // 0x8809374367fcc6ea
        ("wide-plain", "int8", 3, 146850.910523, 3702173.250476), // 0xd2f30ad14b0074ca
        ("wide-long5", "f32", 0, 2130.062832, 51039.911811),   // 0x3edfb9d78d0bbc92
        ("wide-long5", "f32", 3, 138326.367141, 3327199.900117), // 0x8ba5a5d8bea625d0
        ("wide-long5", "int8", 0, 2111.261134, 50229.366526),  // 0x112b2484998302c3
        ("wide-long5", "int8", 3, 137034.467874, 3273326.170873), // 0xcf630dd4a2aad181
        ("wide-long", "f32", 0, 2312.151350, 59141.987496),    // 0xa30992b39bb3d6b3
        ("wide-long", "f32", 3, 150594.067513, 3879473.731103), // 0xec046c14a845908e
        ("wide-long", "int8", 0, 2328.606350, 60092.059160),   // 0x8533d8c47da5898b
        ("wide-long", "int8", 3, 151590.863417, 3936953.330786), // 0x5060426e5e0ccbde
        ("wide-dense", "f32", 0, 2355.919629, 61855.759295),   // 0xc208a2cb8528b157
        ("wide-dense", "f32", 3, 148081.721750, 3729815.700100), // 0x731f57554071b3a6
        ("wide-dense", "int8", 0, 2389.711434, 63848.661510),  // 0xeffa41bd9ffb408d
        ("wide-dense", "int8", 3, 150158.996148, 3846823.163165), // 0x02f79c1a1a85ed70
        ("wide-rooms2", "f32", 0, 2378.983583, 62487.989316),  // 0xc9d0a7030125f095
        ("wide-rooms2", "f32", 3, 148448.914630, 3720222.483951), // 0x3c8b2920787d555c
        ("wide-rooms2", "int8", 0, 2412.931336, 64433.017885), // 0xa0b3c504ad987507
        ("wide-rooms2", "int8", 3, 150596.259905, 3836375.171533), // 0x9e77faf56edcf7d9
        ("wide-pairs", "f32", 0, 2411.560570, 64718.859449),   // 0xba4a7b776c098c46
        ("wide-pairs", "f32", 3, 149972.344237, 3820757.673404), // 0xef406b99e746e579
        ("wide-pairs", "int8", 0, 2419.227062, 65168.566096),  // 0xc8590994f90c0eee
        ("wide-pairs", "int8", 3, 150434.190918, 3849381.463735), // 0xf6ed7a4433966eba
        ("wide-refine", "f32", 0, 2346.135408, 62039.989211),  // 0x5e3cdde41a86de7e
        ("wide-refine", "f32", 3, 145728.570807, 3620690.863145), // 0xfb9e4d607a0549b3
        ("wide-refine", "int8", 0, 2399.300300, 65340.032977), // 0x2f156b50bd2fbd5a
        ("wide-refine", "int8", 3, 149037.217631, 3808621.766022), // 0x034cd25a41ea7621
        ("wide-real", "f32", 0, 2308.856037, 61094.852633),    // 0xdbeb5d68185429f9
        ("wide-real", "f32", 3, 143252.770460, 3524612.409603), // 0xd44a11c6d06b756b
        ("wide-real", "int8", 0, 2337.958009, 62800.412059),   // 0xa284dd239909e739
        ("wide-real", "int8", 3, 145049.456033, 3622916.247101), // 0x273b6fead9e36a6f
        ("wide-proxy", "f32", 0, 2323.967586, 61516.942286),   // 0x1e15cf24842b3cf6
        ("wide-proxy", "f32", 3, 141868.489985, 3457334.343491), // 0xa3893b98c67e7945
        ("wide-proxy", "int8", 0, 2347.123801, 63064.689748),  // 0x4f78d2c86fecbde6
        ("wide-proxy", "int8", 3, 143175.628578, 3532618.831943), // 0x2827329b0b8b83bf
        ("wide-sgm", "f32", 0, 2122.732840, 50033.230277),     // 0x39fb18492119a1ba
        ("wide-sgm", "f32", 3, 144770.548273, 3571019.013807), // 0x45d21fc623ac226b
        ("wide-sgm", "int8", 0, 2089.024712, 48628.971310),    // 0x679f0957684151e4
        ("wide-sgm", "int8", 3, 142407.359549, 3468906.310324), // 0xd2813525673109a6
        ("wide", "f32", 0, 1965.761029, 44158.667925),         // 0x386de7cf42d0f9e5
        ("wide", "f32", 3, 129726.138944, 2941399.915559),     // 0x4f4d9545ec558e78
        ("wide", "int8", 0, 1999.594202, 46276.732764),        // 0x7db000364ed9cc5b
        ("wide", "int8", 3, 132018.340373, 3077939.937347),    // 0xcf131b557a858674
        ("edge", "f32", 0, 1900.901405, 43046.533209),         // 0x013b375fba973302
        ("edge", "f32", 3, 123339.178305, 2807394.758949),     // 0xdce08eb0a4ae1c76
        ("edge", "int8", 0, 1902.949900, 43063.709107),        // 0x847f9616b7ad8145
        ("edge", "int8", 3, 123433.135990, 2805982.166198),    // 0x9e807f65bea49994
    ];
    for (g, w) in got.iter().zip(&want) {
        assert_eq!((g.0, g.1, g.2), (w.0, w.1, w.2));
        let tol = |x: f64| 1e-4 * x.abs().max(1.0);
        assert!(
            (g.3 - w.3).abs() <= tol(w.3) && (g.4 - w.4).abs() <= tol(w.4),
            "{} {} stage {}: sum {} sumsq {}, pinned {} {}",
            g.0,
            g.1,
            g.2,
            g.3,
            g.4,
            w.3,
            w.4
        );
    }
}

#[test]
fn repeated_inferences_reuse_the_activations_exactly() {
    // The int8 model keeps each layer's u8 output and writes the next frame's into it in place.
    // On every path: a model that ran other frames before (other content, another size) gives
    // the same bits as a fresh model, and a frame twice in a row gives the same bits twice. The
    // default weights' network: its convex stages keep their convs' channels-last f32 outputs.
    let cfg = crate::net::GousmConfig::wide_plain();
    let (_, vm) = build(&cfg, 5, &Device::Cpu).unwrap();
    let mut q = QuantGousm::from_varmap(&cfg, &vm).unwrap();
    q.calibrate(&pairs(2, 11, 96, 64)).unwrap();
    let (a, b, c) = (
        pairs(1, 21, 96, 64),
        pairs(1, 22, 96, 64),
        pairs(1, 23, 64, 48),
    );
    let run = |m: &QuantGousm, d: &[(Tensor, Tensor)]| -> Vec<Vec<u32>> {
        let out = m.forward(&d[0].0, &d[0].1, 3).unwrap();
        out.iter().map(bits).collect()
    };
    for path in all_paths("repeated_inferences_reuse_the_activations_exactly") {
        let mut warm = q.clone();
        warm.set_path(path);
        let fresh = |d: &[(Tensor, Tensor)]| {
            let mut m = q.clone();
            m.set_path(path);
            run(&m, d)
        };
        let first = run(&warm, &a);
        assert_eq!(first, fresh(&a), "{}: first frame", path.name());
        // Every int8 layer with a u8 output keeps it (the reuse below is exercised).
        assert!(
            warm.kept_outputs() >= 10,
            "{}: {} kept",
            path.name(),
            warm.kept_outputs()
        );
        assert_eq!(run(&warm, &b), fresh(&b), "{}: second frame", path.name());
        assert_eq!(run(&warm, &c), fresh(&c), "{}: smaller frame", path.name());
        assert_eq!(run(&warm, &a), first, "{}: first frame again", path.name());
        assert_eq!(run(&warm, &a), first, "{}: twice in a row", path.name());
    }
    // The convex stages' convs keep their outputs too: two more than the same network with
    // bilinear stages.
    let mut bilinear = cfg.clone();
    for r in &mut bilinear.refine {
        r.convex_upsample = false;
    }
    let kept = |cfg: &crate::net::GousmConfig| {
        let (_, vm) = build(cfg, 5, &Device::Cpu).unwrap();
        let mut m = QuantGousm::from_varmap(cfg, &vm).unwrap();
        m.calibrate(&pairs(1, 11, 96, 64)).unwrap();
        run(&m, &a);
        m.kept_outputs()
    };
    assert_eq!(kept(&cfg), kept(&bilinear) + 2);
}

/// Every int8 path, reporting those this CPU lacks.
fn all_paths(test: &str) -> Vec<crate::quant::Path> {
    use crate::quant::Path;
    let (have, lack): (Vec<Path>, Vec<Path>) =
        Path::ALL.into_iter().partition(|p| p.is_available());
    for p in lack {
        crate::quant::kernel::report_skip(&format!(
            "{test}: int8 path {} skipped, this CPU lacks its instructions",
            p.name()
        ));
    }
    have
}

#[test]
fn batch_statistics_norm_in_the_conv_equals_the_f32_route() {
    for path in all_paths("batch_statistics_norm_in_the_conv_equals_the_f32_route") {
        for is3d in [false, true] {
            // One channel (one pixel a lane), 4 and 6 (pixels packed in the lanes, padding
            // lanes), 16 and 20 (16-channel blocks, a partial one).
            for cout in [1, 4, 6, 16, 20] {
                batch_statistics_norm_case(path, is3d, cout);
            }
        }
    }
}

/// A convolution with its batch norm by the output's statistics (`QConv::norm`) against the
/// same convolution writing f32, then `ops::batch_norm_act`, the residual sum and the post
/// activation in f32: equal up to float rounding in f32, within half a step in u8.
fn batch_statistics_norm_case(path: crate::quant::Path, is3d: bool, cout: usize) {
    use crate::ops::batch_norm_act;
    use crate::quant::ops::BatchStatsNorm;
    use std::sync::Arc;
    let dev = Device::Cpu;
    let cin = 5;
    let (x, wt) = if is3d {
        (
            Tensor::rand(-1f32, 2.0, (2, cin, 4, 9, 11), &dev).unwrap(),
            Tensor::randn(0f32, 0.2, (cout, cin, 3, 3, 3), &dev).unwrap(),
        )
    } else {
        (
            Tensor::rand(-1f32, 2.0, (2, cin, 13, 300), &dev).unwrap(),
            Tensor::randn(0f32, 0.2, (cout, cin, 3, 3), &dev).unwrap(),
        )
    };
    let qi = QParams::from_range(-1.0, 2.0);
    let gamma = Tensor::rand(0.5f32, 1.5, cout, &dev).unwrap();
    let beta = Tensor::rand(-0.5f32, 0.5, cout, &dev).unwrap();
    let (act, post) = (Act::Leaky(0.2), Act::Relu);
    let mut plain = qconv(&wt, None, [1, 1, 1], qi, Act::None, OutKind::F32);
    plain.path = path;
    let xq = QAct::quantize(&x, qi).unwrap();
    let y = plain.forward_q(&xq, None).unwrap();
    let normed = batch_norm_act(y.copy().unwrap(), &gamma, &beta, 1e-5, act).unwrap();
    // Residuals: none, f32 channels-first, u8 channels-last.
    let r = Tensor::rand(-1f32, 1.0, y.dims(), &dev).unwrap();
    let qr = QParams::from_range(-1.0, 1.0);
    let rq = QAct::quantize(&r, qr).unwrap();
    let residuals = [
        None,
        Some((Residual::F32(r.clone()), r.clone())),
        Some((Residual::U8(rq.clone()), rq.dequantize().unwrap())),
    ];
    let to_f64 = crate::ops::testutil::values_f64;
    for res in &residuals {
        let want = match res {
            None => normed.clone(),
            Some((_, rf)) => (&normed + rf).unwrap(),
        }
        .relu()
        .unwrap();
        let qo = QParams::from_range(0.0, max_abs(&want));
        for out in [OutKind::F32, OutKind::U8(qo)] {
            let mut conv = qconv(&wt, None, [1, 1, 1], qi, Act::None, out);
            conv.path = path;
            conv.norm = Some(Arc::new(BatchStatsNorm {
                gamma: to_f64(&gamma),
                beta: to_f64(&beta),
                eps: 1e-5,
                act,
                post,
            }));
            let got = conv.forward_q(&xq, res.as_ref().map(|(r, _)| r)).unwrap();
            let (got, tol) = match out {
                OutKind::F32 => (got, 1e-4),
                OutKind::U8(q) => (
                    QAct { t: got, q, c: cout }.dequantize().unwrap(),
                    q.scale * 0.5 + 1e-4,
                ),
                OutKind::F32Cl => unreachable!("not among the cases"),
            };
            let err = max_abs_diff(&got, &want);
            assert!(
                err <= tol,
                "{} {}d {cout} channels, residual {} out {out:?}: err {err} > {tol}",
                path.name(),
                if is3d { 3 } else { 2 },
                res.is_some()
            );
        }
    }
}

#[test]
fn channels_last_f32_output_is_the_channels_first_one_transposed() {
    let dev = Device::Cpu;
    let q_in = QParams::from_range(-1.0, 2.0);
    for path in all_paths("channels_last_f32_output_is_the_channels_first_one_transposed") {
        // The convex upsampling's widths (11 channels from 4, 8, 16), one channel, a u8-padded
        // odd count, a whole vector; widths across tiles and rows' tails.
        for (cin, cout, w) in [
            (4, 11, 150),
            (8, 11, 37),
            (16, 11, 40),
            (8, 1, 140),
            (3, 6, 33),
            (16, 16, 40),
        ] {
            let x = Tensor::rand(-1f32, 2.0, (2, cin, 5, w), &dev).unwrap();
            let wt = Tensor::randn(0f32, 0.2, (cout, cin, 3, 3), &dev).unwrap();
            let b = Tensor::randn(0f32, 0.1, cout, &dev).unwrap();
            let res = Tensor::randn(0f32, 1.0, (2, cout, 5, w), &dev).unwrap();
            for residual in [None, Some(Residual::F32(res))] {
                let run = |out: OutKind| {
                    let mut conv = qconv(&wt, Some(&b), [1, 1, 1], q_in, Act::Leaky(0.2), out);
                    conv.path = path;
                    conv.forward(&x, residual.as_ref()).unwrap()
                };
                let (cf, cl) = (run(OutKind::F32), run(OutKind::F32Cl));
                let ld = crate::quant::kernel::cl_stride(cout);
                let p = path.name();
                assert_eq!(cl.dims(), &[2, 5, w, ld], "{p} {cin}->{cout}");
                let want = cf.permute((0, 2, 3, 1)).unwrap();
                let got = cl.narrow(3, 0, cout).unwrap();
                assert_eq!(bits(&want), bits(&got), "{p} {cin}->{cout} w {w}");
                if ld > cout {
                    // The padding channels hold zeros, as the u8 layout's.
                    let pad = cl.narrow(3, cout, ld - cout).unwrap();
                    assert!(
                        bits(&pad).iter().all(|&v| v == 0),
                        "{p} {cin}->{cout} padding"
                    );
                }
            }
        }
    }
}
