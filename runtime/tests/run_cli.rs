//! `gousm run` / `gousm demo` user mistakes: one line naming the problem, exit code 1, no panic.

use std::process::Command;

fn gousm(args: &[&str]) -> (i32, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_gousm"))
        .args(args)
        .env("GOUSM_WEIGHTS", "/nonexistent/gousm-default.safetensors")
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr).to_string();
    assert!(!err.contains("panicked"), "{err}");
    (out.status.code().unwrap_or(-1), err)
}

#[test]
fn a_missing_gousm_weights_file_says_what_to_do() {
    let (code, err) = gousm(&["run", "--service-prefix", "gousm-test-cli-a"]);
    assert_eq!(code, 1, "{err}");
    assert!(
        err.contains("$GOUSM_WEIGHTS /nonexistent/gousm-default.safetensors: no such file")
            && err.contains("embedded default weights"),
        "{err}"
    );
    assert_eq!(err.trim().lines().count(), 1, "one line expected: {err}");
}

#[test]
fn missing_weights_file_is_named() {
    let (code, err) = gousm(&["run", "--weights", "/nonexistent/w.safetensors"]);
    assert_eq!(code, 1, "{err}");
    assert!(err.contains("/nonexistent/w.safetensors"), "{err}");
}

#[test]
fn no_camera_is_reported() {
    let prefix = format!("gousm-test-cli-nocam-{}", std::process::id());
    let (code, err) = gousm(&[
        "run",
        "--stub-model",
        "--quiet",
        "--service-prefix",
        &prefix,
        "--camera-timeout",
        "0.5",
    ]);
    assert_eq!(code, 1, "{err}");
    assert!(err.contains("no camera"), "{err}");
}

#[test]
fn bad_values_are_named() {
    let (code, err) = gousm(&["run", "--stub-model", "--budget-ms", "0"]);
    assert_eq!(code, 1, "{err}");
    assert!(err.contains("--budget-ms"), "{err}");
    let (code, err) = gousm(&["run", "--stub-model", "--max-stage", "7"]);
    assert_eq!(code, 1, "{err}");
    assert!(err.contains("--max-stage 7"), "{err}");
    let (code, err) = gousm(&["demo", "--seconds", "0"]);
    assert_eq!(code, 1, "{err}");
    assert!(err.contains("--seconds"), "{err}");
}
