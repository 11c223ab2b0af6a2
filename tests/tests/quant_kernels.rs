//! int8 kernels: every SIMD path available on this CPU, and the scalar path always, give i32
//! accumulators bit-identical to the direct definition, on random shapes with odd sizes and
//! borders (channels not a multiple of 4, output channels not a multiple of 16, padding,
//! stride, dilation, 2-D and 3-D), each with weights in -127..=127 (what the weight quantisation
//! produces; the AVX2 sign kernel) and with -128 among them (the AVX2 split kernel). A path this
//! CPU lacks is named as skipped on stderr.

use gousm_model::quant::kernel::{
    ConvShape, PackedWeights, Path, conv_i32, conv_reference_i32, report_skip, round_up4,
};
use gousm_model::rng::Rng;

/// Input, zero point and weights; `with_min`: some weights are -128, else all in -127..=127.
fn random_case(rng: &mut Rng, shape: &ConvShape, with_min: bool) -> (Vec<u8>, u8, Vec<i8>) {
    let cp = shape.cin_pad();
    let mut input = vec![0u8; shape.input_len()];
    for (i, v) in input.iter_mut().enumerate() {
        // Padding channels get garbage: their weights are zero, so they must not matter.
        *v = if i % cp < shape.cin {
            rng.below(256) as u8
        } else {
            0xA5
        };
    }
    // Extreme values often, to exercise the AVX2 saturation split.
    for v in input.iter_mut().step_by(7) {
        *v = 255;
    }
    let zp = rng.below(256) as u8;
    let n = shape.cout * shape.k();
    let mut w: Vec<i8> = (0..n)
        .map(|_| (rng.below(255) as i32 - 127) as i8)
        .collect();
    let lo = if with_min { -128 } else { -127 };
    for v in w.iter_mut().step_by(5) {
        *v = if rng.bool(0.5) { 127 } else { lo };
    }
    (input, zp, w)
}

/// The paths this CPU has; one stderr line per path it lacks.
fn paths() -> Vec<Path> {
    // One line per skipped path for the whole test binary, not one per case.
    static REPORTED: std::sync::Once = std::sync::Once::new();
    REPORTED.call_once(|| {
        for p in Path::ALL {
            if !p.is_available() {
                report_skip(&format!(
                    "int8 path {} skipped: not supported by this CPU",
                    p.name()
                ));
            }
        }
    });
    let paths = Path::available();
    assert!(paths.contains(&Path::Scalar));
    paths
}

fn check(shape: ConvShape, seed: u64) {
    for with_min in [false, true] {
        check_weights(shape, seed, with_min);
    }
}

fn check_weights(shape: ConvShape, seed: u64, with_min: bool) {
    let mut rng = Rng::new(seed);
    let (input, zp, w) = random_case(&mut rng, &shape, with_min);
    let want = conv_reference_i32(&shape, &input, zp, &w);
    let packed = PackedWeights::pack(&w, shape.cout, shape.cin, shape.kernel).unwrap();
    assert_eq!(packed.has_min, w.contains(&-128));
    for path in paths() {
        for threads in [1, 2] {
            let got = conv_i32(path, &shape, &input, zp, &packed, threads).unwrap();
            assert_eq!(got.len(), want.len());
            if let Some(i) = (0..want.len()).find(|&i| got[i] != want[i]) {
                panic!(
                    "{} threads {threads} weights with -128 {with_min}: {shape:?}: first mismatch \
                     at m {} n {}: {} vs {}",
                    path.name(),
                    i / shape.cout,
                    i % shape.cout,
                    got[i],
                    want[i]
                );
            }
        }
    }
}

#[test]
fn paths_reported() {
    let paths = paths();
    let best = Path::best();
    eprintln!(
        "available int8 paths: {:?}; best {}",
        paths.iter().map(|p| p.name()).collect::<Vec<_>>(),
        best.name()
    );
    assert!(
        paths.contains(&best),
        "best path {} not available",
        best.name()
    );
    // A forced path the CPU has must be the one chosen; otherwise the widest one.
    let forced = std::env::var("GOUSM_QUANT_PATH")
        .ok()
        .and_then(|s| Path::parse(&s))
        .filter(|p| p.is_available());
    assert_eq!(best, forced.unwrap_or(*paths.last().unwrap()));
    for p in Path::ALL {
        assert_eq!(Path::parse(p.name()), Some(p));
    }
    // Detection agrees with the CPU's flags.
    #[cfg(target_arch = "x86_64")]
    assert_eq!(
        Path::Avx2.is_available(),
        std::arch::is_x86_feature_detected!("avx2")
    );
    // Every path reported available runs and is exact on a small conv (with the sign and the
    // split weights).
    let shape = ConvShape::conv2d(1, 5, 19, 6, 7, 3, 1, 1, 1);
    for with_min in [false, true] {
        let mut rng = Rng::new(5);
        let (input, zp, w) = random_case(&mut rng, &shape, with_min);
        let want = conv_reference_i32(&shape, &input, zp, &w);
        let packed = PackedWeights::pack(&w, shape.cout, shape.cin, shape.kernel).unwrap();
        for &p in &paths {
            let got = conv_i32(p, &shape, &input, zp, &packed, 1).unwrap();
            assert_eq!(got, want, "{} weights with -128 {with_min}", p.name());
        }
    }
    // A path the CPU lacks is refused, not run.
    for p in Path::ALL.into_iter().filter(|p| !p.is_available()) {
        let packed = PackedWeights::pack(&[1; 5 * 19 * 9], 19, 5, shape.kernel).unwrap();
        let input = vec![0u8; shape.input_len()];
        assert!(conv_i32(p, &shape, &input, 0, &packed, 1).is_err());
    }
}

