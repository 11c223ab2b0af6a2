//! int8 convolution kernels vs f32 on the network's main shapes, side by side in one run.
//!
//! `cargo bench -p gousm-benches --bench quant` (add `-- quick` for fewer repetitions, or
//! `-- SUBSTRING` to run the shapes whose name contains it). Prints a markdown table: for every
//! shape the median time and rate (GOP/s, 1 MAC = 2 ops) of
//! * the int8 kernel (i32 accumulators out) per available SIMD path, 1 and 2 threads (AVX2: the
//!   sign kernel, weights in -127..=127; and its split kernel, taken when a weight is -128),
//! * the full int8 op (`QConv`, u8 in, requantised u8 out, 2 threads),
//! * candle's f32 `matmul` on the same M x K x N (the im2col GEMM of the conv, 2 threads; the
//!   im2col itself not counted), and the project's f32 conv (`gousm_model::ops`, 2 threads),
//!
//! and the ratio int8 (best path, 2 threads) / candle f32 matmul.
//! Peak of the VNNI units: 665 GOP/s per core at 2.6 GHz, 1.33 TOP/s for 2 cores.
//!
//! `cargo bench -p gousm-benches --bench quant -- forward [edge|wide|paper|tiny] [quick]`: the whole network
//! at 1248x384 (`GOUSM_BENCH_SIZE=WxH` for another size; the header gives the preset's MACs), f32 (`Gousm::forward`) vs int8 (`QuantGousm::forward`), all 4 stages, p50 latency,
//! and accuracy on held-out synthetic pairs (D1 / EPE, all / noc / occ) of both and of int8 against
//! f32. Weights: `GOUSM_WEIGHTS=W.safetensors` (its network, a preset or not, in place of the named presets) if set, else random (seed 7).
//! Add `profile` for the per-layer f32 / int8 table, `sensitivity` for the int8 accuracy with
//! one layer at a time kept in f32, `tuned-malloc` to call `quant::tune_allocator` first.
//!
//! `GOUSM_WEIGHTS=A.safetensors GOUSM_WEIGHTS_VS=B.safetensors cargo bench -p gousm-benches
//! --bench quant -- forward vs`: the int8 forward (all stages) of two networks alternated pass
//! by pass in one process (`GOUSM_VS_PAIRS` pairs, default 40, the order swapped every pair),
//! with medians, p90s and the median of the per-pair ratios B / A: a comparison that a shared,
//! noisy machine moves far less than two separate runs.
//!
//! The first line printed names the CPU, the SIMD found and the paths used;
//! `GOUSM_QUANT_PATH=avx2|avx2-rows|avx-vnni|avx512-vnni|avx512-rows|scalar` forces the int8 path of the
//! network (`QConv`) and `GOUSM_F32_PATH=avx512|avx2|portable|im2col` the f32 one, so that an
//! AVX-512 machine measures its AVX2 paths too (candle's matmul keeps its own kernels).

use std::time::Instant;

