//! int8 convolution kernels vs f32 on the network's main shapes, side by side in one run.
//!
//! `cargo bench -p gousm-benches --bench quant` (add `-- quick` for fewer repetitions, or
//! `-- SUBSTRING` to run the shapes whose name contains it). Prints a markdown table: for every
//! shape the median time and rate (GOP/s, 1 MAC = 2 ops) of
//! * the int8 kernel (i32 accumulators out) per available SIMD path, 1 and 2 threads,
//! * the full int8 op (`QConv`, u8 in, requantised u8 out, 2 threads),
//! * candle's f32 `matmul` on the same M x K x N (the im2col GEMM of the conv, 2 threads; the
//!   im2col itself not counted), and the project's f32 conv (`gousm_model::ops`, 2 threads),
//!
//! and the ratio int8 (best path, 2 threads) / candle f32 matmul.
//! Peak of the VNNI units: 665 GOP/s per core at 2.6 GHz, 1.33 TOP/s for 2 cores.

use std::time::Instant;

use candle_core::{Device, Tensor};
use gousm_model::ops::{Conv2dCfg, Conv3dCfg};
use gousm_model::quant::kernel::{ConvShape, PackedWeights, Path, conv_i32};
use gousm_model::quant::ops::{Act, OutKind, QAct, QConv, QParams};
use gousm_model::rng::Rng;

struct Case {
    name: &'static str,
    shape: ConvShape,
}

fn cases() -> Vec<Case> {
    let c2 = ConvShape::conv2d;
    let c3 = ConvShape::conv3d;
    vec![
        // paper preset, 1248x384 input
        Case {
            name: "paper res 3x3 32->32 @1/8 48x156",
            shape: c2(1, 32, 32, 48, 156, 3, 1, 1, 1),
        },
        Case {
            name: "paper conv3 5x5/2 32->32 @1/4->1/8",
            shape: c2(1, 32, 32, 96, 312, 5, 2, 2, 1),
        },
        Case {
            name: "paper 3D 3x3x3 32->32 24x48x156",
            shape: c3(1, 32, 32, 24, 48, 156, 3, 1, 1, 1),
        },
        Case {
            name: "paper 3D 3x3x3 32->1 24x48x156",
            shape: c3(1, 32, 1, 24, 48, 156, 3, 1, 1, 1),
        },
        Case {
            name: "paper refine1 atrous d4 32->32 @1/4 96x312",
            shape: c2(1, 32, 32, 96, 312, 3, 1, 4, 4),
        },
        Case {
            name: "paper refine1 conv_in 36->32 @1/4 96x312",
            shape: c2(1, 36, 32, 96, 312, 3, 1, 1, 1),
        },
        Case {
            name: "paper refine3 atrous d2 32->32 @1/1 384x1248",
            shape: c2(1, 32, 32, 384, 1248, 3, 1, 2, 2),
        },
        // edge preset
        Case {
            name: "edge 3D 3x3x3 8->8 24x48x156",
            shape: c3(1, 8, 8, 24, 48, 156, 3, 1, 1, 1),
        },
        Case {
            name: "edge refine1 atrous 16->16 @1/4 96x312",
            shape: c2(1, 16, 16, 96, 312, 3, 1, 2, 2),
        },
        Case {
            name: "edge refine3 atrous 4->4 @1/1 384x1248",
            shape: c2(1, 4, 4, 384, 1248, 3, 1, 2, 2),
        },
    ]
}

fn median_ms(reps: usize, mut f: impl FnMut()) -> f64 {
    f(); // warm-up
    let mut t: Vec<f64> = (0..reps)
        .map(|_| {
            let s = Instant::now();
            f();
            s.elapsed().as_secs_f64() * 1e3
        })
        .collect();
    t.sort_by(|a, b| a.total_cmp(b));
    t[t.len() / 2]
}

fn gops(macs: usize, ms: f64) -> f64 {
    2.0 * macs as f64 / (ms * 1e-3) / 1e9
}

