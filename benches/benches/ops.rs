//! Per-op throughput of the network's convolutions (model::ops), side by side with candle's
//! `conv2d` and with the bare candle matmul of the same im2col shape, forward and backward.
//! Criterion's "elem/s" column is FLOP/s (2 x MACs per iteration).
//!
//! `cargo bench -p gousm-benches --bench ops` (RAYON_NUM_THREADS unset = all cores). The first
//! line printed names the CPU, the SIMD found and the f32 path; `GOUSM_F32_PATH=avx2` (or
//! `avx512`, `portable`, `im2col`) forces the project's path (candle's matmul keeps its own).
//! Shapes: the 1/8 residual conv of `paper` (3x3 32->32 at 156x48, the target shape) and
//! of `edge` (16->16), edge's conv1 (5x5/2 3->8 at 1248x384), edge's full-resolution refinement
//! (3x3 4->4 at 1248x384), a 3D aggregation layer of each preset (3x3x3 at 24x48x156).
//! Group `convex`: a refinement stage's convex upsampling for inference
//! (`ops::convex_refine_infer`) at each refinement stage's resolution of 1248x384 (the fine
//! size given; "elem/s" = fine pixels per second), its output channels-first and channels-last
//! (12 values a pixel, as an int8 conv writes it), on the path `GOUSM_F32_PATH` selects.

use candle_core::{DType, Device, Tensor, Var};
use criterion::{BenchmarkId, Criterion, Throughput, criterion_group};
use gousm_model::ops::{self, Conv2dCfg, Conv3dCfg};
use std::time::Duration;

fn t(shape: &[usize]) -> Tensor {
    Tensor::randn(0f32, 1.0, shape, &Device::Cpu).unwrap()
}

struct Case2 {
    name: &'static str,
    c: usize,
    co: usize,
    h: usize,
    w: usize,
    k: usize,
    stride: usize,
}

fn conv2d_cases(cr: &mut Criterion) {
    let cases = [
        Case2 {
            name: "3x3_32-32_156x48",
            c: 32,
            co: 32,
            h: 48,
            w: 156,
            k: 3,
            stride: 1,
        },
        Case2 {
            name: "3x3_16-16_156x48",
            c: 16,
            co: 16,
            h: 48,
            w: 156,
            k: 3,
            stride: 1,
        },
        Case2 {
            name: "5x5s2_3-8_1248x384",
            c: 3,
            co: 8,
            h: 384,
            w: 1248,
            k: 5,
            stride: 2,
        },
        Case2 {
            name: "3x3_4-4_1248x384",
            c: 4,
            co: 4,
            h: 384,
            w: 1248,
            k: 3,
            stride: 1,
        },
    ];
    let mut g = cr.benchmark_group("conv2d");
    g.sample_size(10)
        .warm_up_time(Duration::from_millis(500))
        .measurement_time(Duration::from_secs(2));
    for cs in &cases {
        let cfg = Conv2dCfg::same(cs.k, cs.stride, 1);
        let x = t(&[1, cs.c, cs.h, cs.w]);
        let w = t(&[cs.co, cs.c, cs.k, cs.k]);
        let (oh, ow) = (cs.h.div_ceil(cs.stride), cs.w.div_ceil(cs.stride));
        let macs = (cs.co * cs.c * cs.k * cs.k * oh * ow) as u64;
        g.throughput(Throughput::Elements(2 * macs));
        g.bench_function(BenchmarkId::new("ours_fwd", cs.name), |b| {
            b.iter(|| ops::conv2d(&x, &w, None, cfg).unwrap())
        });
        g.bench_function(BenchmarkId::new("candle_fwd", cs.name), |b| {
            b.iter(|| x.conv2d(&w, cfg.padding.0, cs.stride, 1, 1).unwrap())
        });
        // The bare product of the im2col shape: (oh*ow x c*k*k) x (c*k*k x co).
        let a = t(&[oh * ow, cs.c * cs.k * cs.k]);
        let bm = t(&[cs.c * cs.k * cs.k, cs.co]);
        g.bench_function(BenchmarkId::new("matmul_im2col_shape", cs.name), |b| {
            b.iter(|| a.matmul(&bm).unwrap())
        });
        // Forward + backward (x and w gradients): throughput counted as 3x the forward.
        g.throughput(Throughput::Elements(6 * macs));
        let xv = Var::from_tensor(&x).unwrap();
        let wv = Var::from_tensor(&w).unwrap();
        g.bench_function(BenchmarkId::new("ours_fwd_bwd", cs.name), |b| {
            b.iter(|| {
                let y = ops::conv2d(xv.as_tensor(), wv.as_tensor(), None, cfg).unwrap();
                y.sum_all().unwrap().backward().unwrap()
            })
        });
        // candle's conv2d backward fails when H and W leave different remainders at stride 2.
        let candle_bwd_ok = cs.stride == 1 || cs.h % cs.stride == cs.w % cs.stride;
        if candle_bwd_ok {
            g.bench_function(BenchmarkId::new("candle_fwd_bwd", cs.name), |b| {
                b.iter(|| {
                    let y = xv
                        .as_tensor()
                        .conv2d(wv.as_tensor(), cfg.padding.0, cs.stride, 1, 1)
                        .unwrap();
                    y.sum_all().unwrap().backward().unwrap()
                })
            });
        }
    }
    g.finish();
}

