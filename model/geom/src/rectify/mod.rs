//! Rectification of a calibrated but unrectified stereo camera into the rectified rig the network
//! expects (right camera at `+B` on x, rows aligned, one focal length, no distortion).
//!
//! - **Calibration** ([`StereoCalib`]): per camera the matrix `K` (fx, skew, cx; fy, cy) and the
//!   radial-tangential distortion `(k1, k2, p1, p2, k3)` of OpenCV / Bouguet; the pose of the right
//!   camera as `X_right = R X_left + T` (OpenCV's `stereoCalibrate`, KITTI's `R_0i`/`T_0i`); and,
//!   when the file carries it, a rectification already computed (`R1`, `R2`, `P1`, `P2` of OpenCV's
//!   `stereoRectify`, KITTI's `R_rect_0i`, `P_rect_0i`). Files: [`calib`].
//! - **Rectification** ([`Rectification`]) when the file has none, computed as Bouguet's method
//!   (OpenCV `stereoRectify` with zero disparity at infinity): each camera turns by half the
//!   relative rotation, then both by the rotation that puts the baseline on +x; the new focal length
//!   is the smaller of the two `fy`, and the common principal point centres the rectified image
//!   corners. OpenCV's `alpha` scaling (cropping or keeping every source pixel) is not offered: the
//!   rectified images keep the source size and resolution.
//! - **Remap tables** ([`RemapTable`]), computed once per camera: for each rectified pixel, the
//!   source position (rectified ray, back through the camera's rectifying rotation, distorted and
//!   projected), stored as the index of a 2x2 source block and four 14-bit bilinear weights
//!   (positions in 1/128 px). Per frame there is only integer arithmetic: no trigonometry, no
//!   division, no allocation ([`Rectifier::rectify_pair`] writes into the caller's buffers).
//!   Rectified pixels whose source lies outside the image are black; at the border the missing
//!   neighbours count as black (OpenCV's `BORDER_CONSTANT`).

pub mod calib;

use std::path::PathBuf;

use glam::DQuat;
/// The matrix and vector types of this module's API (f64, column-major).
pub use glam::{DMat3, DVec3};
use rayon::join;

use crate::error::{GeomError, Result};
use crate::io::ply::StereoRig;

/// Radial-tangential distortion of OpenCV and Bouguet's toolbox.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Distortion {
    pub k1: f64,
    pub k2: f64,
    pub p1: f64,
    pub p2: f64,
    pub k3: f64,
}

impl Distortion {
    /// From OpenCV's coefficient order `(k1, k2, p1, p2[, k3[, k4, k5, k6, ...]])`: 4 or 5
    /// coefficients, or more when all beyond the fifth are zero. `Err` says what is wrong.
    pub fn from_coefficients(c: &[f64]) -> std::result::Result<Self, String> {
        match c.len() {
            4 | 5 => {}
            n if n > 5 && c[5..].iter().all(|&v| v == 0.0) => {}
            n => {
                return Err(format!(
                    "{n} distortion coefficients: expected k1 k2 p1 p2 [k3] (4 or 5; further \
                     coefficients of the rational or thin-prism models are supported only when 0)"
                ));
            }
        }
        Ok(Self {
            k1: c[0],
            k2: c[1],
            p1: c[2],
            p2: c[3],
            k3: c.get(4).copied().unwrap_or(0.0),
        })
    }

    pub fn coefficients(&self) -> [f64; 5] {
        [self.k1, self.k2, self.p1, self.p2, self.k3]
    }

    /// Distorted normalised coordinates of the undistorted `(x, y)`.
    pub fn apply(&self, x: f64, y: f64) -> (f64, f64) {
        let r2 = x * x + y * y;
        let radial = 1.0 + r2 * (self.k1 + r2 * (self.k2 + r2 * self.k3));
        let xd = x * radial + 2.0 * self.p1 * x * y + self.p2 * (r2 + 2.0 * x * x);
        let yd = y * radial + self.p1 * (r2 + 2.0 * y * y) + 2.0 * self.p2 * x * y;
        (xd, yd)
    }

