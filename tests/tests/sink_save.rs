//! `gousm-sink --save` against disparity samples published by this test process: the confidence
//! picture and the point cloud it writes parse back with the published values and the point
//! count the filters give; a sample without confidence gets the disparity picture alone; bad
//! flags are one line and a non-zero exit. Timeouts only stop a hung test.

use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::mpsc;
use std::time::{Duration, Instant};

use gousm_ipc::*;
use gousm_tests::read_ply;

const SINK: &str = env!("CARGO_BIN_EXE_tested-gousm-sink");
const HANG: Duration = Duration::from_secs(60);
const W: usize = 16;
const H: usize = 8;

fn temp_dir(tag: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("gousm-sink-save-{}-{tag}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    d
}

/// Starts the sink for one frame and waits for its "ready" (its subscriber exists).
fn start_sink(prefix: &str, save: &Path, extra: &[&str]) -> Child {
    let mut child = Command::new(SINK)
        .args([
            "--service-prefix",
            prefix,
            "--frames",
            "1",
            "--timeout-s",
            "60",
        ])
        .args(["--quiet", "--save", save.to_str().unwrap()])
        .args(extra)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("spawn gousm-sink");
    let (tx, rx) = mpsc::channel();
    let out = child.stdout.take().unwrap();
    std::thread::spawn(move || {
        for l in BufReader::new(out).lines().map_while(Result::ok) {
            let _ = tx.send(l);
        }
    });
    let t = Instant::now();
    while rx.recv_timeout(HANG).expect("gousm-sink never got ready") != "ready" {
        assert!(t.elapsed() < HANG, "gousm-sink never got ready");
    }
    child
}

/// Publishes the sample until the sink has taken one and exited; asserts it succeeded.
fn publish_until_done(prefix: &str, mut sink: Child, out: &DisparityOutputs) {
    let (node, _) = create_node(&format!("sink-save-test-{}", std::process::id())).unwrap();
    let names = ServiceNames::new(prefix).unwrap();
    let mut publ = DisparityPublisher::new(&node, &names, W as u32, H as u32, false).unwrap();
    let meta = DisparityMeta {
        source_frame_id: 7,
        focal_px: 100.0,
        baseline_m: 0.5,
        cx: 8.0,
        cy: 4.0,
        ..Default::default()
    };
    let t = Instant::now();
    let status = loop {
        if let Some(s) = sink.try_wait().unwrap() {
            break s;
        }
        assert!(t.elapsed() < HANG, "gousm-sink did not finish");
        publ.publish_outputs(&meta, out).unwrap();
        std::thread::sleep(Duration::from_millis(20));
    };
    assert!(status.success(), "gousm-sink failed: {status}");
}

/// Disparity `1 + i % 7` px with every fifth pixel empty (0), exact in f16.
fn disparity() -> Vec<f32> {
    (0..W * H)
        .map(|i| {
            if i % 5 == 0 {
                0.0
            } else {
                1.0 + (i % 7) as f32
            }
        })
        .collect()
}

#[test]
fn save_writes_confidence_png_and_a_filtered_cloud() {
    let prefix = format!("gousmtest/{}/sink-save", std::process::id());
    let save = temp_dir("conf");
    let disp = disparity();
    let conf: Vec<u8> = (0..W * H).map(|i| (2 * i) as u8).collect();
    let sink = start_sink(&prefix, &save, &["--min-confidence", "0.5"]);
    let out = DisparityOutputs {
        disparity: &disp,
        mask: None,
        confidence: Some(&conf),
    };
    publish_until_done(&prefix, sink, &out);

    let png = image::open(save.join("conf_000007.png"))
        .unwrap()
        .to_luma8();
    assert_eq!((png.width() as usize, png.height() as usize), (W, H));
    assert_eq!(png.as_raw(), &conf);
    assert!(save.join("disp_000007.png").is_file());
    // Kept: a disparity (not every fifth pixel) and confidence >= 0.5 (byte >= 128: i >= 64);
    // every depth is 50 m / d <= 50 m, within the default 100 m. 64 pixels minus the 13
    // multiples of 5 among 64..128.
    let points = read_ply(&std::fs::read(save.join("cloud_000007.ply")).unwrap());
    assert_eq!(points.len(), 51);
    // pixel 64 = (0, 4): d = 1 + 64 % 7 = 2 px, z = 100 * 0.5 / 2 = 25 m, x = (0 - 8) * 25 / 100
    assert_eq!(points[0].xyz, [-2.0, 0.0, 25.0]);
    let _ = std::fs::remove_dir_all(&save);
}

#[test]
fn a_sample_without_confidence_gets_the_disparity_picture_alone() {
    let prefix = format!("gousmtest/{}/sink-noconf", std::process::id());
    let save = temp_dir("noconf");
    let disp = disparity();
    let sink = start_sink(&prefix, &save, &[]);
    let out = DisparityOutputs {
        disparity: &disp,
        mask: None,
        confidence: None,
    };
    publish_until_done(&prefix, sink, &out);
    let names: Vec<String> = std::fs::read_dir(&save)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    assert_eq!(names, ["disp_000007.png"]);
    let _ = std::fs::remove_dir_all(&save);
}

#[test]
fn bad_save_flags_are_one_line_and_an_error() {
    let save = temp_dir("bad");
    for (flag, value) in [("--min-confidence", "1.5"), ("--max-depth", "-1")] {
        let out = Command::new(SINK)
            .args(["--save", save.to_str().unwrap(), &format!("{flag}={value}")])
            .output()
            .unwrap();
        assert!(!out.status.success(), "{flag} {value} accepted");
        let err = String::from_utf8_lossy(&out.stderr);
        assert_eq!(err.trim().lines().count(), 1, "{err}");
        assert!(err.contains(flag), "{err}");
    }
}
