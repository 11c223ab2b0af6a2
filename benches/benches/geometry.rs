//! Occlusion mask (Sec 3.1) and GOAPP (Alg 2) at 1242x375 on one thread.
//!
//! `cargo bench -p gousm-benches --bench geometry`. GOAPP is run on two masks of very different
//! content (no occlusion, 40 % occluded) so its fixed latency shows as equal times, on its SIMD
//! path and on its portable path. The occlusion mask runs on every path the CPU has
//! (`OcclusionPath::ALL`; the others are printed as skipped), and once more together with
//! GOAPP as the runtime's post stage runs them, and as the runtime's `GousmRefine` runs them in
//! one band and in two bands on two threads (wall time: the latency the post stage adds).
//! `upsample`: the post stage's upsampling of the 1/8 and 1/4 anytime stages to 1248x384, taps
//! computed per pixel (`resize_plane`) and once per slot (`PlaneResize`, what the runtime uses).

use criterion::{Criterion, black_box, criterion_group};
use gousm_benches::cpu_median_ms;
use gousm_model::goapp::{DEFAULT_NEIGHBOURS, Goapp};
use gousm_model::occlusion::{OcclusionDetector, OcclusionParams, OcclusionPath};
use gousm_model::rng::Rng;
use gousm_model::{DisparityMap, Mask};
use gousm_runtime::post::{GousmRefine, Refine};

const W: usize = 1242;
const H: usize = 375;

/// A driving-like disparity: ground rising towards the bottom, boxes and poles in front.
fn disparity() -> DisparityMap {
    let mut rng = Rng::new(1);
    let mut d = DisparityMap::new(W, H);
    for y in 0..H {
        let ground = 1.0 + 90.0 * (y as f32 / H as f32).powi(2);
        d.row_mut(y).fill(ground);
    }
    for _ in 0..40 {
        let (x0, w) = (rng.below(W - 60), 3 + rng.below(60));
        let (y0, h) = (rng.below(H / 2), 20 + rng.below(H / 2));
        let v = rng.range(5.0, 120.0);
        for y in y0..(y0 + h).min(H) {
            for x in x0..x0 + w {
                d.set(x, y, d.get(x, y).max(v));
            }
        }
    }
    d
}

fn bench(c: &mut Criterion) {
    let disp = disparity();
    let mut mask = Mask::new(W, H);
    // Every occlusion path this CPU has, side by side (the ones it lacks are named as skipped):
    // the order-free passes (AVX-512, AVX2, portable) and the ordered scan (the reference, and
    // the path for parameters where the order matters).
    let det = OcclusionDetector::new(W, OcclusionParams::default());
    let runtime_path = det.path();
    for path in OcclusionPath::ALL {
        if !path.is_available() {
            println!("occlusion_mask {path:?}: skipped, not on this CPU");
            continue;
        }
        let mut d = det.clone().with_path(path);
        let tag = if path == runtime_path {
            ", runtime's"
        } else {
            ""
        };
        c.bench_function(&format!("occlusion_mask {path:?}{tag} 1242x375"), |b| {
            b.iter(|| d.detect(black_box(&disp), &mut mask))
        });
    }
    // What the runtime's post stage pays: mask, then GOAPP on it (on a copy of the disparity).
    {
        let mut d = det.clone();
        let mut g = Goapp::new(W, DEFAULT_NEIGHBOURS);
        let mut work = disp.clone();
        c.bench_function("occlusion_mask + goapp (runtime paths) 1242x375", |b| {
            b.iter(|| {
                work.data.copy_from_slice(&disp.data);
                d.detect(black_box(&work), &mut mask);
                g.apply(black_box(&mut work), &mask)
            })
        });
    }
    let mut work = disp.clone();
    let empty = Mask::new(W, H);
    let mut rng = Rng::new(2);
    let dense =
        Mask::from_vec(W, H, (0..W * H).map(|_| u8::from(rng.bool(0.4))).collect()).expect("size");
    // The SIMD path (the one the runtime gets) and the portable one, side by side.
    let simd = Goapp::new(W, DEFAULT_NEIGHBOURS);
    let portable = simd.clone().portable();
    for (path, mut g) in [("", simd), (" portable", portable)] {
        for (name, m) in [("no occlusion", &empty), ("40 % occluded", &dense)] {
            c.bench_function(&format!("goapp{path} 1242x375 {name}"), |b| {
                b.iter(|| {
                    work.data.copy_from_slice(&disp.data);
                    g.apply(black_box(&mut work), m)
                })
            });
        }
    }
    c.bench_function("copy only 1242x375 (subtract from goapp)", |b| {
        b.iter(|| work.data.copy_from_slice(black_box(&disp.data)))
    });
}