    /// Inverse of [`Self::apply`] by fixed-point iteration (used once, for the principal point).
    pub fn remove(&self, xd: f64, yd: f64) -> (f64, f64) {
        let (mut x, mut y) = (xd, yd);
        for _ in 0..50 {
            let r2 = x * x + y * y;
            let radial = 1.0 + r2 * (self.k1 + r2 * (self.k2 + r2 * self.k3));
            let dx = 2.0 * self.p1 * x * y + self.p2 * (r2 + 2.0 * x * x);
            let dy = self.p1 * (r2 + 2.0 * y * y) + 2.0 * self.p2 * x * y;
            (x, y) = ((xd - dx) / radial, (yd - dy) / radial);
        }
        (x, y)
    }
}

/// One camera: matrix `K` and distortion.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Camera {
    pub k: DMat3,
    pub dist: Distortion,
}

impl Camera {
    /// Pixel of the camera-frame point `p` (distortion applied), `None` behind the camera.
    pub fn project(&self, p: DVec3) -> Option<(f64, f64)> {
        if p.z <= 0.0 {
            return None;
        }
        let (xd, yd) = self.dist.apply(p.x / p.z, p.y / p.z);
        let q = self.k * DVec3::new(xd, yd, 1.0);
        Some((q.x, q.y))
    }

    /// Undistorted normalised coordinates of pixel `(u, v)`.
    pub fn normalised(&self, u: f64, v: f64) -> (f64, f64) {
        let q = self.k.inverse() * DVec3::new(u, v, 1.0);
        self.dist.remove(q.x / q.z, q.y / q.z)
    }
}

/// A rectification: per camera the rotation from its frame into the common rectified frame and
/// its new 3x4 projection (row-major), as OpenCV's `R1, P1, R2, P2`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Rectification {
    pub r1: DMat3,
    pub r2: DMat3,
    pub p1: [[f64; 4]; 3],
    pub p2: [[f64; 4]; 3],
}

/// A stereo calibration as read from a file.
#[derive(Clone, Debug, PartialEq)]
pub struct StereoCalib {
    pub left: Camera,
    pub right: Camera,
    /// Pose of the right camera: `X_right = R X_left + T` (metres). `None` when the file has only a
    /// rectification.
    pub extrinsics: Option<(DMat3, DVec3)>,
    /// Size of the (unrectified) images the calibration is for, when the file says.
    pub image_size: Option<(usize, usize)>,
    /// Size of the rectified images, when the file says (KITTI's `S_rect`); else the image size.
    pub rectified_size: Option<(usize, usize)>,
    /// A rectification from the file; `None`: computed by [`StereoCalib::rectification`].
    pub rectification: Option<Rectification>,
    /// The file it came from and the field that holds the image size (for messages).
    pub source: PathBuf,
    pub size_field: String,
}

fn rows4(k: DMat3, tx: f64) -> [[f64; 4]; 3] {
    let r = k.transpose().to_cols_array_2d();
    [
        [r[0][0], r[0][1], r[0][2], tx],
        [r[1][0], r[1][1], r[1][2], 0.0],
        [r[2][0], r[2][1], r[2][2], 0.0],
    ]
}

/// The left 3x3 block of a 3x4 projection.
pub fn projection_matrix3(p: &[[f64; 4]; 3]) -> DMat3 {
    DMat3::from_cols_array_2d(&[
        [p[0][0], p[1][0], p[2][0]],
        [p[0][1], p[1][1], p[2][1]],
        [p[0][2], p[1][2], p[2][2]],
    ])
}

/// Whether `r` is a rotation (orthonormal, determinant +1) to within `1e-6`.
pub fn is_rotation(r: &DMat3) -> bool {
    let e = (*r * r.transpose() - DMat3::IDENTITY).to_cols_array();
    e.iter().all(|v| v.abs() < 1e-6) && (r.determinant() - 1.0).abs() < 1e-6
}

impl StereoCalib {
    /// Checks an image size against the calibrated one; the error names the file and the field.
    pub fn check_image_size(&self, what: &str, width: usize, height: usize) -> Result<()> {
        match self.image_size {
            Some((w, h)) if (w, h) != (width, height) => Err(GeomError::format(
                &self.source,
                format!(
                    "{}: calibrated for {w}x{h} images, but {what} is {width}x{height}",
                    self.size_field
                ),
            )),
            _ => Ok(()),
        }
    }

