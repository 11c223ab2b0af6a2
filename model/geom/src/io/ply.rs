//! Point clouds from disparity: binary little-endian PLY with colour.
//!
//! Geometry (the rectified left camera, the frame of [`crate::synth`] and of OpenCV): x right,
//! y down, z forward, metres, origin at the left camera centre. A left pixel `(u, v)` (pixel centres
//! at integer coordinates) with disparity `d > 0` is the point
//! `Z = f B / d`, `X = (u - cx) Z / f`, `Y = (v - cy) Z / f`.
//! Pixels with no value (`d <= 0` or non-finite) give no point.
//!
//! File layout: `ply`, `format binary_little_endian 1.0`, one `element vertex N` with
//! `float x`, `float y`, `float z`, `uchar red`, `uchar green`, `uchar blue` (15 bytes a point),
//! which every PLY reader (MeshLab, CloudCompare, Open3D, PCL) takes.

use std::fs;
use std::io::{BufWriter, Write};
use std::path::Path;

use image::RgbImage;

use crate::error::{GeomError, Result};
use crate::plane::DisparityMap;

/// Intrinsics and baseline of a rectified stereo rig.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct StereoRig {
    /// Focal length in pixels.
    pub focal_px: f32,
    /// Baseline in metres (right camera at `+baseline_m` on x).
    pub baseline_m: f32,
    /// Principal point in pixels.
    pub cx: f32,
    pub cy: f32,
}

impl StereoRig {
    /// The synthetic world's default rig (`crate::synth::SynthConfig::default`) at another image
    /// size, the way `gousm synth --width` scales it: focal length 370 px per 640 px of width
    /// (the same field of view), baseline 0.54 m, principal point at the image centre
    /// `((w - 1) / 2, (h - 1) / 2)`.
    pub fn synthetic(width: usize, height: usize) -> Self {
        let d = crate::synth::SynthConfig::default();
        Self {
            focal_px: d.focal_px * width as f32 / d.width as f32,
            baseline_m: d.baseline_m,
            cx: (width as f32 - 1.0) * 0.5,
            cy: (height as f32 - 1.0) * 0.5,
        }
    }

    /// Checks that focal length and baseline are finite and positive and the principal point finite.
    pub fn validate(&self) -> Result<()> {
        let ok = self.focal_px.is_finite()
            && self.focal_px > 0.0
            && self.baseline_m.is_finite()
            && self.baseline_m > 0.0
            && self.cx.is_finite()
            && self.cy.is_finite();
        if ok {
            Ok(())
        } else {
            Err(GeomError::Invalid(format!(
                "stereo rig: focal {} px, baseline {} m, principal point ({}, {}): focal and \
                 baseline must be > 0, all finite",
                self.focal_px, self.baseline_m, self.cx, self.cy
            )))
        }
    }

    /// The point seen at left pixel `(u, v)` with disparity `d`, `None` for no value.
    pub fn point(&self, u: f32, v: f32, d: f32) -> Option<[f32; 3]> {
        if !(d.is_finite() && d > 0.0) {
            return None;
        }
        let z = self.focal_px * self.baseline_m / d;
        let s = z / self.focal_px;
        Some([(u - self.cx) * s, (v - self.cy) * s, z])
    }
}

/// One point of a cloud: position in metres, colour in 8-bit sRGB.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct CloudPoint {
    pub xyz: [f32; 3],
    pub rgb: [u8; 3],
}

/// Appends to `out` the points of `disp` for which `keep(u, v)` holds and whose depth is at most
/// `max_depth_m`, coloured from `color` (the left image, same size as `disp`). `out` is cleared
/// first and keeps its capacity, so a caller that reuses it allocates nothing in steady state.
pub fn cloud_into(
    disp: &DisparityMap,
    color: &RgbImage,
    rig: &StereoRig,
    max_depth_m: f32,
    mut keep: impl FnMut(usize, usize) -> bool,
    out: &mut Vec<CloudPoint>,
) -> Result<()> {
    rig.validate()?;
    if (color.width() as usize, color.height() as usize) != (disp.width, disp.height) {
        return Err(GeomError::Shape(format!(
            "point cloud: disparity {}x{}, colour image {}x{}",
            disp.width,
            disp.height,
            color.width(),
            color.height()
        )));
    }
    out.clear();
    let rgb = color.as_raw();
    for v in 0..disp.height {
        for (u, &d) in disp.row(v).iter().enumerate() {
            let Some(xyz) = rig.point(u as f32, v as f32, d) else {
                continue;
            };
            if xyz[2] > max_depth_m || !keep(u, v) {
                continue;
            }
            let i = (v * disp.width + u) * 3;
            out.push(CloudPoint {
                xyz,
                rgb: [rgb[i], rgb[i + 1], rgb[i + 2]],
            });
        }
    }
    Ok(())
}

/// Every valid pixel of `disp` nearer than `max_depth_m` (use `f32::INFINITY` for all).
pub fn cloud(
    disp: &DisparityMap,
    color: &RgbImage,
    rig: &StereoRig,
    max_depth_m: f32,
) -> Result<Vec<CloudPoint>> {
    let mut out = Vec::new();
    cloud_into(disp, color, rig, max_depth_m, |_, _| true, &mut out)?;
    Ok(out)
}

