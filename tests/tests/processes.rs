//! Separate processes over real shared memory: `gousm-camera` -> `gousm-echo` (runtime stand-in)
//! -> `gousm-sink`. Every test uses its own service prefix (pid + test name), so the tests run
//! in parallel without meeting. Timeouts below only stop a hung test; nothing asserts a time.
//! Malformed frames come from a camera written here (this test process), as no shipped binary
//! sends them.

use std::collections::HashMap;
use std::io::{BufRead, BufReader, Read};
use std::path::PathBuf;
use std::process::{Child, Command, ExitStatus, Stdio};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

// The camera and the sink as shipped, built from their sources by this package (Cargo.toml).
const CAMERA: &str = env!("CARGO_BIN_EXE_tested-gousm-camera");
const ECHO: &str = env!("CARGO_BIN_EXE_gousm-echo");
const SINK: &str = env!("CARGO_BIN_EXE_tested-gousm-sink");
const HANG: Duration = Duration::from_secs(120);

fn prefix(test: &str) -> String {
    format!("gousmtest/{}/{test}", std::process::id())
}

struct Proc {
    name: &'static str,
    child: Child,
    out: Arc<Mutex<Vec<String>>>,
    err: Arc<Mutex<String>>,
}

impl Proc {
    fn spawn(name: &'static str, bin: &str, args: &[&str]) -> Proc {
        let mut child = Command::new(bin)
            .args(args)
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap_or_else(|e| panic!("spawn {bin}: {e}"));
        let out = Arc::new(Mutex::new(Vec::new()));
        let err = Arc::new(Mutex::new(String::new()));
        let stdout = child.stdout.take().unwrap();
        let o = out.clone();
        std::thread::spawn(move || {
            for line in BufReader::new(stdout).lines().map_while(Result::ok) {
                o.lock().unwrap().push(line);
            }
        });
        let mut stderr = child.stderr.take().unwrap();
        let e = err.clone();
        std::thread::spawn(move || {
            let mut s = String::new();
            let _ = stderr.read_to_string(&mut s);
            e.lock().unwrap().push_str(&s);
        });
        Proc {
            name,
            child,
            out,
            err,
        }
    }

    /// Waits until a stdout line satisfies `pred` (panics after HANG).
    fn wait_line(&self, pred: impl Fn(&str) -> bool) {
        let t = Instant::now();
        while !self.out.lock().unwrap().iter().any(|l| pred(l)) {
            assert!(
                t.elapsed() < HANG,
                "{}: expected line never came; stderr: {}",
                self.name,
                self.err.lock().unwrap()
            );
            std::thread::sleep(Duration::from_millis(10));
        }
    }

    fn finish(mut self) -> (ExitStatus, Vec<String>, String) {
        let t = Instant::now();
        let status = loop {
            if let Some(s) = self.child.try_wait().unwrap() {
                break s;
            }
            if t.elapsed() > HANG {
                let _ = self.child.kill();
                panic!("{} hung; stderr: {}", self.name, self.err.lock().unwrap());
            }
            std::thread::sleep(Duration::from_millis(10));
        };
        // Let the reader threads drain the pipes.
        std::thread::sleep(Duration::from_millis(50));
        let out = self.out.lock().unwrap().clone();
        let err = self.err.lock().unwrap().clone();
        (status, out, err)
    }

    fn kill9(mut self) -> Vec<String> {
        self.child.kill().unwrap(); // SIGKILL on Unix
        let _ = self.child.wait();
        std::thread::sleep(Duration::from_millis(50));
        self.out.lock().unwrap().clone()
    }

    fn finish_ok(self) -> Vec<String> {
        let name = self.name;
        let (status, out, err) = self.finish();
        assert!(status.success(), "{name} failed ({status}); stderr:\n{err}");
        out
    }
}

/// Spawns `bin` on the services of `prefix` with the space-separated `flags`, then `more` (values
/// that may hold a space, such as paths).
fn spawn(name: &'static str, bin: &str, prefix: &str, flags: &str, more: &[&str]) -> Proc {
    let mut args = vec!["--service-prefix", prefix];
    args.extend(flags.split_whitespace());
    args.extend_from_slice(more);
    Proc::spawn(name, bin, &args)
}

/// The echo on `prefix` with `flags` (and a 60 s timeout), once it has subscribed.
fn echo(prefix: &str, flags: &str, more: &[&str]) -> Proc {
    let flags = format!("{flags} --timeout-s 60");
    let e = spawn("echo", ECHO, prefix, &flags, more);
    e.wait_line(|l| l == "ready");
    e
}

