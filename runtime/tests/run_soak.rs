//! `gousm run` as a separate process over iceoryx2, with the camera killed and restarted three
//! times: the runtime keeps running, every frame it received is published or counted as dropped,
//! every frame the camera sent is accounted for, and its resident memory does not grow.
//!
//! The camera here is this test process (a `FramePublisher` whose node is dropped to "kill" it
//! and created anew to restart it, numbering frames from 0 again, as a restarted `gousm-camera`
//! does). The small variant runs in the suite with the stub model; the 10,000-frame variant is
//! `#[ignore]`d: `cargo test --release -p gousm-runtime --test run_soak -- --ignored --nocapture`
//! (environment: GOUSM_SOAK_FRAMES, GOUSM_SOAK_RATE, GOUSM_SOAK_MODEL=stub|random|default (the
//! embedded trained weights in the runtime's default precision), GOUSM_SOAK_SIZE=WxH).

use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use gousm_ipc::{
    DisparitySubscriber, FrameGeometry, FramePublisher, ServiceNames, Wait, create_node,
};

struct Soak {
    frames_per_epoch: u64,
    epochs: u64,
    rate_hz: f64,
    model: Vec<&'static str>,
    width: u32,
    height: u32,
}

struct Outcome {
    sent: u64,
    consumed: u64,
    stats: serde_json::Value,
    rss_after_warmup: u64,
    rss_end: u64,
    wall_s: f64,
}

fn rss_of(pid: u32) -> u64 {
    gousm_runtime::clock::rss_bytes_of(pid)
}

fn soak(s: &Soak, tag: &str) -> Outcome {
    let prefix = format!("gousm-test-{tag}-{}", std::process::id());
    let dir = std::env::temp_dir().join(&prefix);
    std::fs::create_dir_all(&dir).unwrap();
    let stats_path = dir.join("stats.json");
    let mut run = Command::new(env!("CARGO_BIN_EXE_gousm"))
        .args([
            "run",
            "--service-prefix",
            &prefix,
            "--camera-timeout",
            "30",
            "--quiet",
        ])
        .args(["--stats-json", stats_path.to_str().unwrap()])
        .args(&s.model)
        .stdout(Stdio::null())
        .stderr(Stdio::inherit())
        .spawn()
        .unwrap();
    let pid = run.id();

    // The consumer: a disparity subscriber in its own thread, checking each sample's content.
    let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    let consumer = {
        let (prefix, stop) = (prefix.clone(), stop.clone());
        let stub = s.model.contains(&"--stub-model");
        std::thread::spawn(move || {
            let names = ServiceNames::new(&prefix).unwrap();
            let (node, _) = create_node(&format!("soak-consumer-{}", std::process::id())).unwrap();
            let mut sub = DisparitySubscriber::new(&node, &names).unwrap();
            sub.set_watchdog(Duration::from_secs(3600));
            let mut n = 0u64;
            while !stop.load(std::sync::atomic::Ordering::Acquire) {
                if let Wait::Sample(d) = sub.wait_latest(Duration::from_millis(20)).unwrap() {
                    let id = d.header().source_frame_id;
                    if stub {
                        let want = gousm_runtime::model::StubModel::disparity_for((id % 256) as u8);
                        assert_eq!(
                            d.disparity_f16()[d.width() * 2 + 7].to_f32(),
                            want,
                            "frame {id}"
                        );
                    }
                    n += 1;
                }
            }
            n
        })
    };

    let names = ServiceNames::new(&prefix).unwrap();
    let geom = FrameGeometry::rgb(s.width, s.height);
    let period = Duration::from_secs_f64(1.0 / s.rate_hz);
    let mut sent = 0u64;
    let mut rss_after_warmup = 0;
    let t0 = Instant::now();
    for epoch in 0..s.epochs {
        let (node, _) =
            create_node(&format!("soak-camera-{}-{epoch}", std::process::id())).unwrap();
        let mut cam = FramePublisher::new(&node, &names, geom).unwrap();
        // Until the runtime subscribes (first epoch: it is still starting) frames go nowhere.
        let start = Instant::now();
        while cam.subscriber_count() == 0 && start.elapsed() < Duration::from_secs(60) {
            std::thread::sleep(Duration::from_millis(10));
        }
        let mut next = Instant::now();
        for _ in 0..s.frames_per_epoch {
            // the stub model reads the red byte of pixel 0: the frame id, mod 256
            cam.publish_with(|h, left, right| {
                left[0] = (h.frame_id % 256) as u8;
                right[0] = 9;
            })
            .unwrap();
            sent += 1;
            next += period;
            if let Some(d) = next.checked_duration_since(Instant::now()) {
                std::thread::sleep(d);
            }
        }
        if epoch == 0 {
            rss_after_warmup = rss_of(pid);
        }
        assert!(
            run.try_wait().unwrap().is_none(),
            "gousm run died after camera epoch {epoch}"
        );
        // Let the last frames arrive, then "kill" the camera (drop its node and port).
        std::thread::sleep(Duration::from_millis(300));
        drop(cam);
        drop(node);
        std::thread::sleep(Duration::from_millis(300));
    }
    let wall_s = t0.elapsed().as_secs_f64();
    std::thread::sleep(Duration::from_millis(500));
    let rss_end = rss_of(pid);
    assert!(run.try_wait().unwrap().is_none(), "gousm run died");
    // SAFETY: kill(2) on our child's pid.
    unsafe {
        libc::kill(pid as libc::pid_t, libc::SIGINT);
    }
    let status = run.wait().unwrap();
    stop.store(true, std::sync::atomic::Ordering::Release);
    let consumed = consumer.join().unwrap();
    assert!(status.success(), "gousm run exited with {status}");
    let stats: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&stats_path).unwrap()).unwrap();
    let _ = std::fs::remove_dir_all(&dir);
    Outcome {
        sent,
        consumed,
        stats,
        rss_after_warmup,
        rss_end,
        wall_s,
    }
}

