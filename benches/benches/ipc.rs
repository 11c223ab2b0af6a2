//! One-way handoff latency of the stereo-frame service between two processes: 64 B vs 2.8 MB
//! payloads (32x1 grey pair vs a 1242x375 RGB pair), busy-poll vs event wake-up.
//!
//! The bench binary re-executes itself as the subscriber (env `GOUSM_IPC_BENCH_CHILD`). The
//! parent loans a frame, touches the first and last byte of each image (the camera's writing of
//! pixels is the camera's cost, not the handoff's), stamps CLOCK_MONOTONIC into the header and
//! publishes; the child stamps the receipt, touches the same bytes and records
//! `receipt - stamp`. Frames are sent at 500 Hz so the event-mode child is asleep each time
//! (the measured figure includes the process wake-up). Nearest-rank p50/p99 over
//! `GOUSM_IPC_BENCH_N` frames (default 2000) per case, first 20 discarded as warm-up.
//!
//! Run: `cargo bench -p gousm-benches --bench ipc`; for figures undisturbed by other load, run
//! the built bench binary under `chrt -f 10 <bench-binary> --bench` (both processes inherit
//! SCHED_FIFO). A busy-polling subscriber under SCHED_FIFO is throttled by the kernel's RT
//! limit (50 ms per second by default), which shows up as ~25 dropped frames per second; under
//! normal scheduling on a loaded 2-core machine it loses its core to other jobs and drops more.
//! `dropped` counts frames the subscriber never saw (latest frame wins).

use std::io::{BufRead, BufReader};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use gousm_ipc::stats::summarize;
use gousm_ipc::{
    FrameGeometry, FramePublisher, FrameSubscriber, PixelFormat, ServiceNames, Wait, WakeMode,
    create_node, monotonic_ns,
};

const WARMUP: usize = 20;

type R<T> = Result<T, Box<dyn std::error::Error>>;

fn geometry(big: bool) -> FrameGeometry {
    if big {
        FrameGeometry::rgb(1242, 375)
    } else {
        let mut g = FrameGeometry::rgb(32, 1);
        g.pixel_format = PixelFormat::Gray8;
        g.row_stride = 32;
        g
    }
}

fn child(prefix: &str, mode: WakeMode, n: usize) -> R<()> {
    let (node, _) = create_node("gousm-bench-sub")?;
    let names = ServiceNames::new(prefix)?;
    let mut sub = FrameSubscriber::new(&node, &names)?;
    sub.set_wake_mode(mode);
    sub.set_watchdog(Duration::from_secs(30));
    println!("ready");
    let mut lat = Vec::with_capacity(n);
    let mut sink = 0u8;
    let t = Instant::now();
    // Until the last frame id arrives (it is never overwritten: nothing comes after it).
    while sub.stats().last_seq < Some(n as u64 - 1) && t.elapsed() < Duration::from_secs(60) {
        if let Wait::Sample(f) = sub.wait_latest(Duration::from_millis(100))? {
            let now = monotonic_ns();
            let (l, r) = (f.left(), f.right());
            sink ^= l[0] ^ l[l.len() - 1] ^ r[0] ^ r[r.len() - 1];
            lat.push(now.saturating_sub(f.capture_time_ns()));
        }
    }
    let dropped = sub.stats().dropped();
    let mut lat = lat.split_off(WARMUP.min(lat.len()));
    let s = summarize(&mut lat);
    println!(
        "result n={} p50={} p99={} max={} dropped={dropped} x={sink}",
        s.count, s.p50, s.p99, s.max
    );
    Ok(())
}