/// The camera on `prefix` with `flags`, publishing once one subscriber is there.
fn camera(prefix: &str, flags: &str, more: &[&str]) -> Proc {
    let flags = format!("--wait-subscribers 1 {flags}");
    spawn("camera", CAMERA, prefix, &flags, more)
}

/// The `key=value` fields of a line.
fn kv(line: &str) -> HashMap<String, String> {
    line.split_whitespace()
        .filter_map(|kv| kv.split_once('='))
        .map(|(k, v)| (k.to_string(), v.to_string()))
        .collect()
}

/// `key=value` fields of the first line starting with `tag`.
fn fields(lines: &[String], tag: &str) -> HashMap<String, String> {
    let line = lines
        .iter()
        .find(|l| l.starts_with(tag))
        .unwrap_or_else(|| panic!("no {tag:?} line in {lines:?}"));
    kv(line)
}

fn num(f: &HashMap<String, String>, k: &str) -> i64 {
    f[k].parse().unwrap()
}

/// id -> (left, right) checksums from `sent ...` or `recv ...` lines (disp too for recv).
fn per_id(lines: &[String], tag: &str) -> HashMap<u64, HashMap<String, String>> {
    lines
        .iter()
        .filter(|l| l.starts_with(tag))
        .map(|l| {
            let f = kv(l);
            (f["id"].parse().unwrap(), f)
        })
        .collect()
}

#[test]
fn round_trip_with_checksums_camera_echo_sink() {
    let p = prefix("roundtrip");
    let save = temp_dir("roundtrip-save");
    let sink = spawn(
        "sink",
        SINK,
        &p,
        "--until-id 29 --timeout-s 60",
        &["--save", save.to_str().unwrap()],
    );
    sink.wait_line(|l| l == "ready");
    let echo = echo(
        &p,
        "--until-id 29 --print --verify-pattern 7 --wake waitset",
        &[],
    );
    let camera = camera(
        &p,
        "--source pattern --seed 7 --rate 100 --frames 30 --width 48 --height 24 --print-checksums",
        &[],
    );
    let cam = camera.finish_ok();
    let echo_out = echo.finish_ok();
    let sink_out = sink.finish_ok();

    let sent = per_id(&cam, "sent ");
    let recv = per_id(&echo_out, "recv ");
    assert_eq!(sent.len(), 30);
    assert!(!recv.is_empty());
    for (id, r) in &recv {
        assert_eq!(r["left"], sent[id]["left"], "frame {id} left checksum");
        assert_eq!(r["right"], sent[id]["right"], "frame {id} right checksum");
    }
    let es = fields(&echo_out, "summary");
    assert_eq!(num(&es, "bad_content"), 0);
    // Every id is received, counted dropped, or before the first one seen (a slow first
    // wake-up lets the queue overwrite the earliest frames).
    assert_eq!(num(&es, "last"), 29);
    assert_eq!(
        num(&es, "first") + num(&es, "received") + num(&es, "dropped"),
        30
    );
    // The sink got the echo's disparity bit for bit.
    let mut sink_frames = 0;
    for l in sink_out.iter().filter(|l| l.starts_with("frame ")) {
        let w: Vec<&str> = l.split_whitespace().collect();
        let id: u64 = w[1].parse().unwrap();
        let disp = l.rsplit_once("disp=").unwrap().1;
        assert_eq!(disp, recv[&id]["disp"], "disparity of frame {id}");
        sink_frames += 1;
    }
    let ss = fields(&sink_out, "summary");
    assert_eq!(num(&ss, "frames"), sink_frames);
    assert_eq!(num(&ss, "last"), 29);
    // Ids the echo skipped show up as gaps at the sink: every id is received or dropped.
    assert_eq!(
        num(&ss, "first") + num(&ss, "frames") + num(&ss, "dropped"),
        30
    );
    assert!(num(&ss, "frames") <= num(&es, "received"));
    // --save wrote one colourised PNG per received disparity, at the frame size.
    let pngs: Vec<_> = std::fs::read_dir(&save)
        .unwrap()
        .map(|e| e.unwrap().path())
        .collect();
    assert_eq!(pngs.len() as i64, sink_frames);
    let img = image::open(&pngs[0]).unwrap();
    assert_eq!((img.width(), img.height()), (48, 24));
    let _ = std::fs::remove_dir_all(&save);
}

