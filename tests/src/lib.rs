//! Integration tests live in tests/tests/; this crate hosts them, the process tests' binaries,
//! and what several of the tests share.

use glam::{DMat3, DVec3};
use gousm_model::io::ply::CloudPoint;
use gousm_model::rectify::{Camera, Distortion};

/// A camera of a test rig: pinhole `fx`, `fy`, `cx`, `cy` and OpenCV's distortion coefficients.
pub fn camera(fx: f64, fy: f64, cx: f64, cy: f64, distortion: &[f64; 5]) -> Camera {
    Camera {
        k: DMat3::from_cols(
            DVec3::new(fx, 0.0, 0.0),
            DVec3::new(0.0, fy, 0.0),
            DVec3::new(cx, cy, 1.0),
        ),
        dist: Distortion::from_coefficients(distortion).unwrap(),
    }
}

/// Parses a binary little-endian PLY of x y z float, red green blue uchar vertices, checking
/// the header line by line (independently of the writer).
pub fn read_ply(bytes: &[u8]) -> Vec<CloudPoint> {
    let end = b"end_header\n";
    let at = bytes
        .windows(end.len())
        .position(|w| w == end)
        .expect("no end_header");
    let header = std::str::from_utf8(&bytes[..at]).unwrap();
    let mut lines = header.lines();
    assert_eq!(lines.next(), Some("ply"));
    assert_eq!(lines.next(), Some("format binary_little_endian 1.0"));
    let mut count = None;
    let mut props = Vec::new();
    for l in lines {
        let t: Vec<&str> = l.split_whitespace().collect();
        match t.as_slice() {
            ["comment", ..] => {}
            ["element", "vertex", n] => count = Some(n.parse::<usize>().unwrap()),
            ["property", ty, name] => props.push(format!("{ty} {name}")),
            other => panic!("unexpected header line {other:?}"),
        }
    }
    assert_eq!(
        props,
        [
            "float x",
            "float y",
            "float z",
            "uchar red",
            "uchar green",
            "uchar blue"
        ]
    );
    let n = count.expect("no vertex count");
    let data = &bytes[at + end.len()..];
    assert_eq!(data.len(), n * 15, "data size");
    data.chunks_exact(15)
        .map(|r| {
            let f = |i: usize| f32::from_le_bytes(r[i..i + 4].try_into().unwrap());
            CloudPoint {
                xyz: [f(0), f(4), f(8)],
                rgb: [r[12], r[13], r[14]],
            }
        })
        .collect()
}

/// The sum of `|a - b|` over the pairs of values of `a` and `b` (in f64).
pub fn abs_diff_sum(a: &[f32], b: &[f32]) -> f64 {
    a.iter().zip(b).map(|(x, y)| (x - y).abs() as f64).sum()
}
