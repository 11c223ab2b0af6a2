//! `gousm-record` beside a live camera: the pairs it writes are the frames the camera sent,
//! byte for byte (the camera prints a checksum of every frame it publishes), every `--every`-th
//! one, named by frame id, with the stream's rig; the folder reads back as a pair source.

use std::collections::HashMap;
use std::path::Path;
use std::process::{Command, Stdio};

use gousm_ipc::checksum;

const CAMERA: &str = env!("CARGO_BIN_EXE_gousm-camera");
const RECORD: &str = env!("CARGO_BIN_EXE_gousm-record");

/// `id -> (left, right)` checksums from the camera's `sent id=.. left=.. right=..` lines.
fn sent_checksums(stdout: &str) -> HashMap<u64, (u64, u64)> {
    let field = |line: &str, key: &str| {
        line.split_whitespace()
            .find_map(|t| t.strip_prefix(key))
            .map(str::to_string)
    };
    stdout
        .lines()
        .filter(|l| l.starts_with("sent "))
        .map(|l| {
            let id = field(l, "id=").unwrap().parse().unwrap();
            let hex = |k| u64::from_str_radix(&field(l, k).unwrap(), 16).unwrap();
            (id, (hex("left="), hex("right=")))
        })
        .collect()
}

fn png_checksum(path: &Path) -> u64 {
    checksum(image::open(path).unwrap().to_rgb8().as_raw())
}

#[test]
fn recorded_pairs_are_the_frames_the_camera_sent() {
    let dir = std::env::temp_dir().join(format!("gousm-record-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let prefix = format!("gousmtest/{}/record", std::process::id());
    let recorder = Command::new(RECORD)
        .args([
            "--out",
            dir.to_str().unwrap(),
            "--frames",
            "3",
            "--every",
            "2",
        ])
        .args(["--service-prefix", &prefix, "--timeout-s", "60"])
        .stdout(Stdio::piped())
        .spawn()
        .unwrap();
    let camera = Command::new(CAMERA)
        .args([
            "--source", "pattern", "--width", "64", "--height", "32", "--seed", "5",
        ])
        .args(["--rate", "20", "--frames", "40", "--print-checksums"])
        .args(["--service-prefix", &prefix, "--wait-subscribers", "1"])
        .stdout(Stdio::piped())
        .spawn()
        .unwrap();
    let rec = recorder.wait_with_output().unwrap();
    let cam = camera.wait_with_output().unwrap();
    assert!(rec.status.success(), "gousm-record failed");
    assert!(cam.status.success(), "gousm-camera failed");
    let sent = sent_checksums(&String::from_utf8_lossy(&cam.stdout));
    let summary = String::from_utf8_lossy(&rec.stdout);
    assert!(summary.contains("recorded saved=3 "), "{summary}");

    let mut names: Vec<String> = std::fs::read_dir(dir.join("left"))
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    names.sort();
    assert_eq!(names.len(), 3, "{names:?}");
    let ids: Vec<u64> = names
        .iter()
        .map(|n| n.trim_end_matches(".png").parse().unwrap())
        .collect();
    for (name, id) in names.iter().zip(&ids) {
        let want = sent[id];
        let got = (
            png_checksum(&dir.join("left").join(name)),
            png_checksum(&dir.join("right").join(name)),
        );
        assert_eq!(got, want, "pair {name} is not frame {id} as sent");
    }
    // Every second received frame; the recorder may miss frames, never reorder them.
    assert!(ids.windows(2).all(|w| w[1] >= w[0] + 2), "{ids:?}");

    let rig: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("rig.json")).unwrap()).unwrap();
    assert_eq!(
        (rig["width"].as_u64(), rig["height"].as_u64()),
        (Some(64), Some(32))
    );
    assert_eq!(rig["focal_px"].as_f64(), Some(721.5));
    assert_eq!(rig["baseline_m"].as_f64(), Some(0.54f32 as f64));
    // The folder is a pair source (what gousm-camera --source and finetune --data read).
    assert_eq!(gousm_ipc::source::pairs_in(&dir).unwrap().len(), 3);
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn bad_flags_fail_with_one_line() {
    let out = Command::new(RECORD)
        .args(["--out", "/proc/no-such-dir/rec", "--frames", "1"])
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.starts_with("gousm-record: --out: creating /proc/no-such-dir/rec/left"),
        "{err}"
    );
    // --every is checked before the output folder is made.
    let never_made =
        std::env::temp_dir().join(format!("gousm-record-never-{}", std::process::id()));
    let out = Command::new(RECORD)
        .arg("--out")
        .arg(&never_made)
        .args(["--every", "0"])
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("--every 0"));
    assert!(!never_made.exists(), "a bad flag left a folder behind");
}
