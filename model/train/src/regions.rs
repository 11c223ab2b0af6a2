//! Where a matcher's D1 errors lie: the D1 outliers of Sec 5.1 split by the kind of pixel
//! (outside the right view, occluded, beside a depth edge, textureless, the rest) and by the
//! ground-truth disparity.
//!
//! A diagnostic, not a metric of the paper: D1-all says how many pixels are wrong, this says
//! which, so that the work goes where the points are. Each pixel with ground truth falls into
//! exactly one region, in this order of precedence:
//! * **out of view**: `x < d_gt`, its match lies left of the right image (no matcher can see it);
//! * **occluded**: the occlusion mask's other pixels;
//! * **depth edge**: within [`EDGE_RADIUS`] px of a ground-truth depth discontinuity (a step of
//!   more than 1 px between 4-neighbours): where a coarse matcher's blur shows;
//! * **textureless**: the mean absolute horizontal grey gradient over a
//!   `(2 * TEXTURE_RADIUS + 1)^2` window is below [`TEXTURE_MIN`] grey levels a pixel;
//! * **interior**: the rest, textured surfaces away from edges.
//!
//! Meant for dense, exact ground truth (the synthetic world): on sparse or noisy labels, such as
//! the classical matcher's proxy labels, almost every labelled pixel lies beside a step.

use gousm_model::error::{ModelError, Result};
use gousm_model::plane::{DisparityMap, Mask, Plane};
use image::RgbImage;

/// Half-width of the band around a depth discontinuity, px (half of a 1/8-resolution cell).
pub const EDGE_RADIUS: usize = 4;
/// A step of more than this many pixels of disparity between 4-neighbours is a depth edge.
pub const EDGE_STEP: f32 = 1.0;
/// Half-width of the texture window, px.
pub const TEXTURE_RADIUS: usize = 4;
/// Below this mean |horizontal grey gradient| (grey levels a pixel) a window is textureless.
pub const TEXTURE_MIN: f32 = 2.0;

/// The regions, in their order of precedence.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Region {
    OutOfView = 0,
    Occluded = 1,
    DepthEdge = 2,
    Textureless = 3,
    Interior = 4,
}

impl Region {
    pub const ALL: [Region; 5] = [
        Region::OutOfView,
        Region::Occluded,
        Region::DepthEdge,
        Region::Textureless,
        Region::Interior,
    ];

    pub fn name(self) -> &'static str {
        match self {
            Region::OutOfView => "out of view",
            Region::Occluded => "occluded",
            Region::DepthEdge => "depth edge",
            Region::Textureless => "textureless",
            Region::Interior => "interior",
        }
    }
}

/// Upper bounds of the ground-truth disparity bins, px (the last bin is open).
pub const DISPARITY_BINS: [f32; 4] = [8.0, 24.0, 48.0, 96.0];

/// Pixel and D1-outlier counts per region and per disparity bin.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct RegionBreakdown {
    pixels: [u64; 5],
    outliers: [u64; 5],
    bin_pixels: [u64; 5],
    bin_outliers: [u64; 5],
}

/// The D1 outlier rule of Sec 5.1 (KITTI 2015): more than 3 px and more than 5 % off.
fn is_outlier(pred: f32, gt: f32) -> bool {
    let p = if pred.is_finite() { pred } else { 0.0 };
    let e = (p - gt).abs();
    e > 3.0 && e > 0.05 * gt
}

fn has_gt(g: f32) -> bool {
    g.is_finite() && g > 0.0
}

/// 1 where a pixel lies within `EDGE_RADIUS` (Chebyshev) of a depth discontinuity of `gt`.
fn depth_edge_band(gt: &DisparityMap) -> Mask {
    let (w, h) = (gt.width, gt.height);
    let mut step = Mask::new(w, h);
    let jump = |a: f32, b: f32| has_gt(a) && has_gt(b) && (a - b).abs() > EDGE_STEP;
    for y in 0..h {
        for x in 0..w {
            let g = gt.get(x, y);
            if (x + 1 < w && jump(g, gt.get(x + 1, y))) || (y + 1 < h && jump(g, gt.get(x, y + 1)))
            {
                step.set(x, y, 1);
                if x + 1 < w {
                    step.set(x + 1, y, 1);
                }
                if y + 1 < h {
                    step.set(x, y + 1, 1);
                }
            }
        }
    }
    dilate(&step, EDGE_RADIUS)
}

/// Square dilation of a 0/1 mask by `r` (separable: rows, then columns).
fn dilate(m: &Mask, r: usize) -> Mask {
    let (w, h) = (m.width, m.height);
    let mut rows = Mask::new(w, h);
    for y in 0..h {
        for x in 0..w {
            let lo = x.saturating_sub(r);
            let hi = (x + r).min(w - 1);
            if (lo..=hi).any(|i| m.get(i, y) != 0) {
                rows.set(x, y, 1);
            }
        }
    }
    let mut out = Mask::new(w, h);
    for y in 0..h {
        let lo = y.saturating_sub(r);
        let hi = (y + r).min(h - 1);
        for x in 0..w {
            if (lo..=hi).any(|j| rows.get(x, j) != 0) {
                out.set(x, y, 1);
            }
        }
    }
    out
}

