//! The row kernels (`Path::Avx512Rows`, `Path::Avx2Rows`): i32 accumulators bit-identical to
//! the direct definition on wide rows (every tile width and tail of the pixel-packed kernels: 1,
//! 4, 8 and 16+ output channels, strides, dilations, 2-D and 3-D), with weights in -127..=127
//! (what the quantisation makes; both row paths run) and with -128 weights (the AVX2 rows then
//! fall back to their split-kernel tiles, which run the same shapes). The fused epilogue is
//! tested against the scalar path's in `model/src/quant/tests.rs`. A row path the CPU lacks is
//! reported as skipped (one line on stderr), and the same shapes then run on every path the CPU
//! has instead, so that the file tests something on every CPU.

use gousm_model::quant::kernel::{
    ConvShape, PackedWeights, Path, conv_i32, conv_reference_i32, report_skip, uses_rows,
};
use gousm_model::rng::Rng;

/// The paths the wide-row shapes run on: the row paths this CPU has, else every available path.
fn paths() -> Vec<Path> {
    let (have, lack): (Vec<Path>, Vec<Path>) = [Path::Avx2Rows, Path::Avx512Rows]
        .into_iter()
        .partition(|p| p.is_available());
    for p in &lack {
        report_skip(&format!(
            "int8 path {} skipped: this CPU lacks its instructions",
            p.name()
        ));
    }
    if have.is_empty() {
        report_skip(&format!(
            "no row path here; running the wide-row shapes on {:?} instead",
            Path::available()
                .iter()
                .map(|p| p.name())
                .collect::<Vec<_>>()
        ));
        return Path::available();
    }
    have
}

/// Every case with weights in -127..=127 and with -128 weights.
fn check(shape: ConvShape, seed: u64) {
    check_weights(shape, seed, false);
    check_weights(shape, seed, true);
}

fn check_weights(shape: ConvShape, seed: u64, with_min: bool) {
    let mut rng = Rng::new(seed);
    let cp = shape.cin_pad();
    let input: Vec<u8> = (0..shape.input_len())
        .map(|i| {
            if i % cp < shape.cin {
                if rng.bool(0.15) {
                    255
                } else {
                    rng.below(256) as u8
                }
            } else {
                0x5A
            }
        })
        .collect();
    let zp = rng.below(256) as u8;
    let w: Vec<i8> = (0..shape.cout * shape.k())
        .map(|_| {
            if with_min && rng.bool(0.1) {
                -128
            } else {
                (rng.below(255) as i32 - 127) as i8
            }
        })
        .collect();
    let want = conv_reference_i32(&shape, &input, zp, &w);
    let packed = PackedWeights::pack(&w, shape.cout, shape.cin, shape.kernel).unwrap();
    for path in paths() {
        for threads in [1, 2] {
            let got = conv_i32(path, &shape, &input, zp, &packed, threads).unwrap();
            if let Some(i) = (0..want.len()).find(|&i| got[i] != want[i]) {
                panic!(
                    "{} threads {threads}: {shape:?} (rows kernel: {}): first mismatch at m {} n {}: {} vs {}",
                    path.name(),
                    uses_rows(path, &shape, &packed),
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
fn wide_rows_every_packing() {
    let mut seed = 1;
    // (cin, cout): the pixel-packed widths (1, 4, 8 lanes per pixel) and 16+ channels.
    for (cin, cout) in [
        (4, 1),
        (8, 1),
        (16, 1),
        (13, 1),
        (32, 1),
        (64, 1),
        (48, 1),
        (3, 4),
        (4, 4),
        (12, 3),
        (8, 8),
        (4, 8),
        (12, 6),
        (20, 16),
        (16, 12),
        (5, 32),
        (9, 20),
    ] {
        for (w, stride, dil) in [(173, 1, 1), (130, 1, 2), (67, 2, 1), (33, 1, 3), (5, 1, 1)] {
            let pad = dil;
            check(
                ConvShape::conv2d(1, cin, cout, 3, w, 3, stride, pad, dil),
                seed,
            );
            seed += 1;
        }
    }
}

#[test]
fn rows_3d_and_5x5() {
    let cases = [
        ConvShape::conv3d(1, 4, 8, 4, 3, 70, 3, 1, 1, 1),
        ConvShape::conv3d(1, 8, 1, 3, 3, 150, 3, 1, 1, 1),
        ConvShape::conv3d(1, 16, 1, 4, 3, 157, 3, 1, 1, 1),
        ConvShape::conv3d(2, 32, 1, 3, 2, 45, 3, 1, 1, 1),
        ConvShape::conv3d(2, 8, 8, 3, 4, 37, 3, 1, 1, 1),
        ConvShape::conv3d(1, 5, 16, 3, 4, 21, 3, 2, 1, 1),
        ConvShape::conv2d(2, 3, 8, 9, 80, 5, 2, 2, 1),
        ConvShape::conv2d(1, 8, 16, 9, 41, 5, 2, 2, 1),
        ConvShape::conv2d(1, 16, 16, 7, 20, 5, 2, 2, 1),
        ConvShape::conv2d(1, 4, 4, 6, 9, 3, 1, 0, 1),
        ConvShape::conv2d(1, 4, 4, 6, 140, 1, 1, 0, 1),
    ];
    for (i, s) in cases.into_iter().enumerate() {
        check(s, 100 + i as u64);
    }
}