fn conv3d_cases(cr: &mut Criterion) {
    let mut g = cr.benchmark_group("conv3d");
    g.sample_size(10)
        .warm_up_time(Duration::from_millis(500))
        .measurement_time(Duration::from_secs(3));
    for (name, c, co) in [
        ("3x3x3_8-8_24x48x156", 8, 8),
        ("3x3x3_32-32_24x48x156", 32, 32),
    ] {
        let (d, h, w) = (24, 48, 156);
        let x = t(&[1, c, d, h, w]);
        let wt = t(&[co, c, 3, 3, 3]);
        let macs = (co * c * 27 * d * h * w) as u64;
        g.throughput(Throughput::Elements(2 * macs));
        g.bench_function(BenchmarkId::new("ours_fwd", name), |b| {
            b.iter(|| ops::conv3d(&x, &wt, None, Conv3dCfg::same(3)).unwrap())
        });
        let a = t(&[d * h * w, c * 27]);
        let bm = t(&[c * 27, co]);
        g.bench_function(BenchmarkId::new("matmul_im2col_shape", name), |b| {
            b.iter(|| a.matmul(&bm).unwrap())
        });
        if c <= 8 {
            g.throughput(Throughput::Elements(6 * macs));
            let xv = Var::from_tensor(&x).unwrap();
            g.bench_function(BenchmarkId::new("ours_fwd_bwd", name), |b| {
                b.iter(|| {
                    let y = ops::conv3d(xv.as_tensor(), &wt, None, Conv3dCfg::same(3)).unwrap();
                    y.sum_all().unwrap().backward().unwrap()
                })
            });
        }
    }
    g.finish();
    let _ = DType::F32;
}

fn convex_cases(cr: &mut Criterion) {
    let mut g = cr.benchmark_group("convex");
    g.sample_size(20)
        .warm_up_time(Duration::from_millis(500))
        .measurement_time(Duration::from_secs(3));
    for (h, w) in [(96, 312), (192, 624), (384, 1248)] {
        let coarse = t(&[1, 1, h / 2, w / 2]).affine(10.0, 30.0).unwrap();
        let up = ops::resize_bilinear(&coarse, h, w).unwrap();
        let out = t(&[1, ops::CONVEX_CHANNELS, h, w]);
        g.throughput(Throughput::Elements((h * w) as u64));
        g.bench_function(BenchmarkId::new("infer", format!("{w}x{h}")), |b| {
            b.iter(|| ops::convex_refine_infer(&up, &coarse, &out).unwrap())
        });
        // The layout an int8 conv writes: 12 values a pixel.
        let pad = Tensor::zeros((1, 1, h, w), DType::F32, &Device::Cpu).unwrap();
        let last = Tensor::cat(&[&out, &pad], 1)
            .unwrap()
            .permute((0, 2, 3, 1))
            .unwrap()
            .contiguous()
            .unwrap();
        g.bench_function(
            BenchmarkId::new("infer_channels_last", format!("{w}x{h}")),
            |b| b.iter(|| ops::convex_refine_infer_channels_last(&up, &coarse, &last).unwrap()),
        );
    }
    g.finish();
}

criterion_group!(benches, conv2d_cases, conv3d_cases, convex_cases);

fn main() {
    println!("{}", gousm_benches::where_run());
    benches();
    Criterion::default().configure_from_args().final_summary();
}
