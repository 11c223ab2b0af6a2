//! `gousm-train validate`: the table it prints is the library's validation of the same weights on
//! the same held-out scenes, and a missing file is one line with a non-zero exit.

use std::process::Command;

use gousm_model::net::{self, GousmConfig};
use gousm_model::train::{self, TrainConfig};

const SMALL: [&str; 10] = [
    "--set",
    "data.synth_val=2",
    "--set",
    "data.synth.width=64",
    "--set",
    "data.synth.height=32",
    "--set",
    "data.synth.max_disp=16.0",
    "--set",
    "data.synth.focal_px=40.0",
];

#[test]
fn validate_prints_the_library_validation() {
    let dir = std::env::temp_dir().join(format!("gousm-train-cli-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let w = dir.join("tiny.safetensors");
    let cfg = GousmConfig::tiny();
    let (model, vm) = net::build(&cfg, 3, &candle_core::Device::Cpu).unwrap();
    net::save(&w, &vm, &cfg).unwrap();

    let out = Command::new(env!("CARGO_BIN_EXE_gousm-train"))
        .arg("validate")
        .args(SMALL)
        .args(["--weights", w.to_str().unwrap()])
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );

    // The same validation through the library, with the same config.
    let mut tc = TrainConfig::default();
    tc.data.synth_val = 2;
    tc.data.synth.width = 64;
    tc.data.synth.height = 32;
    tc.data.synth.max_disp = 16.0;
    tc.data.synth.focal_px = 40.0;
    let (_, val) = train::datasets(&tc).unwrap();
    let v = train::validate(
        &model,
        tc.last_stage,
        &val.unwrap(),
        tc.data.val_max,
        tc.goapp_neighbours,
        &candle_core::Device::Cpu,
    )
    .unwrap();
    let cell = |row: &str, col: usize| -> f64 {
        let line = stdout
            .lines()
            .find(|l| l.starts_with(&format!("| {row} |")))
            .unwrap_or_else(|| panic!("no row {row}: {stdout}"));
        line.split('|')
            .nth(col + 1)
            .unwrap()
            .trim()
            .parse()
            .unwrap()
    };
    // columns: 5 = D1-all %, 9 = EPE all, 11 = EPE occ
    assert!(
        (cell("network", 5) - v.plain.all.d1 * 100.0).abs() < 1e-3,
        "{stdout}"
    );
    assert!(
        (cell("network", 9) - v.plain.all.epe).abs() < 1e-3,
        "{stdout}"
    );
    assert!(
        (cell("+ GOAPP", 11) - v.goapp.occ.epe).abs() < 1e-3,
        "{stdout}"
    );
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn validate_without_weights_is_one_line() {
    let out = Command::new(env!("CARGO_BIN_EXE_gousm-train"))
        .args(["validate", "--weights", "/nonexistent/w.safetensors"])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{err}");
    assert!(err.contains("/nonexistent/w.json"), "{err}");
    assert_eq!(err.trim().lines().count(), 1, "{err}");
    assert!(!err.contains("panicked"), "{err}");
}