/// Mean |horizontal grey gradient| over the `TEXTURE_RADIUS` window of every pixel (window
/// clipped at the borders), from an integral image.
fn texture(left: &RgbImage) -> Plane<f32> {
    let (w, h) = (left.width() as usize, left.height() as usize);
    let grey = |x: usize, y: usize| {
        let p = left.get_pixel(x as u32, y as u32).0;
        0.299 * p[0] as f64 + 0.587 * p[1] as f64 + 0.114 * p[2] as f64
    };
    // integral[(y + 1) * (w + 1) + x + 1] = sum of |grad| over [0, x] x [0, y].
    let mut integral = vec![0.0f64; (w + 1) * (h + 1)];
    for y in 0..h {
        let mut row = 0.0;
        for x in 0..w {
            if x + 1 < w {
                row += (grey(x + 1, y) - grey(x, y)).abs();
            }
            integral[(y + 1) * (w + 1) + x + 1] = integral[y * (w + 1) + x + 1] + row;
        }
    }
    let r = TEXTURE_RADIUS;
    let mut out = Plane::filled(w, h, 0.0f32);
    for y in 0..h {
        let (y0, y1) = (y.saturating_sub(r), (y + r + 1).min(h));
        for x in 0..w {
            let (x0, x1) = (x.saturating_sub(r), (x + r + 1).min(w));
            let s = integral[y1 * (w + 1) + x1]
                - integral[y0 * (w + 1) + x1]
                - integral[y1 * (w + 1) + x0]
                + integral[y0 * (w + 1) + x0];
            out.set(x, y, (s / ((y1 - y0) * (x1 - x0)) as f64) as f32);
        }
    }
    out
}

/// The region of every pixel of a sample (meaningful where `gt` has a value).
pub fn classify(gt: &DisparityMap, occ: &Mask, left: &RgbImage) -> Result<Plane<u8>> {
    let (w, h) = (gt.width, gt.height);
    if !gt.same_size(occ) || left.width() as usize != w || left.height() as usize != h {
        return Err(ModelError::Invalid(format!(
            "region breakdown: ground truth {w}x{h}, mask {}x{}, image {}x{}",
            occ.width,
            occ.height,
            left.width(),
            left.height()
        )));
    }
    let edges = depth_edge_band(gt);
    let tex = texture(left);
    let mut out = Plane::filled(w, h, Region::Interior as u8);
    for y in 0..h {
        for x in 0..w {
            let g = gt.get(x, y);
            let region = if (x as f32) < g {
                Region::OutOfView
            } else if occ.get(x, y) != 0 {
                Region::Occluded
            } else if edges.get(x, y) != 0 {
                Region::DepthEdge
            } else if tex.get(x, y) < TEXTURE_MIN {
                Region::Textureless
            } else {
                Region::Interior
            };
            out.set(x, y, region as u8);
        }
    }
    Ok(out)
}

fn bin_of(gt: f32) -> usize {
    DISPARITY_BINS
        .iter()
        .position(|&b| gt < b)
        .unwrap_or(DISPARITY_BINS.len())
}

impl RegionBreakdown {
    /// Counts one prediction against its ground truth.
    pub fn add(
        &mut self,
        pred: &DisparityMap,
        gt: &DisparityMap,
        occ: &Mask,
        left: &RgbImage,
    ) -> Result<()> {
        if !pred.same_size(gt) {
            return Err(ModelError::Invalid(format!(
                "region breakdown: prediction {}x{}, ground truth {}x{}",
                pred.width, pred.height, gt.width, gt.height
            )));
        }
        let regions = classify(gt, occ, left)?;
        for ((&p, &g), &r) in pred.data.iter().zip(&gt.data).zip(&regions.data) {
            if !has_gt(g) {
                continue;
            }
            let bad = u64::from(is_outlier(p, g));
            self.pixels[r as usize] += 1;
            self.outliers[r as usize] += bad;
            let b = bin_of(g);
            self.bin_pixels[b] += 1;
            self.bin_outliers[b] += bad;
        }
        Ok(())
    }

    fn total(&self) -> (u64, u64) {
        (self.pixels.iter().sum(), self.outliers.iter().sum())
    }

    /// D1-all over every counted pixel, percent.
    pub fn d1_all(&self) -> f64 {
        let (n, bad) = self.total();
        pct(bad, n)
    }

    /// (share of the pixels, D1 within the region, points of D1-all), percent.
    pub fn region(&self, r: Region) -> (f64, f64, f64) {
        let (n, _) = self.total();
        let i = r as usize;
        (
            pct(self.pixels[i], n),
            pct(self.outliers[i], self.pixels[i]),
            pct(self.outliers[i], n),
        )
    }