/// Bytes of one point in the file.
pub const PLY_POINT_BYTES: usize = 15;

/// The PLY header for `n` points (ASCII, ends with `end_header\n`).
pub fn ply_header(n: usize) -> String {
    format!(
        "ply\nformat binary_little_endian 1.0\n\
         comment GOUSM point cloud: metres, left camera frame, x right, y down, z forward\n\
         element vertex {n}\n\
         property float x\nproperty float y\nproperty float z\n\
         property uchar red\nproperty uchar green\nproperty uchar blue\n\
         end_header\n"
    )
}

/// Writes the cloud to `w` (header and binary little-endian data).
pub fn write_ply_to(mut w: impl Write, points: &[CloudPoint]) -> std::io::Result<()> {
    w.write_all(ply_header(points.len()).as_bytes())?;
    let mut rec = [0u8; PLY_POINT_BYTES];
    for p in points {
        for (k, c) in p.xyz.iter().enumerate() {
            rec[k * 4..k * 4 + 4].copy_from_slice(&c.to_le_bytes());
        }
        rec[12..].copy_from_slice(&p.rgb);
        w.write_all(&rec)?;
    }
    w.flush()
}

/// Writes the cloud as a binary little-endian PLY file.
pub fn write_ply(path: impl AsRef<Path>, points: &[CloudPoint]) -> Result<()> {
    let path = path.as_ref();
    let file = fs::File::create(path).map_err(|e| GeomError::io(path, e))?;
    write_ply_to(BufWriter::new(file), points).map_err(|e| GeomError::io(path, e))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn point_follows_the_pinhole_equations() {
        let rig = StereoRig {
            focal_px: 500.0,
            baseline_m: 0.5,
            cx: 100.0,
            cy: 50.0,
        };
        // d = 25 px: Z = 500 * 0.5 / 25 = 10 m; 50 px right of centre = 1 m, 25 px below = 0.5 m.
        assert_eq!(rig.point(150.0, 75.0, 25.0), Some([1.0, 0.5, 10.0]));
        assert_eq!(rig.point(1.0, 1.0, 0.0), None);
        assert_eq!(rig.point(1.0, 1.0, f32::NAN), None);
        let bad = StereoRig {
            baseline_m: 0.0,
            ..rig
        };
        assert!(bad.validate().is_err());
    }

    #[test]
    fn synthetic_rig_scales_with_width() {
        let r = StereoRig::synthetic(1280, 384);
        assert_eq!(r.focal_px, 740.0);
        assert_eq!((r.cx, r.cy), (639.5, 191.5));
        assert_eq!(r.baseline_m, 0.54);
    }

    #[test]
    fn cloud_skips_no_value_far_and_rejected_pixels() {
        let rig = StereoRig::synthetic(4, 2);
        let mut d = DisparityMap::new(4, 2);
        d.data
            .copy_from_slice(&[0.0, 10.0, 0.001, 20.0, 5.0, f32::NAN, 8.0, 9.0]);
        let img = RgbImage::from_fn(4, 2, |x, y| image::Rgb([x as u8, y as u8, 7]));
        let all = cloud(&d, &img, &rig, f32::INFINITY).unwrap();
        assert_eq!(all.len(), 6);
        let near = cloud(&d, &img, &rig, 10.0).unwrap();
        // depth = 2.3125 * 0.54 / d: d = 0.001 is 1249 m away; every other pixel is nearer than 10 m.
        assert_eq!(near.len(), 5);
        let mut out = Vec::new();
        out.push(all[0]);
        // (2, 0) passes the filter but is too far; (2, 1) is kept; `out` is cleared first.
        cloud_into(&d, &img, &rig, 10.0, |u, _| u == 2, &mut out).unwrap();
        assert_eq!(out.len(), 1);
        assert_eq!(out[0].rgb, [2, 1, 7]);
        assert_eq!(out[0].xyz, rig.point(2.0, 1.0, 8.0).unwrap());
        assert!(cloud(&d, &RgbImage::new(3, 2), &rig, 1.0).is_err());
    }

    #[test]
    fn ply_bytes_are_the_header_then_15_byte_records() {
        let pts = [
            CloudPoint {
                xyz: [1.0, -2.0, 3.5],
                rgb: [9, 8, 7],
            },
            CloudPoint {
                xyz: [0.25, 0.0, 100.0],
                rgb: [255, 0, 1],
            },
        ];
        let mut buf = Vec::new();
        write_ply_to(&mut buf, &pts).unwrap();
        let head = ply_header(2);
        assert!(head.contains("element vertex 2\n"));
        assert_eq!(buf.len(), head.len() + 2 * PLY_POINT_BYTES);
        let body = &buf[head.len()..];
        assert_eq!(&body[0..4], &1.0f32.to_le_bytes());
        assert_eq!(&body[4..8], &(-2.0f32).to_le_bytes());
        assert_eq!(&body[12..15], &[9, 8, 7]);
        assert_eq!(&body[23..27], &100.0f32.to_le_bytes());
        assert_eq!(&body[27..30], &[255, 0, 1]);
    }
}
