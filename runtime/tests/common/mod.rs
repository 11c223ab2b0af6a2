//! What the command-line tests share: a fresh folder, test pictures, random tiny weights, running
//! `gousm` and reading its outcome. Every test binary includes this module and uses a part of it.
#![allow(dead_code)]

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

/// An empty folder of its own for test `name` of this test binary.
pub fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!(
        "gousm-{}-{}-{name}",
        env!("CARGO_CRATE_NAME"),
        std::process::id()
    ));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// A deterministic RGB picture at `path`.
pub fn png(path: &Path, w: u32, h: u32, seed: u32) {
    let img = image::RgbImage::from_fn(w, h, |x, y| {
        let v = ((x * 7 + y * 13 + seed * 31) % 251) as u8;
        image::Rgb([v, v.wrapping_mul(3), 255 - v])
    });
    img.save(path).unwrap();
}

/// [`png`] `d/name`.
pub fn picture(d: &Path, name: &str, w: u32, h: u32, seed: u32) -> PathBuf {
    let p = d.join(name);
    png(&p, w, h, seed);
    p
}

/// `d/l.png` and `d/r.png`, `w` x `h`, pictures `seed` and `seed + 1`.
pub fn pair(d: &Path, w: u32, h: u32, seed: u32) -> (PathBuf, PathBuf) {
    (
        picture(d, "l.png", w, h, seed),
        picture(d, "r.png", w, h, seed + 1),
    )
}

/// Random tiny-preset weights of `seed` saved at `w` (with their config beside them); returns
/// the network they hold.
pub fn tiny_weights(w: &Path, seed: u64) -> gousm_model::net::Gousm {
    use gousm_model::net;
    let cfg = net::GousmConfig::tiny();
    let (model, vm) = net::build(&cfg, seed, &candle_core::Device::Cpu).unwrap();
    net::save(w, &vm, &cfg).unwrap();
    model
}

/// Runs `gousm ARGS` without `$GOUSM_WEIGHTS` (a developer's setting must not change a test).
pub fn gousm(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_gousm"))
        .args(args)
        .env_remove("GOUSM_WEIGHTS")
        .output()
        .unwrap()
}

/// `infer --left l --right r --out o`, to extend with the flags of a test.
pub fn infer_args<'a>(l: &'a Path, r: &'a Path, o: &'a Path) -> Vec<&'a str> {
    vec!["infer", "--left", s(l), "--right", s(r), "--out", s(o)]
}

/// The stderr of a run that must have succeeded.
pub fn ok(out: &Output) -> String {
    let err = String::from_utf8_lossy(&out.stderr).to_string();
    assert!(out.status.success(), "{err}");
    err
}

/// A run that failed with one line naming `needle`, and no panic.
pub fn fails_with(out: &Output, needle: &str) {
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "expected failure, stderr: {err}");
    assert!(
        err.contains(needle),
        "stderr does not mention {needle:?}: {err}"
    );
    assert!(!err.contains("panicked"), "{err}");
    assert_eq!(err.trim().lines().count(), 1, "one line expected: {err}");
}

pub fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}