fn case(big: bool, mode: WakeMode, n: usize) -> R<(u64, u64, u64)> {
    let prefix = format!("gousmbench/{}/{}/{:?}", std::process::id(), big, mode);
    let exe = std::env::current_exe()?;
    let mut c = Command::new(exe)
        .env("GOUSM_IPC_BENCH_CHILD", &prefix)
        .env(
            "GOUSM_IPC_BENCH_MODE",
            if mode == WakeMode::BusyPoll {
                "poll"
            } else {
                "event"
            },
        )
        .env("GOUSM_IPC_BENCH_N", n.to_string())
        .stdout(Stdio::piped())
        .spawn()?;
    let mut lines = BufReader::new(c.stdout.take().ok_or("no stdout")?).lines();
    let ready = lines.next().transpose()?;
    if ready.as_deref() != Some("ready") {
        return Err(format!("child did not start: {ready:?}").into());
    }

    let (node, _) = create_node("gousm-bench-pub")?;
    let names = ServiceNames::new(&prefix)?;
    let mut publ = FramePublisher::new(&node, &names, geometry(big))?;
    let t = Instant::now();
    while publ.subscriber_count() < 1 && t.elapsed() < Duration::from_secs(10) {
        std::thread::sleep(Duration::from_millis(1));
    }
    let period = Duration::from_micros(2000);
    let mut next = Instant::now();
    for _ in 0..n {
        next += period;
        while Instant::now() < next {
            std::thread::sleep(next.saturating_duration_since(Instant::now()));
        }
        let mut frame = publ.loan()?;
        {
            let (l, r) = frame.images_mut();
            let k = l.len() - 1;
            l[0] = 1;
            l[k] = 2;
            r[0] = 3;
            r[k] = 4;
        }
        frame.header_mut().capture_time_ns = monotonic_ns();
        frame.publish()?;
    }
    let result = lines
        .map_while(Result::ok)
        .find(|l| l.starts_with("result"))
        .ok_or("child gave no result")?;
    c.wait()?;
    let get = |k: &str| -> u64 {
        result
            .split_whitespace()
            .find_map(|kv| kv.strip_prefix(k).and_then(|v| v.strip_prefix('=')))
            .and_then(|v| v.parse().ok())
            .unwrap_or(0)
    };
    Ok((get("p50"), get("p99"), get("dropped")))
}

fn main() -> R<()> {
    if std::env::var("GOUSM_IPC_BENCH_CHILD").is_err() {
        println!("{}", gousm_benches::where_run());
    }
    let n: usize = std::env::var("GOUSM_IPC_BENCH_N")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(2000);
    if let Ok(prefix) = std::env::var("GOUSM_IPC_BENCH_CHILD") {
        let mode = match std::env::var("GOUSM_IPC_BENCH_MODE").as_deref() {
            Ok("poll") => WakeMode::BusyPoll,
            _ => WakeMode::Event,
        };
        return child(&prefix, mode, n);
    }
    // `cargo test --benches` runs bench targets with no `--bench`: keep that quick.
    if !std::env::args().any(|a| a == "--bench") {
        println!("ipc bench: run with `cargo bench -p gousm-benches --bench ipc`");
        return Ok(());
    }
    println!("one-way handoff latency, {n} frames per case at 500 Hz, separate processes");
    println!("| wake-up | payload | p50 (us) | p99 (us) | dropped |");
    println!("|---|---|---|---|---|");
    for mode in [WakeMode::BusyPoll, WakeMode::Event] {
        let mut p50s = Vec::new();
        for big in [false, true] {
            let (p50, p99, dropped) = case(big, mode, n)?;
            let bytes = geometry(big).payload_bytes();
            println!(
                "| {} | {} B | {:.1} | {:.1} | {dropped} |",
                if mode == WakeMode::BusyPoll {
                    "busy-poll"
                } else {
                    "event"
                },
                bytes,
                p50 as f64 / 1e3,
                p99 as f64 / 1e3
            );
            p50s.push(p50 as f64);
        }
        println!(
            "ratio p50(2.8 MB) / p50(64 B), {}: {:.2}",
            if mode == WakeMode::BusyPoll {
                "busy-poll"
            } else {
                "event"
            },
            p50s[1] / p50s[0].max(1.0)
        );
    }
    Ok(())
}