fn main() -> candle_core::Result<()> {
    let args: Vec<String> = std::env::args().skip(1).filter(|a| a != "--bench").collect();
    let quick = args.iter().any(|a| a == "quick");
    let filter: Vec<&String> = args.iter().filter(|a| *a != "quick").collect();
    let reps = if quick { 3 } else { 7 };
    let dev = Device::Cpu;
    let mut rng = Rng::new(1);
    let paths: Vec<Path> = Path::available()
        .into_iter()
        .filter(|p| *p != Path::Scalar)
        .collect();
    println!("int8 kernel benchmark; candle threads: {}", candle_core::utils::get_num_threads());
    let mut head = String::from("| shape | M x K x N | GMAC |");
    for p in &paths {
        head += &format!(" {} 1T | {} 2T |", p.name(), p.name());
    }
    head += " QConv u8->u8 2T | candle f32 matmul 2T | gousm f32 conv 2T | int8/matmul |";
    println!("{head}");
    println!("{}", "|---".repeat(head.matches('|').count() - 1) + "|");
    for case in cases() {
        if !filter.is_empty() && !filter.iter().any(|f| case.name.contains(f.as_str())) {
            continue;
        }
        let s = case.shape;
        let (m, k, n) = (s.m(), s.k(), s.cout);
        let macs = s.macs();
        let input: Vec<u8> = (0..s.input_len()).map(|_| rng.below(256) as u8).collect();
        let w: Vec<i8> = (0..n * k).map(|_| (rng.below(255) as i32 - 127) as i8).collect();
        let packed = PackedWeights::pack(&w, n, s.cin, s.kernel).map_err(candle_core::Error::msg)?;
        let mut row = format!("| {} | {m} x {k} x {n} | {:.2} |", case.name, macs as f64 / 1e9);
        let mut best2 = f64::INFINITY;
        for &p in &paths {
            for threads in [1, 2] {
                let ms = median_ms(reps, || {
                    std::hint::black_box(conv_i32(p, &s, &input, 77, &packed, threads).unwrap());
                });
                if threads == 2 {
                    best2 = best2.min(ms);
                }
                row += &format!(" {ms:.2} ms {:.0} |", gops(macs, ms));
            }
        }
        // The candle op, u8 -> u8, best path, 2 threads.
        let is3d = s.input[0] > 1 || s.kernel[0] > 1;
        let wdims: Vec<usize> = if is3d {
            vec![n, s.cin, s.kernel[0], s.kernel[1], s.kernel[2]]
        } else {
            vec![n, s.cin, s.kernel[1], s.kernel[2]]
        };
        let wf = Tensor::randn(0f32, 0.05, wdims, &dev)?;
        let q = QParams::from_range(-1.0, 3.0);
        let mut conv = QConv::from_f32(
            &wf,
            None,
            s.stride[1],
            s.pad[1],
            s.dilation[1],
            q,
            Act::Leaky(0.2),
            OutKind::U8(q),
        )?;
        conv.threads = 2;
        let xshape: Vec<usize> = if is3d {
            vec![1, s.cin, s.input[0], s.input[1], s.input[2]]
        } else {
            vec![1, s.cin, s.input[1], s.input[2]]
        };
        let xf = Tensor::rand(-1f32, 3.0, xshape, &dev)?;
        let xq = QAct::quantize(&xf, q)?;
        let ms = median_ms(reps, || {
            std::hint::black_box(conv.forward(&xq.t, None).unwrap());
        });
        row += &format!(" {ms:.2} ms {:.0} |", gops(macs, ms));
        // candle f32 matmul on the im2col GEMM shape.
        let a = Tensor::randn(0f32, 1.0, (m, k), &dev)?;
        let b = Tensor::randn(0f32, 1.0, (k, n), &dev)?;
        let mm = median_ms(reps.min(5), || {
            std::hint::black_box(a.matmul(&b).unwrap());
        });
        drop(a);
        row += &format!(" {mm:.2} ms {:.0} |", gops(macs, mm));
        // The project's f32 conv.
        let ms_f32 = median_ms(reps.min(5), || {
            let y = if is3d {
                let cfg = Conv3dCfg {
                    stride: s.stride,
                    padding: s.pad,
                    dilation: s.dilation,
                };
                gousm_model::ops::conv3d(&xf, &wf, None, cfg)
            } else {
                let cfg = Conv2dCfg {
                    stride: (s.stride[1], s.stride[2]),
                    padding: (s.pad[1], s.pad[2]),
                    dilation: (s.dilation[1], s.dilation[2]),
                };
                gousm_model::ops::conv2d(&xf, &wf, None, cfg)
            };
            std::hint::black_box(y.unwrap());
        });
        row += &format!(" {ms_f32:.2} ms {:.0} |", gops(macs, ms_f32));
        row += &format!(" {:.1}x |", mm / best2);
        println!("{row}");
    }
    Ok(())
}