    /// The file's rectification, or Bouguet's for an image of `size` (see the module doc).
    pub fn rectification(&self, size: (usize, usize)) -> Result<Rectification> {
        if let Some(r) = self.rectification {
            return Ok(r);
        }
        let bad = |msg: String| GeomError::format(&self.source, msg);
        let Some((r, t)) = self.extrinsics else {
            return Err(bad(
                "R, T: missing (and no rectification R1, R2, P1, P2 either)".into(),
            ));
        };
        if !is_rotation(&r) {
            return Err(bad("R: not a rotation matrix".into()));
        }
        if !(t.x < 0.0 && t.x.abs() > t.y.abs().max(t.z.abs())) {
            return Err(bad(format!(
                "T: [{}, {}, {}] does not put the second camera to the right of the first (a \
                 left-right pair has T mostly along -x)",
                t.x, t.y, t.z
            )));
        }
        let mut q = DQuat::from_mat3(&r);
        if q.w < 0.0 {
            q = -q;
        }
        // The half rotation: the square root of a unit quaternion q with w >= 0 is (1 + q) / |1 + q|.
        let half = DMat3::from_quat((q + DQuat::IDENTITY).normalize());
        // In the half-turned frames both cameras share one orientation: X2' = X1' + t.
        let t = half.transpose() * t;
        let e1 = -t.normalize();
        let e2 = DVec3::Z.cross(e1).normalize();
        let e3 = e1.cross(e2);
        let align = DMat3::from_cols(e1, e2, e3).transpose();
        let r1 = align * half;
        let r2 = align * half.transpose();
        let baseline = t.length();
        let f = self.left.k.y_axis.y.min(self.right.k.y_axis.y);
        // Principal point: the one that centres each camera's rectified image corners, averaged.
        let (w, h) = (size.0 as f64, size.1 as f64);
        let corners = [
            (0.0, 0.0),
            (w - 1.0, 0.0),
            (0.0, h - 1.0),
            (w - 1.0, h - 1.0),
        ];
        let mut c = (0.0, 0.0);
        for (cam, rot) in [(&self.left, r1), (&self.right, r2)] {
            for &(u, v) in &corners {
                let (x, y) = cam.normalised(u, v);
                let p = rot * DVec3::new(x, y, 1.0);
                c.0 += (w - 1.0) * 0.5 - f * p.x / p.z;
                c.1 += (h - 1.0) * 0.5 - f * p.y / p.z;
            }
        }
        let (cx, cy) = (c.0 / 8.0, c.1 / 8.0);
        let k = DMat3::from_cols(
            DVec3::new(f, 0.0, 0.0),
            DVec3::new(0.0, f, 0.0),
            DVec3::new(cx, cy, 1.0),
        );
        Ok(Rectification {
            r1,
            r2,
            p1: rows4(k, 0.0),
            p2: rows4(k, -f * baseline),
        })
    }
}

/// The rectified rig of a [`Rectification`]: image size, focal length, principal points and
/// baseline. A left pixel at column `u` with disparity `d` sees depth
/// `Z = f B / (d - (cx_left - cx_right))` (`cx_left == cx_right` for Bouguet's).
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct RectifiedRig {
    pub width: usize,
    pub height: usize,
    pub focal_px: f64,
    pub cx: f64,
    pub cy: f64,
    pub cx_right: f64,
    pub baseline_m: f64,
}

impl RectifiedRig {
    pub fn of(rect: &Rectification, size: (usize, usize)) -> Self {
        let f = rect.p1[0][0];
        Self {
            width: size.0,
            height: size.1,
            focal_px: f,
            cx: rect.p1[0][2],
            cy: rect.p1[1][2],
            cx_right: rect.p2[0][2],
            baseline_m: (rect.p1[0][3] - rect.p2[0][3]) / f,
        }
    }

