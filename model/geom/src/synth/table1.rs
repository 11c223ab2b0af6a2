//! Paper Table 1 (Sec 3.2): how much of the image is occluded and how much of the L1
//! reconstruction error comes from there, when the right image is warped to the left view with
//! the ground-truth disparity.
//!
//! Per left pixel with a GT value (sky, `d = 0`, has none and is left out, as the paper's
//! SceneFlow has no sky without disparity), the right image is sampled at `(u - d, v)` with
//! linear interpolation (border clamped, as a bilinear sampler with border padding does for
//! left-exclusive pixels), and the error is `|I - I~|` averaged over the three channels on the
//! 0-255 scale. "Occluded" is the exact ray-cast mask (occluded + left-exclusive).

use image::RgbImage;

use super::{SynthConfig, render_pair};
use crate::plane::{DisparityMap, Mask};

/// Right image warped into the left view with `disp`: per pixel RGB on the 0-255 scale.
pub fn warp_right_to_left(right: &RgbImage, disp: &DisparityMap) -> Vec<[f32; 3]> {
    let (w, h) = (disp.width, disp.height);
    let mut out = vec![[0.0; 3]; w * h];
    if right.width() as usize != w || right.height() as usize != h || w == 0 {
        return out;
    }
    let raw = right.as_raw();
    for y in 0..h {
        for x in 0..w {
            let xs = (x as f32 - disp.get(x, y)).clamp(0.0, (w - 1) as f32);
            let x0 = xs.floor() as usize;
            let x1 = (x0 + 1).min(w - 1);
            let a = xs - x0 as f32;
            let p0 = &raw[(y * w + x0) * 3..(y * w + x0) * 3 + 3];
            let p1 = &raw[(y * w + x1) * 3..(y * w + x1) * 3 + 3];
            let o = &mut out[y * w + x];
            for c in 0..3 {
                o[c] = p0[c] as f32 * (1.0 - a) + p1[c] as f32 * a;
            }
        }
    }
    out
}

/// Sum of per-pixel errors and the pixel count of one region.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Region {
    pub pixels: u64,
    pub error_sum: f64,
}

impl Region {
    pub fn mean(&self) -> f64 {
        if self.pixels == 0 {
            0.0
        } else {
            self.error_sum / self.pixels as f64
        }
    }
}

/// Table 1 accumulators over a set of pairs.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Table1 {
    pub pairs: usize,
    /// All pixels marked 1 in the ray-cast mask (occluded or left-exclusive).
    pub occluded: Region,
    /// Of those, the left-exclusive ones (`u - d < 0`).
    pub exclusive: Region,
    pub non_occluded: Region,
    /// Pixels without GT (sky), left out of the table.
    pub no_gt: u64,
}

impl Table1 {
    /// Adds one pair's left image, right image, GT disparity and occlusion mask.
    pub fn add(&mut self, left: &RgbImage, right: &RgbImage, disp: &DisparityMap, occ: &Mask) {
        let warped = warp_right_to_left(right, disp);
        let w = disp.width;
        let raw = left.as_raw();
        if raw.len() != warped.len() * 3 || !disp.same_size(occ) {
            return;
        }
        self.pairs += 1;
        for (i, wp) in warped.iter().enumerate() {
            let d = disp.data[i];
            if !(d.is_finite() && d > 0.0) {
                self.no_gt += 1;
                continue;
            }
            let l = &raw[i * 3..i * 3 + 3];
            let e = (0..3)
                .map(|c| (l[c] as f64 - wp[c] as f64).abs())
                .sum::<f64>()
                / 3.0;
            let region = if occ.data[i] != 0 {
                if ((i % w) as f32) - d < 0.0 {
                    self.exclusive.pixels += 1;
                    self.exclusive.error_sum += e;
                }
                &mut self.occluded
            } else {
                &mut self.non_occluded
            };
            region.pixels += 1;
            region.error_sum += e;
        }
    }

    fn total(&self) -> (u64, f64) {
        (
            self.occluded.pixels + self.non_occluded.pixels,
            self.occluded.error_sum + self.non_occluded.error_sum,
        )
    }

    /// Share of the total error (0-1) coming from `r`.
    pub fn error_share(&self, r: &Region) -> f64 {
        let (_, e) = self.total();
        if e > 0.0 { r.error_sum / e } else { 0.0 }
    }

    /// Share of the area with GT (0-1) covered by `r`.
    pub fn area_share(&self, r: &Region) -> f64 {
        let (n, _) = self.total();
        if n > 0 {
            r.pixels as f64 / n as f64
        } else {
            0.0
        }
    }

    /// The table in the paper's layout (Markdown), with the left-exclusive part as an extra row.
    pub fn to_markdown(&self) -> String {
        let row = |name: &str, r: &Region| {
            format!(
                "| {name} | {:.2} | {:.2}% | {:.2}% |\n",
                r.mean(),
                100.0 * self.error_share(r),
                100.0 * self.area_share(r)
            )
        };
        let ratio = |a: f64, b: f64| if b > 0.0 { a / b } else { f64::NAN };
        let (o, n) = (&self.occluded, &self.non_occluded);
        let mut s = String::from("| | Mean Error | Total Error | Area |\n|---|---|---|---|\n");
        s += &row("Occluded", o);
        s += &row("(of which left-exclusive)", &self.exclusive);
        s += &row("Non-Occluded", n);
        s += &format!(
            "| Occluded / Non-occluded | {:.2} | {:.2} | {:.2} |\n",
            ratio(o.mean(), n.mean()),
            ratio(o.error_sum, n.error_sum),
            ratio(o.pixels as f64, n.pixels as f64)
        );
        s
    }
}

/// Table 1 over `count` pairs from [`render_pair`] with seeds `seed, seed+1, ...`.
pub fn table1(cfg: &SynthConfig, seed: u64, count: usize) -> Table1 {
    let mut t = Table1::default();
    for i in 0..count as u64 {
        let s = render_pair(cfg, seed.wrapping_add(i));
        t.add(&s.left, &s.right, &s.disparity, &s.occlusion);
    }
    t
}