/// The same figures as thread CPU time, one table, printed after criterion's.
fn cpu_table(_: &mut Criterion) {
    let disp = disparity();
    let mut mask = Mask::new(W, H);
    let det = OcclusionDetector::new(W, OcclusionParams::default());
    println!("\n| 1242x375, thread CPU time, median of 200 | ms |\n|---|---|");
    for path in OcclusionPath::ALL {
        if path.is_available() {
            let mut d = det.clone().with_path(path);
            let ms = cpu_median_ms(200, || d.detect(black_box(&disp), &mut mask));
            println!("| occlusion mask, {path:?} | {ms:.3} |");
        } else {
            println!("| occlusion mask, {path:?} | skipped, not on this CPU |");
        }
    }
    let mut d = det.clone();
    let mut g = Goapp::new(W, DEFAULT_NEIGHBOURS);
    let mut work = disp.clone();
    d.detect(&disp, &mut mask);
    let goapp = cpu_median_ms(200, || {
        work.data.copy_from_slice(&disp.data);
        g.apply(black_box(&mut work), &mask);
    });
    let copy = cpu_median_ms(200, || work.data.copy_from_slice(black_box(&disp.data)));
    let both = cpu_median_ms(200, || {
        work.data.copy_from_slice(&disp.data);
        d.detect(black_box(&work), &mut mask);
        g.apply(black_box(&mut work), &mask);
    });
    println!(
        "| GOAPP on that mask (copy of the input subtracted) | {:.3} |",
        goapp - copy
    );
    println!(
        "| occlusion mask ({:?}) + GOAPP, the runtime's post stage (copy subtracted) | {:.3} |",
        det.path(),
        both - copy
    );
    // The runtime's Refine, one band and two (alternated, wall time, copy subtracted).
    let mut one = GousmRefine::new(W, OcclusionParams::default(), DEFAULT_NEIGHBOURS);
    let mut two = GousmRefine::new(W, OcclusionParams::default(), DEFAULT_NEIGHBOURS).banded(true);
    let copy_wall = wall_median_ms(200, || work.data.copy_from_slice(black_box(&disp.data)));
    let mut times = [Vec::new(), Vec::new()];
    for _ in 0..5 {
        for (k, r) in [&mut one, &mut two].into_iter().enumerate() {
            times[k].push(wall_median_ms(40, || {
                work.data.copy_from_slice(&disp.data);
                r.refine(black_box(&mut work), &mut mask);
            }));
        }
    }
    let names = [
        "one band",
        "two bands on two threads, mask and GOAPP of a band on one thread",
    ];
    for (k, name) in names.iter().enumerate() {
        times[k].sort_by(f64::total_cmp);
        println!(
            "| runtime post (GousmRefine, {name}), wall time, median of 5 alternated medians of 40 (copy subtracted) | {:.3} |",
            times[k][2] - copy_wall
        );
    }
}

/// Median wall time (ms) of `reps` calls of `f`, after one warm-up call.
fn wall_median_ms(reps: usize, mut f: impl FnMut()) -> f64 {
    f();
    let mut v: Vec<f64> = (0..reps.max(1))
        .map(|_| {
            let t = std::time::Instant::now();
            f();
            t.elapsed().as_secs_f64() * 1e3
        })
        .collect();
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn upsample(c: &mut Criterion) {
    let (w, h) = (1248, 384);
    for (name, (sw, sh)) in [("1/8", (156, 48)), ("1/4", (312, 96))] {
        let src: Vec<f32> = (0..sw * sh).map(|i| (i % 97) as f32 * 0.5).collect();
        let mut dst = vec![0.0f32; w * h];
        c.bench_function(&format!("upsample {name} -> 1248x384, resize_plane"), |b| {
            b.iter(|| gousm_model::ops::resize_plane(black_box(&src), sw, sh, &mut dst, w, h))
        });
        let r = gousm_model::ops::PlaneResize::new((sw, sh), (w, h)).expect("sizes");
        c.bench_function(&format!("upsample {name} -> 1248x384, PlaneResize"), |b| {
            b.iter(|| r.apply(black_box(&src), &mut dst))
        });
    }
}

criterion_group! {
    name = benches;
    config = Criterion::default().sample_size(50).measurement_time(std::time::Duration::from_secs(3));
    targets = bench, cpu_table, upsample
}
fn main() {
    println!("{}", gousm_benches::where_run());
    benches();
    Criterion::default().configure_from_args().final_summary();
}