    /// Markdown: one row per region, then one per disparity bin.
    pub fn markdown(&self) -> String {
        let (n, _) = self.total();
        let mut s =
            String::from("| pixels | share | D1 within | points of D1-all |\n|---|---|---|---|\n");
        for r in Region::ALL {
            let (share, d1, pts) = self.region(r);
            s += &format!("| {} | {share:.2} % | {d1:.2} % | {pts:.2} |\n", r.name());
        }
        let mut lo = 0.0;
        for (b, hi) in DISPARITY_BINS.iter().map(Some).chain([None]).enumerate() {
            let name = match hi {
                Some(hi) => format!("disparity {lo}..{hi} px"),
                None => format!("disparity {lo}+ px"),
            };
            s += &format!(
                "| {name} | {:.2} % | {:.2} % | {:.2} |\n",
                pct(self.bin_pixels[b], n),
                pct(self.bin_outliers[b], self.bin_pixels[b]),
                pct(self.bin_outliers[b], n)
            );
            lo = hi.copied().unwrap_or(lo);
        }
        s += &format!(
            "| all | 100 % | {:.2} % | {:.2} |\n",
            self.d1_all(),
            self.d1_all()
        );
        s
    }
}

fn pct(a: u64, b: u64) -> f64 {
    if b == 0 {
        0.0
    } else {
        100.0 * a as f64 / b as f64
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A 40x12 scene: background at 2 px, a 10-px-wide box at 8 px over x in 20..30, a texture
    /// of alternating columns (|horizontal gradient| 160 everywhere).
    fn scene() -> (DisparityMap, Mask, RgbImage) {
        let (w, h) = (40, 12);
        let mut gt = DisparityMap::filled(w, h, 2.0);
        for y in 0..h {
            for x in 20..30 {
                gt.set(x, y, 8.0);
            }
        }
        let occ = Mask::new(w, h);
        let left = RgbImage::from_fn(w as u32, h as u32, |x, _| {
            let v = if x % 2 == 0 { 40 } else { 200 };
            image::Rgb([v, v, v])
        });
        (gt, occ, left)
    }

    #[test]
    fn regions_follow_their_definitions() {
        let (gt, mut occ, left) = scene();
        occ.set(12, 5, 1);
        let r = classify(&gt, &occ, &left).unwrap();
        // x < d: the first two columns of the background see nothing in the right view.
        assert_eq!(r.get(0, 8), Region::OutOfView as u8);
        assert_eq!(r.get(1, 8), Region::OutOfView as u8);
        assert_eq!(r.get(12, 5), Region::Occluded as u8);
        // The steps lie between x = 19/20 and 29/30; both pixels of a step are on the edge,
        // and the band reaches EDGE_RADIUS beyond them.
        assert_eq!(r.get(19 - EDGE_RADIUS, 8), Region::DepthEdge as u8);
        assert_eq!(r.get(18 - EDGE_RADIUS, 8), Region::Interior as u8);
        assert_eq!(r.get(30 + EDGE_RADIUS, 8), Region::DepthEdge as u8);
        assert_eq!(r.get(31 + EDGE_RADIUS, 8), Region::Interior as u8);
        assert_eq!(r.get(25, 0), Region::DepthEdge as u8);
        // The same geometry on a flat grey image: away from the edges it is textureless.
        let flat = RgbImage::from_pixel(40, 12, image::Rgb([90, 90, 90]));
        let r = classify(&gt, &Mask::new(40, 12), &flat).unwrap();
        assert_eq!(r.get(10, 6), Region::Textureless as u8);
    }

    #[test]
    fn counts_match_a_hand_count() {
        let (gt, occ, left) = scene();
        let mut pred = gt.clone();
        // Five outliers: one out of view, two beside the edge (one of them a NaN, counted as
        // 0), two in the interior; and an error below the threshold (2.9 px) that must not count.
        pred.set(0, 8, 9.0);
        pred.set(21, 8, 1.0);
        pred.set(25, 9, f32::NAN);
        pred.set(10, 8, 7.0);
        pred.set(11, 9, 9.0);
        pred.set(12, 9, 2.0 + 2.9);
        let mut b = RegionBreakdown::default();
        b.add(&pred, &gt, &occ, &left).unwrap();
        let n = (40 * 12) as f64;
        assert!((b.d1_all() - 500.0 / n).abs() < 1e-9);
        let (_, _, pts) = b.region(Region::DepthEdge);
        assert!((pts - 200.0 / n).abs() < 1e-9);
        let (_, _, pts) = b.region(Region::Interior);
        assert!((pts - 200.0 / n).abs() < 1e-9);
        let (share, d1, _) = b.region(Region::OutOfView);
        // Out of view: columns 0, 1 of the background (d = 2), all 12 rows.
        assert!((share - 100.0 * 24.0 / n).abs() < 1e-9);
        assert!((d1 - 100.0 / 24.0).abs() < 1e-9);
        // Bins: 2 px (bin 0) holds three outliers, 8 px (bin 1, 8..24) two.
        assert_eq!(b.bin_outliers, [3, 2, 0, 0, 0]);
        assert_eq!(b.bin_pixels[1], 120);
    }

    #[test]
    fn sizes_must_agree() {
        let (gt, occ, left) = scene();
        let pred = DisparityMap::new(39, 12);
        let mut b = RegionBreakdown::default();
        assert!(b.add(&pred, &gt, &occ, &left).is_err());
        assert!(classify(&gt, &Mask::new(40, 11), &left).is_err());
    }
}