use candle_core::{Device, Tensor};
use gousm_model::ops::{Conv2dCfg, Conv3dCfg};
use gousm_model::quant::kernel::{ConvShape, PackedWeights, Path, conv_i32};
use gousm_model::quant::ops::{Act, OutKind, QAct, QConv, QParams, QuantizedWeights};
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
        // wide-sgm presets (the default's network): the 3-D output layer
        Case {
            name: "wide 3D 3x3x3 16->1 24x48x156",
            shape: c3(1, 16, 1, 24, 48, 156, 3, 1, 1, 1),
        },
        // edge preset
        Case {
            name: "edge conv1 5x5/2 3->8 2x384x1248",
            shape: c2(2, 3, 8, 384, 1248, 5, 2, 2, 1),
        },
        Case {
            name: "edge 3D 3x3x3 4->8 24x48x156",
            shape: c3(1, 4, 8, 24, 48, 156, 3, 1, 1, 1),
        },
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
    let args: Vec<String> = std::env::args()
        .skip(1)
        .filter(|a| a != "--bench")
        .collect();
    println!("{}", gousm_benches::where_run());
    if args.iter().any(|a| a == "forward") {
        let run = if args.iter().any(|a| a == "vs") {
            forward_vs()
        } else {
            forward(&args)
        };
        return run.map_err(|e| candle_core::Error::Msg(e.to_string()));
    }
    let quick = args.iter().any(|a| a == "quick");
    let filter: Vec<&String> = args.iter().filter(|a| *a != "quick").collect();
    let reps = if quick { 3 } else { 7 };
    let dev = Device::Cpu;
    let mut rng = Rng::new(1);
    let paths: Vec<Path> = Path::available()
        .into_iter()
        .filter(|p| *p != Path::Scalar)
        .collect();
    println!(
        "int8 kernel benchmark; candle threads: {}",
        candle_core::utils::get_num_threads()
    );
    let mut head = String::from("| shape | M x K x N | GMAC |");
    for p in &paths {
        head += &format!(" {} 1T | {} 2T |", p.name(), p.name());
    }
    if Path::Avx2.is_available() {
        head += " avx2 split kernel 2T |";
    }
    head += " QConv u8->u8 2T | QConv f32->u8 2T | candle f32 matmul 2T | gousm f32 conv 2T | int8/matmul | QConv/matmul |";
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
        let w: Vec<i8> = (0..n * k)
            .map(|_| (rng.below(255) as i32 - 127) as i8)
            .collect();
        let packed =
            PackedWeights::pack(&w, n, s.cin, s.kernel).map_err(candle_core::Error::msg)?;
        let mut row = format!(
            "| {} | {m} x {k} x {n} | {:.2} |",
            case.name,
            macs as f64 / 1e9
        );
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
        // The AVX2 split kernel (weights with -128), for the sign kernel's gain.
        if Path::Avx2.is_available() {
            let mut wm = w.clone();
            wm[0] = -128;
            let pm =
                PackedWeights::pack(&wm, n, s.cin, s.kernel).map_err(candle_core::Error::msg)?;
            let ms = median_ms(reps, || {
                std::hint::black_box(conv_i32(Path::Avx2, &s, &input, 77, &pm, 2).unwrap());
            });
            row += &format!(" {ms:.2} ms {:.0} |", gops(macs, ms));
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
        let mut conv = QConv::new(
            QuantizedWeights::from_f32(&wf, None)?,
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
        // The same op on an f32 input (quantised inside, as the first layers' inputs).
        let ms_fq = if std::env::var("QPARTS").is_ok() {
            use gousm_model::quant::ops::Part;
            let parts = [Part::F32 {
                t: &xf,
                mul: 1.0,
                add: 0.0,
            }];
            median_ms(reps, || {
                std::hint::black_box(conv.forward_parts(&parts, true, conv.out).unwrap());
            })
        } else {
            median_ms(reps, || {
                std::hint::black_box(conv.forward(&xf, None).unwrap());
            })
        };
        row += &format!(" {ms_fq:.2} ms {:.0} |", gops(macs, ms_fq));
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
        row += &format!(" {:.1}x | {:.1}x |", mm / best2, mm / ms);
        println!("{row}");
    }
    Ok(())
}