    /// As the point-cloud rig (the left camera's principal point).
    pub fn stereo_rig(&self) -> StereoRig {
        StereoRig {
            focal_px: self.focal_px as f32,
            baseline_m: self.baseline_m as f32,
            cx: self.cx as f32,
            cy: self.cy as f32,
        }
    }
}

/// The map from a rectified pixel to the source pixel of one camera (what a table stores).
#[derive(Clone, Copy, Debug)]
pub struct SourceMap {
    camera: Camera,
    /// Rectified pixel -> ray in the source camera's frame: `R^T K_new^-1`.
    back: DMat3,
}

impl SourceMap {
    pub fn new(camera: Camera, rot: DMat3, projection: &[[f64; 4]; 3]) -> Self {
        Self {
            camera,
            back: rot.transpose() * projection_matrix3(projection).inverse(),
        }
    }

    /// Source pixel of rectified pixel `(u, v)`; `None` when its ray points behind the camera.
    pub fn source(&self, u: f64, v: f64) -> Option<(f64, f64)> {
        self.camera.project(self.back * DVec3::new(u, v, 1.0))
    }
}

/// Bits of sub-pixel position in a [`RemapTable`] (1/128 px).
const FRAC_BITS: u32 = 7;
const ONE: i64 = 1 << FRAC_BITS;
/// Bits of the bilinear weights: they sum to `1 << WEIGHT_BITS`.
const WEIGHT_BITS: u32 = 2 * FRAC_BITS;

#[derive(Clone, Copy, Debug, Default, PartialEq)]
struct Tap {
    /// Pixel index of the top-left pixel of the 2x2 source block.
    base: u32,
    /// Weights of the block's pixels: top-left, top-right, bottom-left, bottom-right.
    w: [u16; 4],
}

/// One camera's remap: for each rectified pixel, a 2x2 source block and its bilinear weights.
#[derive(Clone, Debug)]
pub struct RemapTable {
    src: (usize, usize),
    dst: (usize, usize),
    taps: Vec<Tap>,
}

impl RemapTable {
    /// Samples `map` at every pixel of a `dst` image reading a `src` image (both at least 2x2).
    pub fn new(
        src: (usize, usize),
        dst: (usize, usize),
        map: impl Fn(f64, f64) -> Option<(f64, f64)>,
    ) -> Result<Self> {
        let (sw, sh) = src;
        if sw < 2 || sh < 2 || dst.0 == 0 || dst.1 == 0 {
            return Err(GeomError::Shape(format!(
                "remap: source {sw}x{sh} (at least 2x2), destination {}x{}",
                dst.0, dst.1
            )));
        }
        if sw.saturating_mul(sh) > u32::MAX as usize {
            return Err(GeomError::Shape(format!(
                "remap: source {sw}x{sh} too large"
            )));
        }
        let mut taps = Vec::with_capacity(dst.0 * dst.1);
        for v in 0..dst.1 {
            for u in 0..dst.0 {
                let tap = match map(u as f64, v as f64) {
                    Some((x, y)) if x.is_finite() && y.is_finite() => tap_at(x, y, sw, sh),
                    _ => Tap::default(),
                };
                taps.push(tap);
            }
        }
        Ok(Self { src, dst, taps })
    }

    pub fn source_size(&self) -> (usize, usize) {
        self.src
    }

    pub fn size(&self) -> (usize, usize) {
        self.dst
    }

    /// Remaps an interleaved 8-bit image of `channels` channels (1 to 4): `src` is
    /// `source_size` pixels, `dst` is `size` pixels.
    pub fn remap(&self, src: &[u8], channels: usize, dst: &mut [u8]) -> Result<()> {
        let (sn, dn) = (self.src.0 * self.src.1, self.dst.0 * self.dst.1);
        if !(1..=4).contains(&channels) || src.len() != sn * channels || dst.len() != dn * channels
        {
            return Err(GeomError::Shape(format!(
                "remap: {channels} channels, source {} bytes (want {}), destination {} bytes (want {})",
                src.len(),
                sn * channels,
                dst.len(),
                dn * channels
            )));
        }
        match channels {
            1 => self.remap_n::<1>(src, dst),
            2 => self.remap_n::<2>(src, dst),
            3 => self.remap_n::<3>(src, dst),
            _ => self.remap_n::<4>(src, dst),
        }
        Ok(())
    }