fn check(o: &Outcome, epochs: u64) {
    let c = &o.stats["counters"];
    let g = |k: &str| {
        c[k].as_u64()
            .unwrap_or_else(|| panic!("counter {k} missing: {c}"))
    };
    let received = g("received");
    let accounted =
        g("published") + g("dropped_superseded") + g("dropped_deadline") + g("dropped_error");
    assert_eq!(
        received, accounted,
        "received frames not all published or dropped: {c}"
    );
    assert_eq!(g("camera_restarts"), epochs - 1, "{c}");
    // Every frame the camera sent from the first one the pipeline saw is received or counted.
    let rejected: u64 = c["rejected"]
        .as_object()
        .expect("rejected counters")
        .values()
        .filter_map(|v| v.as_u64())
        .sum();
    assert_eq!(rejected, 0, "this camera sends no malformed frame: {c}");
    let seen = received + g("skipped_at_source") + g("lost_upstream") + g("wrong_size");
    assert_eq!(o.sent - g("first_frame_id"), seen, "sent {} {c}", o.sent);
    assert!(g("published") > 0);
    assert!(
        o.consumed <= g("published") && o.consumed > 0,
        "consumer saw {}",
        o.consumed
    );
    assert_eq!(g("dropped_error"), 0, "{c}");
}

#[test]
fn camera_killed_and_restarted_three_times() {
    let s = Soak {
        frames_per_epoch: 60,
        epochs: 4,
        rate_hz: 100.0,
        model: vec!["--stub-model"],
        width: 96,
        height: 48,
    };
    let o = soak(&s, "soak-small");
    check(&o, s.epochs);
    // resident memory: no growth beyond noise after the first epoch
    assert!(
        o.rss_end <= o.rss_after_warmup + 4 * 1024 * 1024,
        "RSS grew from {} to {} bytes",
        o.rss_after_warmup,
        o.rss_end
    );
}

#[test]
#[ignore = "10,000 frames: run once by hand (see the module docs)"]
fn soak_10000_frames() {
    let env = |k: &str, d: &str| std::env::var(k).unwrap_or_else(|_| d.to_string());
    let frames: u64 = env("GOUSM_SOAK_FRAMES", "10000").parse().unwrap();
    let rate: f64 = env("GOUSM_SOAK_RATE", "200").parse().unwrap();
    let size = env("GOUSM_SOAK_SIZE", "640x192");
    let (w, h) = size.split_once('x').unwrap();
    let model = match env("GOUSM_SOAK_MODEL", "stub").as_str() {
        "random" => vec!["--random-weights"],
        "default" => vec![],
        _ => vec!["--stub-model"],
    };
    let s = Soak {
        frames_per_epoch: frames / 4,
        epochs: 4,
        rate_hz: rate,
        model,
        width: w.parse().unwrap(),
        height: h.parse().unwrap(),
    };
    let o = soak(&s, "soak-10k");
    let c = &o.stats["counters"];
    println!(
        "soak: sent {} in {:.1} s ({:.1} Hz offered), consumer got {}, RSS {} -> {} kB\ncounters {}\nstages {}",
        o.sent,
        o.wall_s,
        o.sent as f64 / o.wall_s,
        o.consumed,
        o.rss_after_warmup / 1024,
        o.rss_end / 1024,
        c,
        o.stats["stages"]
    );
    check(&o, s.epochs);
    assert!(
        o.rss_end <= o.rss_after_warmup + 8 * 1024 * 1024,
        "RSS grew"
    );
}