/// The `forward vs` comparison of the module doc.
fn forward_vs() -> Result<(), Box<dyn std::error::Error>> {
    use gousm_model::net;
    use gousm_model::quant::calib::{self, CALIB_SEED};
    let var = |k: &str| std::env::var(k).map_err(|_| format!("forward vs needs {k}"));
    let paths = [var("GOUSM_WEIGHTS")?, var("GOUSM_WEIGHTS_VS")?];
    let n: usize = std::env::var("GOUSM_VS_PAIRS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(40);
    let (w, h) = (1248, 384);
    let dev = Device::Cpu;
    let mut nets = Vec::new();
    for p in &paths {
        let p = std::path::Path::new(p);
        let cfg = net::load_config(&net::config_path(p))?;
        let (_, vm) = net::load_weights(p, &cfg, &dev)?;
        nets.push((calib::quantize_net(&cfg, &vm, 2, w, h)?, cfg.max_disp));
    }
    let pairs = calib::synthetic_pairs(1, w, h, nets[0].1 as f32, CALIB_SEED + 999)?;
    let (l, r) = &pairs[0];
    let time = |k: usize| -> Result<f64, Box<dyn std::error::Error>> {
        let t0 = Instant::now();
        std::hint::black_box(nets[k].0.forward(l, r, 3)?);
        Ok(t0.elapsed().as_secs_f64() * 1e3)
    };
    for k in [0, 1, 0, 1] {
        time(k)?;
    }
    let (mut ta, mut tb, mut ratio) = (Vec::new(), Vec::new(), Vec::new());
    for i in 0..n {
        let (a, b) = if i % 2 == 0 {
            let a = time(0)?;
            (a, time(1)?)
        } else {
            let b = time(1)?;
            (time(0)?, b)
        };
        ta.push(a);
        tb.push(b);
        ratio.push(b / a);
    }
    let q = |v: &mut Vec<f64>, f: f64| {
        v.sort_by(f64::total_cmp);
        v[((v.len() - 1) as f64 * f).round() as usize]
    };
    println!("## int8 forward, all stages, {w}x{h}, {n} alternated pairs");
    println!("| weights | p50 | p90 |");
    println!("|---|---|---|");
    for (p, t) in paths.iter().zip([&mut ta, &mut tb]) {
        println!("| {p} | {:.1} ms | {:.1} ms |", q(t, 0.5), q(t, 0.9));
    }
    println!(
        "| B / A, per pair | median {:.3} | p10 {:.3}, p90 {:.3} |",
        q(&mut ratio, 0.5),
        q(&mut ratio, 0.1),
        q(&mut ratio, 0.9)
    );
    Ok(())
}

fn forward(args: &[String]) -> Result<(), Box<dyn std::error::Error>> {
    use gousm_model::metrics::Evaluator;
    use gousm_model::net::{self, GousmConfig, tensor_to_disparity};
    use gousm_model::quant::calib::{self, CALIB_SEED};
    use gousm_model::synth::{SynthConfig, render_pair};
    let quick = args.iter().any(|a| a == "quick");
    if args.iter().any(|a| a == "tuned-malloc") {
        println!(
            "allocator tuned (gousm_model::quant::tune_allocator): {}",
            gousm_model::quant::tune_allocator()
        );
    }
    // The presets named on the command line, else edge and paper (the default `wide` and
    // `tiny` when named).
    let named: Vec<&str> = GousmConfig::PRESETS
        .into_iter()
        .filter(|p| args.iter().any(|a| a == p))
        .collect();
    // With GOUSM_WEIGHTS, the network of those weights (whatever its name: a preset or a
    // network JSON of its own).
    let weights_net = match std::env::var("GOUSM_WEIGHTS") {
        Ok(p) => Some(net::load_config(&net::config_path(std::path::Path::new(&p)))?.name),
        Err(_) => None,
    };
    let presets: Vec<&str> = match &weights_net {
        Some(name) => vec![name.as_str()],
        None if named.is_empty() => vec!["edge", "paper"],
        None => named,
    };
    // GOUSM_BENCH_SIZE=WxH: another frame size (default the 1248x384 rig).
    let (w, h) = std::env::var("GOUSM_BENCH_SIZE")
        .ok()
        .and_then(|s| {
            let (a, b) = s.split_once('x')?;
            Some((a.parse().ok()?, b.parse().ok()?))
        })
        .unwrap_or((1248, 384));
    let (n_calib, mut n_eval) = if quick { (2, 2) } else { (4, 4) };
    // GOUSM_EVAL_PAIRS: more held-out pairs for the accuracy comparison.
    if let Some(n) = std::env::var("GOUSM_EVAL_PAIRS")
        .ok()
        .and_then(|s| s.parse().ok())
    {
        n_eval = n;
    }
    let dev = Device::Cpu;
    for preset in presets {
        let (cfg, net, vm, src) = match std::env::var("GOUSM_WEIGHTS") {
            Ok(p) => {
                let p = std::path::PathBuf::from(p);
                let cfg = net::load_config(&net::config_path(&p))?;
                let (n, vm) = net::load_weights(&p, &cfg, &dev)?;
                (cfg, n, vm, p.display().to_string())
            }
            Err(_) => {
                let cfg = GousmConfig::preset(preset).ok_or("unknown preset")?;
                let (n, vm) = net::build(&cfg, 7, &dev)?;
                (
                    cfg,
                    n,
                    vm,
                    "random weights (seed 7), no trained weights".to_string(),
                )
            }
        };
        let t0 = Instant::now();
        #[allow(unused_mut)]
        let mut q = calib::quantize_net(&cfg, &vm, n_calib, w, h)?;
        let t_cal = t0.elapsed().as_secs_f64();
        if args.iter().any(|a| a == "sensitivity") {
            // Accuracy of int8 with one layer at a time kept in f32 (held-out pairs).
            let scfg = SynthConfig {
                width: w,
                height: h,
                max_disp: cfg.max_disp as f32,
                ..SynthConfig::default()
            };
            let samples: Vec<_> = (0..n_eval)
                .map(|i| render_pair(&scfg, 0xE7A1_0000 + i as u64))
                .collect();
            let mut inputs = Vec::new();
            let mut ef = Evaluator::default();
            for s in &samples {
                let lt = net::rgb_to_tensor(&s.left, &dev)?;
                let rt = net::rgb_to_tensor(&s.right, &dev)?;
                let pf = tensor_to_disparity(&net.forward(&lt, &rt, 3, false)?[3])?;
                ef.add(
                    &pf,
                    &s.disparity,
                    &s.occlusion,
                    Some((s.focal_px, s.baseline_m)),
                )?;
                inputs.push((lt, rt));
            }
            let rf = ef.report();
            println!("## {preset} sensitivity ({src}), {n_eval} held-out pairs, int8 - f32");
            println!("| kept in f32 | D1 all | D1 noc | D1 occ | EPE all | EPE noc | EPE occ |");
            println!("|---|---|---|---|---|---|---|");
            let names: Vec<String> = q.ranges().into_iter().map(|r| r.0).collect();
            let mut sets: Vec<Vec<String>> = vec![Vec::new()];
            sets.extend(names.iter().map(|n| vec![n.clone()]));
            if let Ok(extra) = std::env::var("GOUSM_F32_LAYERS") {
                sets.push(extra.split(',').map(str::to_string).collect());
            }
            for set in sets {
                let refs: Vec<&str> = set.iter().map(String::as_str).collect();
                q.set_f32_layers(&refs)?;
                let mut ei = Evaluator::default();
                for (s, (lt, rt)) in samples.iter().zip(&inputs) {
                    let pi = tensor_to_disparity(&q.forward(lt, rt, 3)?[3])?;
                    ei.add(
                        &pi,
                        &s.disparity,
                        &s.occlusion,
                        Some((s.focal_px, s.baseline_m)),
                    )?;
                }
                let ri = ei.report();
                let label = if set.is_empty() {
                    "none".to_string()
                } else {
                    set.join(",")
                };
                println!("{}", delta_row(&label, &ri, &rf));
            }
            continue;
        }
        let pairs = calib::synthetic_pairs(1, w, h, cfg.max_disp as f32, CALIB_SEED + 999)?;
        let (l, r) = &pairs[0];
        let reps = if quick || preset == "paper" { 3 } else { 9 };
        if args.iter().any(|a| a == "profile") {
            let p = q.profile(l, r, reps)?;
            println!(
                "## {preset} per layer ({src}), {w}x{h}, medians of {reps} passes, ms per forward"
            );
            println!("| layer | cin->cout | kernel | dil | f32 | int8 | int8/f32 | chosen |");
            println!("|---|---|---|---|---|---|---|---|");
            let (mut sf, mut si) = (0.0, 0.0);
            for t in &p.layers {
                sf += t.f32_ms;
                si += t.int8_ms;
                println!(
                    "| {} | {}->{} | {:?} | {} | {:.2} | {:.2} | {:.2} | {} |",
                    t.name,
                    t.cin,
                    t.cout,
                    t.kernel,
                    t.dilation,
                    t.f32_ms,
                    t.int8_ms,
                    t.int8_ms / t.f32_ms,
                    if t.keep_f32 { "f32" } else { "int8" }
                );
            }
            println!("| all convs | | | | {sf:.1} | {si:.1} | {:.2} | |", si / sf);
            for (label, f, i) in &p.between {
                println!("| {label} | | | | {f:.2} | {i:.2} | {:.2} | |", i / f);
            }
            println!(
                "| whole forward | | | | {:.1} | {:.1} (mixed {:.1}) | {:.2} | |",
                p.f32_ms,
                p.int8_all_ms,
                p.mixed_ms,
                p.mixed_ms / p.f32_ms
            );
            continue;
        }
        let ms_f32 = median_ms(reps, || {
            std::hint::black_box(net.forward(l, r, 3, false).unwrap());
        });
        let ms_i8 = median_ms(reps, || {
            std::hint::black_box(q.forward(l, r, 3).unwrap());
        });
        let ms_i8_s0 = median_ms(reps, || {
            std::hint::black_box(q.forward(l, r, 0).unwrap());
        });
        let ms_f32_s0 = median_ms(reps, || {
            std::hint::black_box(net.forward(l, r, 0, false).unwrap());
        });
        println!(
            "## {preset} ({src}), {w}x{h}, {:.2} GMAC, candle threads {}, calibration {n_calib} pairs in {t_cal:.1} s",
            net::macs(&cfg, h, w).through_stage(3) as f64 / 1e9,
            candle_core::utils::get_num_threads()
        );
        println!("| precision | forward p50, stages 0-3 | stage 0 only |");
        println!("|---|---|---|");
        println!("| f32 | {ms_f32:.1} ms | {ms_f32_s0:.1} ms |");
        println!("| int8 | {ms_i8:.1} ms | {ms_i8_s0:.1} ms |");
        println!(
            "| speed-up | {:.2}x | {:.2}x |",
            ms_f32 / ms_i8,
            ms_f32_s0 / ms_i8_s0
        );
        // Accuracy on held-out pairs (seeds disjoint from calibration).
        let scfg = SynthConfig {
            width: w,
            height: h,
            max_disp: cfg.max_disp as f32,
            ..SynthConfig::default()
        };
        let (mut ef, mut ei, mut ex) = (
            Evaluator::default(),
            Evaluator::default(),
            Evaluator::default(),
        );
        for i in 0..n_eval {
            let s = render_pair(&scfg, 0xE7A1_0000 + i as u64);
            let lt = net::rgb_to_tensor(&s.left, &dev)?;
            let rt = net::rgb_to_tensor(&s.right, &dev)?;
            let pf = tensor_to_disparity(&net.forward(&lt, &rt, 3, false)?[3])?;
            let pi = tensor_to_disparity(&q.forward(&lt, &rt, 3)?[3])?;
            let calib = Some((s.focal_px, s.baseline_m));
            ef.add(&pf, &s.disparity, &s.occlusion, calib)?;
            ei.add(&pi, &s.disparity, &s.occlusion, calib)?;
            // int8 against f32 as if f32 were the ground truth (same occlusion regions).
            let mut pf_gt = pf.clone();
            for v in pf_gt.data.iter_mut() {
                *v = v.max(1e-3);
            }
            ex.add(&pi, &pf_gt, &s.occlusion, None)?;
        }
        let (rf, ri, rx) = (ef.report(), ei.report(), ex.report());
        println!(
            "| {n_eval} held-out pairs | D1 all | D1 noc | D1 occ | EPE all | EPE noc | EPE occ |"
        );
        println!("|---|---|---|---|---|---|---|");
        for (name, rep) in [("f32 vs GT", rf), ("int8 vs GT", ri), ("int8 vs f32", rx)] {
            println!(
                "| {name} | {:.2} % | {:.2} % | {:.2} % | {:.3} | {:.3} | {:.3} |",
                rep.all.d1 * 100.0,
                rep.noc.d1 * 100.0,
                rep.occ.d1 * 100.0,
                rep.all.epe,
                rep.noc.epe,
                rep.occ.epe
            );
        }
        println!("{}", delta_row("int8 - f32", &ri, &rf));
    }
    Ok(())
}

/// A table row of the differences `ri - rf` (int8 - f32): D1 in points, EPE in px, over all,
/// non-occluded and occluded pixels.
fn delta_row(
    label: &str,
    ri: &gousm_model::metrics::Report,
    rf: &gousm_model::metrics::Report,
) -> String {
    format!(
        "| {label} | {:+.2} pt | {:+.2} pt | {:+.2} pt | {:+.3} | {:+.3} | {:+.3} |",
        (ri.all.d1 - rf.all.d1) * 100.0,
        (ri.noc.d1 - rf.noc.d1) * 100.0,
        (ri.occ.d1 - rf.occ.d1) * 100.0,
        ri.all.epe - rf.all.epe,
        ri.noc.epe - rf.noc.epe,
        ri.occ.epe - rf.occ.epe
    )
}
