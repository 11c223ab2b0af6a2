//! Integration tests live in tests/tests/; this crate hosts them, the process tests' binaries,
//! and what several of the tests share.

use glam::{DMat3, DVec3};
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