#[test]
fn thousand_frames_at_high_rate_all_accounted_for() {
    let p = prefix("thousand");
    let echo = echo(&p, "--until-id 999 --no-publish", &[]);
    let camera = camera(
        &p,
        "--source pattern --rate 2000 --frames 1000 --width 32 --height 16",
        &[],
    );
    let cam = camera.finish_ok();
    assert_eq!(num(&fields(&cam, "camera"), "published"), 1000);
    let out = echo.finish_ok();
    let s = fields(&out, "summary");
    assert_eq!(num(&s, "last"), 999);
    assert_eq!(num(&s, "rejected"), 0);
    // Every frame either received or counted as dropped; frames before the first one the echo
    // saw (overwritten in its queue before its first wake-up) are counted by the first id.
    assert_eq!(
        num(&s, "first") + num(&s, "received") + num(&s, "dropped"),
        1000,
        "{s:?}"
    );
}

#[test]
fn camera_killed_with_sigkill_and_restarted_is_rejoined() {
    let p = prefix("kill9");
    let echo = echo(
        &p,
        "--until-id 1019 --print --verify-pattern 3 --no-publish",
        &[],
    );
    let a = spawn(
        "camera A",
        CAMERA,
        &p,
        "--source pattern --seed 3 --rate 100 --width 32 --height 16 --wait-subscribers 1 --print-checksums",
        &[],
    );
    // Some frames of camera A arrived (any id >= 5: a given id may have been dropped).
    echo.wait_line(|l| {
        l.strip_prefix("recv id=")
            .and_then(|r| r.split_whitespace().next())
            .and_then(|id| id.parse::<u64>().ok())
            .is_some_and(|id| id >= 5)
    });
    let a_pid = a.child.id() as i32;
    let a_out = a.kill9();
    let b = spawn(
        "camera B",
        CAMERA,
        &p,
        "--source pattern --seed 3 --rate 100 --frames 20 --width 32 --height 16 --start-id 1000 --print-checksums",
        &[],
    );
    let (status, b_out, b_err) = b.finish();
    assert!(status.success(), "camera B: {b_err}");
    // The dead camera's shared memory was removed at start-up (by camera B, or by whichever
    // process of a parallel test created its node first).
    assert!(
        !gousm_ipc::dead_node_pids().unwrap().contains(&a_pid),
        "camera A's node is still stale; camera B stderr: {b_err}"
    );
    let out = echo.finish_ok();
    let s = fields(&out, "summary");
    assert_eq!(num(&s, "restarts"), 1, "{s:?}");
    assert_eq!(num(&s, "bad_content"), 0);
    assert_eq!(num(&s, "last"), 1019);
    let mut sent = per_id(&a_out, "sent ");
    sent.extend(per_id(&b_out, "sent "));
    let recv = per_id(&out, "recv ");
    assert!(recv.keys().any(|&id| id < 1000) && recv.keys().any(|&id| id >= 1000));
    for (id, r) in &recv {
        if let Some(s) = sent.get(id) {
            assert_eq!(r["left"], s["left"], "frame {id}");
        }
    }
}

#[test]
fn malformed_headers_are_rejected_and_the_stream_goes_on() {
    let p = prefix("malformed");
    let echo = echo(&p, "--until-id 29 --verify-pattern 0 --no-publish", &[]);
    assert_eq!(publish_pattern_with_malformed_headers(&p, 30, 3), 10);
    let (status, out, err) = echo.finish();
    assert!(status.success(), "{err}");
    let s = fields(&out, "summary");
    assert!(num(&s, "rejected") >= 1, "{s:?}");
    assert!(err.contains("rejected malformed sample"), "{err}");
    assert_eq!(num(&s, "bad_content"), 0);
    assert_eq!(num(&s, "last"), 29);
    // Every frame is received, dropped or rejected (exactly, when the echo saw frame 0; a slow
    // first wake-up can hide the earliest frames, counted by the first id).
    let total = num(&s, "received") + num(&s, "dropped") + num(&s, "rejected");
    if num(&s, "first") == 0 {
        assert_eq!(total, 30, "{s:?}");
    } else {
        assert!(total <= 30 && total + num(&s, "first") >= 30, "{s:?}");
    }
}