    fn remap_n<const C: usize>(&self, src: &[u8], dst: &mut [u8]) {
        let stride = self.src.0 * C;
        let round = 1u32 << (WEIGHT_BITS - 1);
        for (out, tap) in dst.chunks_exact_mut(C).zip(&self.taps) {
            let b = tap.base as usize * C;
            let top = &src[b..b + 2 * C];
            let bottom = &src[b + stride..b + stride + 2 * C];
            let [w0, w1, w2, w3] = tap.w.map(u32::from);
            for c in 0..C {
                let v = w0 * top[c] as u32
                    + w1 * top[C + c] as u32
                    + w2 * bottom[c] as u32
                    + w3 * bottom[C + c] as u32;
                out[c] = ((v + round) >> WEIGHT_BITS) as u8;
            }
        }
    }
}

/// The tap of source position `(x, y)`: its 2x2 block clamped inside the image, the weights of
/// neighbours outside the image dropped (they are black).
fn tap_at(x: f64, y: f64, sw: usize, sh: usize) -> Tap {
    // Far outside: no neighbour inside (and no overflow below).
    if x <= -1.0 || y <= -1.0 || x >= sw as f64 || y >= sh as f64 {
        return Tap::default();
    }
    let (qx, qy) = (
        (x * ONE as f64).round() as i64,
        (y * ONE as f64).round() as i64,
    );
    let (x0, y0) = (qx.div_euclid(ONE), qy.div_euclid(ONE));
    let (fx, fy) = (qx.rem_euclid(ONE), qy.rem_euclid(ONE));
    let bx = x0.clamp(0, sw as i64 - 2);
    let by = y0.clamp(0, sh as i64 - 2);
    let mut w = [0u16; 4];
    for (j, wy) in [(0, ONE - fy), (1, fy)] {
        for (i, wx) in [(0, ONE - fx), (1, fx)] {
            let (px, py) = (x0 + i, y0 + j);
            if px < 0 || py < 0 || px >= sw as i64 || py >= sh as i64 || wx * wy == 0 {
                continue;
            }
            let slot = ((py - by) * 2 + (px - bx)) as usize;
            w[slot] += (wx * wy) as u16;
        }
    }
    Tap {
        base: (by as usize * sw + bx as usize) as u32,
        w,
    }
}

/// Both cameras' remap tables and the rectified rig, computed once from a calibration.
#[derive(Clone, Debug)]
pub struct Rectifier {
    left: RemapTable,
    right: RemapTable,
    rig: RectifiedRig,
    rectification: Rectification,
}

impl Rectifier {
    /// Tables for source images of `image_size`; the rectified size is the file's (KITTI
    /// `S_rect`) or the source size. Checks the size against the calibration's.
    pub fn new(calib: &StereoCalib, image_size: (usize, usize)) -> Result<Self> {
        calib.check_image_size("the image", image_size.0, image_size.1)?;
        let rect = calib.rectification(image_size)?;
        let out = calib.rectified_size.unwrap_or(image_size);
        let lm = SourceMap::new(calib.left, rect.r1, &rect.p1);
        let rm = SourceMap::new(calib.right, rect.r2, &rect.p2);
        let (left, right) = join(
            || RemapTable::new(image_size, out, |u, v| lm.source(u, v)),
            || RemapTable::new(image_size, out, |u, v| rm.source(u, v)),
        );
        Ok(Self {
            left: left?,
            right: right?,
            rig: RectifiedRig::of(&rect, out),
            rectification: rect,
        })
    }

    pub fn rig(&self) -> &RectifiedRig {
        &self.rig
    }

    pub fn rectification(&self) -> &Rectification {
        &self.rectification
    }

    pub fn tables(&self) -> (&RemapTable, &RemapTable) {
        (&self.left, &self.right)
    }

