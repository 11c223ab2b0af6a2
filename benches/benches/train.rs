//! Training throughput: pairs/s at 512x256 crops on this machine for the `edge` and
//! `paper` presets, batch 1, every anytime stage supervised, and the time per step split into
//! forward, loss (Eq 9-13 incl. the ASW adjoint), backward, optimiser (RMSProp) and the per-sample
//! GOAT mask update (full-size inference forward + occlusion mask).
//!
//! `cargo bench -p gousm-benches --bench train` (add `-- quick` for 2 steps per preset, or
//! `-- P` for preset P, e.g. `-- edge wide-sgm`; default `edge` and `paper`). Medians over the measured steps after one warm-up step.

use std::time::Instant;

use gousm_model::net::rgb_to_tensor;
use gousm_model::net::{self, GousmConfig};
use gousm_model::occlusion::{OcclusionParams, occlusion_mask};
use gousm_model::plane::Mask;
use gousm_model::synth::{SynthConfig, render_pair};
use gousm_train::loss::{LossConfig, UnsupervisedLoss};
use gousm_train::optim::{OptimConfig, Optimizer};
use gousm_train::predict;

fn median(v: &mut [f64]) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    v[v.len() / 2]
}

fn main() {
    println!("{}", gousm_benches::where_run());
    let args: Vec<String> = std::env::args().collect();
    let quick = args.iter().any(|a| a == "quick");
    // Presets named on the command line (any of GousmConfig::PRESETS), else edge and paper.
    let mut presets: Vec<&str> = args
        .iter()
        .map(String::as_str)
        .filter(|a| GousmConfig::PRESETS.contains(a))
        .collect();
    if presets.is_empty() {
        presets = vec!["edge", "paper"];
    }
    let (w, h) = (512usize, 256usize);
    let dev = candle_core::Device::Cpu;
    let sc = SynthConfig {
        width: w,
        height: h,
        ..SynthConfig::default()
    };
    let s = render_pair(&sc, 7);
    let l = rgb_to_tensor(&s.left, &dev).unwrap();
    let r = rgb_to_tensor(&s.right, &dev).unwrap();
    println!(
        "| preset | step ms | pairs/s | forward ms | loss ms | backward ms | optimiser ms | mask update ms/sample |"
    );
    println!("|---|---|---|---|---|---|---|---|");
    for preset in presets {
        let cfg = GousmConfig::preset(preset).unwrap();
        let (model, vm) = net::build(&cfg, 0, &dev).unwrap();
        let mut opt = Optimizer::new(OptimConfig::default(), &vm).unwrap();
        let mut loss = UnsupervisedLoss::new(LossConfig::default()).unwrap();
        let steps = if quick {
            2
        } else if preset != "paper" {
            6
        } else {
            3
        };
        let (mut tf, mut tl, mut tb, mut to, mut tt, mut tm) = (
            Vec::new(),
            Vec::new(),
            Vec::new(),
            Vec::new(),
            Vec::new(),
            Vec::new(),
        );
        for i in 0..=steps {
            let t0 = Instant::now();
            let stages = model.forward(&l, &r, 3, true).unwrap();
            let t1 = Instant::now();
            let (total, _) = loss.compute(&l, &r, &stages, None, None).unwrap();
            let t2 = Instant::now();
            let grads = total.backward().unwrap();
            let t3 = Instant::now();
            opt.step(&grads).unwrap();
            let t4 = Instant::now();
            let d = predict(&model, 3, &s.left, &s.right, &dev).unwrap();
            let mut m = Mask::new(d.width, d.height);
            occlusion_mask(&d, &OcclusionParams::default(), &mut m);
            let t5 = Instant::now();
            if i == 0 {
                continue; // warm-up
            }
            let ms = |a: Instant, b: Instant| (b - a).as_secs_f64() * 1e3;
            tf.push(ms(t0, t1));
            tl.push(ms(t1, t2));
            tb.push(ms(t2, t3));
            to.push(ms(t3, t4));
            tt.push(ms(t0, t4));
            tm.push(ms(t4, t5));
        }
        let step = median(&mut tt);
        println!(
            "| {preset} | {step:.0} | {:.2} | {:.0} | {:.0} | {:.0} | {:.0} | {:.0} |",
            1e3 / step,
            median(&mut tf),
            median(&mut tl),
            median(&mut tb),
            median(&mut to),
            median(&mut tm)
        );
    }
}