/// Publishes `frames` frames of the camera's test pattern (seed 0, 32x16) at 100 Hz, once the echo
/// subscribes, giving every frame with id % `every` == 1 a malformed header (cycling bad magic,
/// bad version, a width that does not match the payload). Returns the number of malformed frames.
fn publish_pattern_with_malformed_headers(prefix: &str, frames: u64, every: u64) -> u64 {
    let (node, _) = gousm_ipc::create_node("malformed-camera").unwrap();
    let names = gousm_ipc::ServiceNames::new(prefix).unwrap();
    let mut publisher =
        gousm_ipc::FramePublisher::new(&node, &names, gousm_ipc::FrameGeometry::rgb(32, 16))
            .unwrap();
    let t = Instant::now();
    while publisher.subscriber_count() < 1 {
        assert!(t.elapsed() < HANG, "the echo never subscribed");
        std::thread::sleep(Duration::from_millis(5));
    }
    let mut malformed = 0;
    for _ in 0..frames {
        std::thread::sleep(Duration::from_millis(10));
        let id = publisher.next_frame_id();
        let bad = id % every == 1;
        publisher
            .publish_with(|h, left, right| {
                gousm_ipc::source::pattern_fill(0, h.frame_id, left, right);
                if bad {
                    match (id / every) % 3 {
                        0 => h.magic ^= 0xffff,
                        1 => h.layout_version += 1,
                        _ => h.width += 1,
                    }
                }
            })
            .unwrap();
        malformed += bad as u64;
    }
    malformed
}

#[test]
fn two_pipelines_in_parallel_under_different_prefixes_never_meet() {
    let runs: Vec<(String, &str)> =
        vec![(prefix("parallel-a"), "11"), (prefix("parallel-b"), "12")];
    let echos: Vec<Proc> = runs
        .iter()
        .map(|(p, seed)| echo(p, "--until-id 19 --no-publish", &["--verify-pattern", seed]))
        .collect();
    let cams: Vec<Proc> = runs
        .iter()
        .map(|(p, seed)| {
            let flags = "--source pattern --rate 200 --frames 20 --width 32 --height 16";
            camera(p, flags, &["--seed", seed])
        })
        .collect();
    for c in cams {
        c.finish_ok();
    }
    for e in echos {
        let s = fields(&e.finish_ok(), "summary");
        // A frame of the other pipeline would fail the pattern check of this one.
        assert_eq!(num(&s, "bad_content"), 0);
        assert_eq!(num(&s, "restarts"), 0);
        assert_eq!(
            num(&s, "first") + num(&s, "received") + num(&s, "dropped"),
            20
        );
    }
}

fn temp_dir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("gousm-ipc-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn write_pair(dir: &std::path::Path, left_sub: &str, right_sub: &str, i: u32) -> (u64, u64) {
    let (w, h) = (20u32, 10u32);
    let l = image::RgbImage::from_fn(w, h, |x, y| image::Rgb([(x * 7 + i) as u8, y as u8, 3]));
    let r = image::RgbImage::from_fn(w, h, |x, y| image::Rgb([x as u8, (y * 5 + i) as u8, 9]));
    for (sub, img) in [(left_sub, &l), (right_sub, &r)] {
        let d = dir.join(sub);
        std::fs::create_dir_all(&d).unwrap();
        img.save(d.join(format!("{i:06}.png"))).unwrap();
    }
    (
        gousm_ipc::checksum(l.as_raw()),
        gousm_ipc::checksum(r.as_raw()),
    )
}

