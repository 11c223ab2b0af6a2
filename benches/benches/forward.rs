//! Full forward pass of the GOUSM network per preset, resolution and thread count: p50 / p99
//! latency through each anytime stage (forward with `last_stage = s`), peak resident memory and
//! the MAC count. Not criterion: every configuration runs in its own child process (so that
//! `RAYON_NUM_THREADS` and the peak-memory reading are per configuration).
//!
//! `cargo bench -p gousm-benches --bench forward` (add `-- quick` for fewer iterations).
//! Random weights (deterministic, `net::build(cfg, 0)`), eval mode, f32, batch 1.

use candle_core::{Device, Tensor};
use gousm_model::net::{self, GousmConfig};
use std::process::Command;
use std::time::Instant;

fn peak_rss_mib() -> f64 {
    let s = std::fs::read_to_string("/proc/self/status").unwrap_or_default();
    s.lines()
        .find(|l| l.starts_with("VmHWM:"))
        .and_then(|l| l.split_whitespace().nth(1))
        .and_then(|v| v.parse::<f64>().ok())
        .map(|kb| kb / 1024.0)
        .unwrap_or(f64::NAN)
}

/// CPU time of the whole process (all threads), seconds, from /proc/self/stat (10 ms ticks).
fn cpu_s() -> f64 {
    let s = std::fs::read_to_string("/proc/self/stat").unwrap_or_default();
    // Fields after the parenthesised command name; utime and stime are fields 14 and 15.
    let rest = s.rsplit_once(')').map(|(_, r)| r).unwrap_or("");
    let f: Vec<&str> = rest.split_whitespace().collect();
    let tick = |i: usize| f.get(i).and_then(|v| v.parse::<f64>().ok()).unwrap_or(0.0);
    (tick(11) + tick(12)) / 100.0
}

fn pct(v: &mut [f64], p: f64) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    let i = ((v.len() as f64 - 1.0) * p).round() as usize;
    v[i.min(v.len() - 1)]
}

fn child(preset: &str, w: usize, h: usize, iters: usize) {
    // A preset name, or a config JSON (for trying variants).
    let cfg = GousmConfig::preset(preset).unwrap_or_else(|| {
        net::load_config(std::path::Path::new(preset)).expect("preset or config JSON")
    });
    let dev = Device::Cpu;
    let (model, _vm) = net::build(&cfg, 0, &dev).expect("build");
    let l = Tensor::rand(0f32, 1.0, (1, 3, h, w), &dev).unwrap();
    let r = Tensor::rand(0f32, 1.0, (1, 3, h, w), &dev).unwrap();
    // Every stage warmed up first, then the stages interleaved in each repetition, so that the
    // order does not favour the later ones (warm caches and allocator).
    for s in 0..4 {
        model.forward(&l, &r, s, false).unwrap();
    }
    let mut t: Vec<Vec<f64>> = (0..4).map(|_| Vec::with_capacity(iters)).collect();
    let mut cpu_full = 0.0;
    for _ in 0..iters {
        for (s, ts) in t.iter_mut().enumerate() {
            let c0 = cpu_s();
            let t0 = Instant::now();
            let out = model.forward(&l, &r, s, false).unwrap();
            std::hint::black_box(&out);
            ts.push(t0.elapsed().as_secs_f64() * 1e3);
            if s == 3 {
                cpu_full += (cpu_s() - c0) * 1e3 / iters as f64;
            }
        }
    }
    let line: Vec<String> = t
        .iter_mut()
        .map(|ts| format!("{:.1}/{:.1}", pct(ts, 0.5), pct(ts, 0.99)))
        .collect();
    let m = net::macs(&cfg, h, w);
    println!(
        "| {preset} | {w}x{h} | {} | {} | {cpu_full:.0} | {:.2} | {:.0} |",
        std::env::var("RAYON_NUM_THREADS").unwrap_or_default(),
        line.join(" | "),
        m.total() as f64 / 1e9,
        peak_rss_mib()
    );
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    if args.get(1).map(String::as_str) != Some("child") {
        println!("{}", gousm_benches::where_run());
    }
    if args.len() >= 6 && args[1] == "child" {
        let p = |i: usize| args[i].parse::<usize>().expect("number");
        child(&args[2], p(3), p(4), p(5));
        return;
    }
    // `cargo bench` passes --bench; `cargo test --benches` passes nothing useful: stay quick there.
    if !args.iter().any(|a| a == "--bench") {
        println!("forward bench: run with `cargo bench -p gousm-benches --bench forward`");
        return;
    }
    let quick = args.iter().any(|a| a == "quick");
    // `-- only=<preset or config.json>`: just that one.
    let only: Option<String> = args
        .iter()
        .find_map(|a| a.strip_prefix("only=").map(String::from));
    let exe = std::env::current_exe().expect("exe");
    println!(
        "| preset | input | threads | p50/p99 ms through stage 0 (1/8) | stage 1 (1/4) | stage 2 (1/2) | stage 3 (full) | CPU ms per full forward (all threads) | GMAC | peak RSS MiB |"
    );
    println!("|---|---|---|---|---|---|---|---|---|---|");
    let presets: Vec<String> = match &only {
        Some(p) => vec![p.clone()],
        None => vec!["edge".into(), "paper".into()],
    };
    for preset in presets.iter().map(String::as_str) {
        for (w, h) in [(1248, 384), (640, 192)] {
            for threads in [2, 1] {
                let light = preset != "paper";
                let iters = match (light, quick) {
                    (true, false) => 20,
                    (true, true) => 5,
                    (_, false) => 3,
                    _ => 1,
                };
                let status = Command::new(&exe)
                    .args([
                        "child",
                        preset,
                        &w.to_string(),
                        &h.to_string(),
                        &iters.to_string(),
                    ])
                    .env("RAYON_NUM_THREADS", threads.to_string())
                    .status()
                    .expect("spawn");
                assert!(status.success());
            }
        }
    }
}