    /// Rectifies one pair of interleaved 8-bit images (`channels` 1 to 4) into the caller's
    /// buffers, the two cameras on two threads (rayon). Allocates nothing.
    pub fn rectify_pair(
        &self,
        left: &[u8],
        right: &[u8],
        channels: usize,
        left_out: &mut [u8],
        right_out: &mut [u8],
    ) -> Result<()> {
        let (a, b) = join(
            || self.left.remap(left, channels, left_out),
            || self.right.remap(right, channels, right_out),
        );
        a.and(b)
    }

    /// Rectifies an RGB pair into new images.
    pub fn rectify_rgb(
        &self,
        left: &image::RgbImage,
        right: &image::RgbImage,
    ) -> Result<(image::RgbImage, image::RgbImage)> {
        let (w, h) = self.left.size();
        let mut lo = image::RgbImage::new(w as u32, h as u32);
        let mut ro = image::RgbImage::new(w as u32, h as u32);
        self.rectify_pair(left.as_raw(), right.as_raw(), 3, &mut lo, &mut ro)?;
        Ok((lo, ro))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cam(f: f64, cx: f64, cy: f64, dist: Distortion) -> Camera {
        Camera {
            k: DMat3::from_cols(
                DVec3::new(f, 0.0, 0.0),
                DVec3::new(0.0, f * 1.002, 0.0),
                DVec3::new(cx, cy, 1.0),
            ),
            dist,
        }
    }

    fn calib(r: DMat3, t: DVec3, d: Distortion) -> StereoCalib {
        StereoCalib {
            left: cam(300.0, 80.0, 40.0, d),
            right: cam(305.0, 78.0, 42.0, d),
            extrinsics: Some((r, t)),
            image_size: Some((160, 80)),
            rectified_size: None,
            rectification: None,
            source: "test.yml".into(),
            size_field: "image_width, image_height".into(),
        }
    }

    #[test]
    fn distortion_inverse_round_trips() {
        let d = Distortion {
            k1: -0.3,
            k2: 0.1,
            p1: 0.001,
            p2: -0.002,
            k3: -0.01,
        };
        for &(x, y) in &[(0.0, 0.0), (0.3, -0.2), (-0.5, 0.25)] {
            let (xd, yd) = d.apply(x, y);
            let (xu, yu) = d.remove(xd, yd);
            assert!((xu - x).abs() < 1e-10 && (yu - y).abs() < 1e-10, "{x} {y}");
        }
        assert_eq!(
            Distortion::from_coefficients(&[0.1, 0.2, 0.3, 0.4])
                .unwrap()
                .k3,
            0.0
        );
        assert!(Distortion::from_coefficients(&[0.1, 0.2, 0.3]).is_err());
        assert!(Distortion::from_coefficients(&[0.1, 0.2, 0.3, 0.4, 0.5, 0.0, 0.0, 0.0]).is_ok());
        assert!(Distortion::from_coefficients(&[0.1, 0.2, 0.3, 0.4, 0.5, 0.1, 0.0, 0.0]).is_err());
    }

    #[test]
    fn bouguet_makes_rows_parallel_to_the_baseline() {
        let r = DMat3::from_euler(glam::EulerRot::XYZ, 0.01, -0.02, 0.005);
        let t = DVec3::new(-0.5, 0.02, 0.01);
        let c = calib(r, t, Distortion::default());
        let rect = c.rectification((160, 80)).unwrap();
        assert!(is_rotation(&rect.r1) && is_rotation(&rect.r2));
        // The right camera's centre, seen in the rectified left frame, lies on +x at |T|.
        let centre_right = -(r.transpose() * t);
        let c2 = rect.r1 * centre_right;
        assert!((c2.x - t.length()).abs() < 1e-12 && c2.y.abs() < 1e-12 && c2.z.abs() < 1e-12);
        // Both rectified frames have one orientation: R2 R = R1.
        let e = (rect.r2 * r - rect.r1).to_cols_array();
        assert!(e.iter().all(|v| v.abs() < 1e-12));
        let rig = RectifiedRig::of(&rect, (160, 80));
        assert!((rig.baseline_m - t.length()).abs() < 1e-12);
        assert_eq!(rig.cx, rig.cx_right);
        assert_eq!(rig.focal_px, 300.0 * 1.002);
    }

    #[test]
    fn bad_extrinsics_are_refused_naming_the_field() {
        let d = Distortion::default();
        let e = calib(DMat3::IDENTITY * 1.1, DVec3::new(-0.5, 0.0, 0.0), d)
            .rectification((160, 80))
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("test.yml") && e.contains("R: not a rotation"),
            "{e}"
        );
        let e = calib(DMat3::IDENTITY, DVec3::new(0.5, 0.0, 0.0), d)
            .rectification((160, 80))
            .unwrap_err()
            .to_string();
        assert!(e.contains("T: "), "{e}");
        let e = Rectifier::new(
            &calib(DMat3::IDENTITY, DVec3::new(-0.5, 0.0, 0.0), d),
            (100, 80),
        )
        .unwrap_err()
        .to_string();
        assert!(
            e.contains("test.yml: image_width, image_height: calibrated for 160x80"),
            "{e}"
        );
    }