fn folder_source_round_trip(layout: (&str, &str), test: &str) {
    let dir = temp_dir(test);
    let expected: Vec<(u64, u64)> = (0..3)
        .map(|i| write_pair(&dir, layout.0, layout.1, i))
        .collect();
    let p = prefix(test);
    let echo = echo(&p, "--until-id 2 --print --no-publish", &[]);
    let camera = camera(&p, "--rate 20", &["--source", dir.to_str().unwrap()]);
    let cam = camera.finish_ok();
    assert_eq!(num(&fields(&cam, "camera"), "published"), 3);
    let recv = per_id(&echo.finish_ok(), "recv ");
    assert!(!recv.is_empty());
    for (id, r) in &recv {
        let (l, rr) = expected[*id as usize];
        assert_eq!(r["left"], format!("{l:016x}"), "frame {id}");
        assert_eq!(r["right"], format!("{rr:016x}"), "frame {id}");
    }
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn folder_of_png_pairs_is_published_unchanged() {
    folder_source_round_trip(("left", "right"), "folder");
}

#[test]
fn kitti_raw_drive_layout_is_published_unchanged() {
    folder_source_round_trip(("image_02/data", "image_03/data"), "kittiraw");
}

#[test]
fn synthetic_drive_frames_are_published() {
    let p = prefix("synthetic");
    let echo = echo(&p, "--until-id 2 --no-publish", &[]);
    let flags = "--source synthetic --width 64 --height 32 --frames 3 --rate 20";
    let camera = camera(&p, flags, &[]);
    camera.finish_ok();
    let s = fields(&echo.finish_ok(), "summary");
    assert_eq!(num(&s, "last"), 2);
    assert_eq!(
        num(&s, "first") + num(&s, "received") + num(&s, "dropped"),
        3
    );
}

#[test]
fn user_mistakes_get_one_line_and_a_non_zero_exit() {
    let missing = temp_dir("mistakes").join("does-not-exist");
    for (bin, args) in [
        (CAMERA, vec!["--source", missing.to_str().unwrap()]),
        (CAMERA, vec!["--source", "pattern", "--rate=-3"]),
        (SINK, vec!["--wake", "sometimes"]),
    ] {
        let (status, _, err) = Proc::spawn("cli", bin, &args).finish();
        assert!(!status.success(), "{args:?}");
        assert!(!err.contains("panicked"), "{err}");
        assert_eq!(err.trim().lines().count(), 1, "{args:?}: {err}");
    }
}

#[test]
fn sink_reports_a_missing_publisher_instead_of_waiting_silently() {
    let p = prefix("missing");
    let (status, out, err) = spawn("sink", SINK, &p, "--timeout-s 0.3 --frames 5", &[]).finish();
    assert!(!status.success());
    assert!(err.contains("no disparity for"), "{err}");
    assert_eq!(num(&fields(&out, "summary"), "frames"), 0);
}

#[test]
fn sink_stopped_with_sigint_exits_cleanly_with_its_summary() {
    // Ctrl-C while the sink sleeps on its listener: exit 0 and the summary, not an error.
    for wake in ["event", "waitset"] {
        let p = prefix(&format!("sigint-{wake}"));
        let sink = spawn("sink", SINK, &p, "--frames 5", &["--wake", wake]);
        sink.wait_line(|l| l == "ready");
        std::thread::sleep(Duration::from_millis(200));
        // SAFETY: sending a signal to our own child process.
        assert_eq!(
            unsafe { libc::kill(sink.child.id() as i32, libc::SIGINT) },
            0
        );
        let (status, out, err) = sink.finish();
        assert!(status.success(), "{wake}: {status}; stderr: {err}");
        assert!(!err.contains("InterruptSignal"), "{wake}: {err}");
        assert_eq!(num(&fields(&out, "summary"), "frames"), 0, "{wake}");
    }
}

#[test]
fn synthetic_drive_is_rendered_once_into_a_ring_and_published_in_a_loop() {
    let p = prefix("synthetic-ring");
    let args = |ring: &'static str| {
        spawn(
            "camera",
            CAMERA,
            &p,
            "--source synthetic --width 64 --height 32 --frames 7 --rate 0 --print-checksums",
            &["--ring", ring],
        )
        .finish_ok()
    };
    let ring = args("3");
    let live = args("0");
    let (r, l) = (per_id(&ring, "sent"), per_id(&live, "sent"));
    let sums = |m: &HashMap<u64, HashMap<String, String>>, id: u64| {
        (m[&id]["left"].clone(), m[&id]["right"].clone())
    };
    // The ring repeats frames 0, 1, 2 of the drive, under consecutive frame ids.
    for id in 0..7 {
        assert_eq!(sums(&r, id), sums(&r, id % 3), "ring frame {id}");
    }
    assert_ne!(sums(&r, 0), sums(&r, 1));
    // Those are the drive's own frames (as the live renderer publishes them) ...
    for id in 0..3 {
        assert_eq!(sums(&r, id), sums(&l, id), "frame {id}");
    }
    // ... and match the drive rendered here.
    let cfg = gousm_geom::synth::SynthConfig {
        width: 64,
        height: 32,
        ..Default::default()
    };
    let f0 = gousm_geom::synth::Drive::new(cfg, 0).frame(0);
    assert_eq!(
        r[&0]["left"],
        format!("{:016x}", gousm_ipc::checksum(f0.left.as_raw()))
    );
    // Live rendering goes on past the first three frames.
    assert_ne!(sums(&l, 3), sums(&l, 0));
    // The closing line reports the camera's own CPU use.
    let c = fields(&ring, "camera");
    assert_eq!(num(&c, "published"), 7);
    let share: f64 = c["cpu_share"].parse().unwrap();
    assert!(share.is_finite(), "{c:?}");
}