#[test]
fn gemm_1x1_odd_k_and_n() {
    // 1x1 conv = GEMM: K = cin not a multiple of 4, N not a multiple of 16.
    for (i, (cin, cout, h, w)) in [(1, 1, 1, 1), (3, 5, 3, 7), (7, 17, 5, 9), (13, 33, 2, 11)]
        .into_iter()
        .enumerate()
    {
        check(
            ConvShape::conv2d(1, cin, cout, h, w, 1, 1, 0, 1),
            100 + i as u64,
        );
    }
}

#[test]
fn conv2d_padding_stride_dilation() {
    let cases = [
        // batch, cin, cout, h, w, k, stride, pad, dilation
        (1, 32, 32, 6, 11, 3, 1, 1, 1),
        (2, 3, 32, 9, 8, 5, 2, 2, 1),
        (1, 65, 32, 5, 7, 3, 1, 1, 1),
        (1, 32, 1, 7, 9, 3, 1, 1, 1),
        (1, 6, 20, 13, 10, 3, 1, 4, 4),
        (1, 5, 18, 12, 12, 3, 1, 8, 8),
        (1, 9, 31, 10, 9, 3, 2, 2, 2),
        (1, 2, 3, 4, 3, 3, 3, 0, 1),
    ];
    for (i, (b, ci, co, h, w, k, s, p, d)) in cases.into_iter().enumerate() {
        check(
            ConvShape::conv2d(b, ci, co, h, w, k, s, p, d),
            200 + i as u64,
        );
    }
}

#[test]
fn conv3d_borders() {
    let cases = [
        // batch, cin, cout, d, h, w, k, stride, pad, dilation
        (1, 32, 32, 4, 5, 9, 3, 1, 1, 1),
        (1, 8, 1, 3, 4, 6, 3, 1, 1, 1),
        (2, 5, 17, 5, 4, 7, 3, 2, 1, 1),
        (1, 4, 16, 6, 5, 5, 3, 1, 2, 2),
    ];
    for (i, (b, ci, co, dd, h, w, k, s, p, dl)) in cases.into_iter().enumerate() {
        check(
            ConvShape::conv3d(b, ci, co, dd, h, w, k, s, p, dl),
            300 + i as u64,
        );
    }
}

#[test]
fn random_shapes() {
    let mut rng = Rng::new(42);
    for i in 0..24 {
        let is3d = rng.bool(0.3);
        let k = [1, 2, 3, 5][rng.below(4)];
        let dil = 1 + rng.below(3);
        let stride = 1 + rng.below(2);
        let pad = rng.below(3) * dil;
        let span = dil * (k - 1) + 1;
        let cin = 1 + rng.below(20);
        let cout = 1 + rng.below(40);
        let h = span.saturating_sub(2 * pad).max(1) + rng.below(6);
        let w = span.saturating_sub(2 * pad).max(1) + rng.below(9);
        let shape = if is3d {
            let k3 = k.min(3);
            let span3 = dil * (k3 - 1) + 1;
            let d = span3.saturating_sub(2 * pad).max(1) + rng.below(3);
            let hh = span3.saturating_sub(2 * pad).max(1) + rng.below(4);
            let ww = span3.saturating_sub(2 * pad).max(1) + rng.below(5);
            ConvShape::conv3d(1, cin, cout, d, hh, ww, k3, stride, pad, dil)
        } else {
            ConvShape::conv2d(1 + rng.below(2), cin, cout, h, w, k, stride, pad, dil)
        };
        shape.validate().unwrap();
        check(shape, 1000 + i);
    }
}

#[test]
fn packing_rejects_wrong_length() {
    assert!(PackedWeights::pack(&[0i8; 10], 2, 3, [1, 1, 1]).is_err());
    assert_eq!(round_up4(5), 8);
}

#[test]
fn multi_thread_large_m_matches_single() {
    // Enough tiles for the 2-thread split to engage (>= 128 tiles).
    let shape = ConvShape::conv2d(1, 32, 32, 24, 60, 3, 1, 1, 1);
    let mut rng = Rng::new(9);
    let (input, zp, w) = random_case(&mut rng, &shape, false);
    let packed = PackedWeights::pack(&w, 32, 32, shape.kernel).unwrap();
    let p = Path::best();
    let a = conv_i32(p, &shape, &input, zp, &packed, 1).unwrap();
    let b = conv_i32(p, &shape, &input, zp, &packed, 2).unwrap();
    assert_eq!(a, b);
    let s = conv_i32(Path::Scalar, &shape, &input, zp, &packed, 2).unwrap();
    assert_eq!(a, s);
}