    #[test]
    fn an_ideal_rig_remaps_to_itself() {
        let mut c = calib(
            DMat3::IDENTITY,
            DVec3::new(-0.5, 0.0, 0.0),
            Distortion::default(),
        );
        c.right = c.left;
        c.left.k.y_axis.y = c.left.k.x_axis.x;
        c.right.k.y_axis.y = c.right.k.x_axis.x;
        let rect = Rectifier::new(&c, (160, 80)).unwrap();
        assert!((rect.rig().cx - 80.0).abs() < 1e-9 && (rect.rig().cy - 40.0).abs() < 1e-9);
        let img: Vec<u8> = (0..160 * 80 * 3).map(|i| (i * 7 % 251) as u8).collect();
        let (mut l, mut r) = (vec![0; img.len()], vec![0; img.len()]);
        rect.rectify_pair(&img, &img, 3, &mut l, &mut r).unwrap();
        assert_eq!(l, img);
        assert_eq!(r, img);
    }

    #[test]
    fn table_matches_float_bilinear_reference() {
        let r = DMat3::from_euler(glam::EulerRot::XYZ, 0.01, -0.015, 0.004);
        let d = Distortion {
            k1: -0.25,
            k2: 0.08,
            p1: 0.001,
            p2: -0.0005,
            k3: 0.0,
        };
        let c = calib(r, DVec3::new(-0.5, 0.01, 0.0), d);
        let rect = Rectifier::new(&c, (160, 80)).unwrap();
        let (w, h) = (160usize, 80usize);
        // A smooth grey texture, so the 1/128 px position rounding moves values by under a level.
        let src: Vec<u8> = (0..w * h)
            .map(|i| {
                let (x, y) = ((i % w) as f64, (i / w) as f64);
                (127.5 + 100.0 * (x * 0.11).sin() * (y * 0.07).cos()) as u8
            })
            .collect();
        let mut out = vec![0u8; w * h];
        rect.tables().0.remap(&src, 1, &mut out).unwrap();
        let rr = rect.rectification();
        let map = SourceMap::new(c.left, rr.r1, &rr.p1);
        let px = |x: i64, y: i64| -> f64 {
            if x < 0 || y < 0 || x >= w as i64 || y >= h as i64 {
                0.0
            } else {
                src[y as usize * w + x as usize] as f64
            }
        };
        let mut worst = 0.0f64;
        for v in 0..h {
            for u in 0..w {
                let want = match map.source(u as f64, v as f64) {
                    Some((x, y)) if x > -1.0 && y > -1.0 && x < w as f64 && y < h as f64 => {
                        let (x0, y0) = (x.floor(), y.floor());
                        let (fx, fy) = (x - x0, y - y0);
                        let (x0, y0) = (x0 as i64, y0 as i64);
                        (1.0 - fy) * ((1.0 - fx) * px(x0, y0) + fx * px(x0 + 1, y0))
                            + fy * ((1.0 - fx) * px(x0, y0 + 1) + fx * px(x0 + 1, y0 + 1))
                    }
                    _ => 0.0,
                };
                worst = worst.max((out[v * w + u] as f64 - want).abs());
            }
        }
        assert!(worst <= 1.5, "largest difference {worst} levels");
        assert!(rect.tables().0.remap(&src, 3, &mut out).is_err());
    }
}
