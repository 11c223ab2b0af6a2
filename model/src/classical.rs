//! A classical stereo baseline, no training: census transform, Hamming matching cost,
//! semi-global aggregation over four paths (the recursion the network's optional aggregation
//! uses, [`crate::ops::semi_global_raw`]; Hirschmüller 2008), winner-take-all and a parabola
//! through the best level and its neighbours for sub-pixel disparity.
//!
//! It is the yardstick for the synthetic world: what matching without learning achieves on
//! the same held-out scenes (`gousm-train validate --classical`), in the family of the
//! semi-global matcher users otherwise pick. Dense output (no left-right check, no
//! interpolation), so every pixel with ground truth counts, as for the network. Not part of
//! the paper, and not a copy of any library's matcher (OpenCV's SGBM uses a
//! Birchfield-Tomasi cost on block sums and five or eight paths).

use crate::error::{ModelError, Result};
use crate::plane::DisparityMap;
use image::RgbImage;

/// Parameters of [`census_sgm`].
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct CensusSgmParams {
    /// Census window radius: a (2r+1)^2 window, `(2r+1)^2 - 1` bits (r <= 3: at most 48).
    pub radius: usize,
    /// Disparities searched: `0..max_disp`.
    pub max_disp: usize,
    /// Penalty of a one-level change along a path, in Hamming distance units.
    pub p1: f32,
    /// Penalty of a larger jump.
    pub p2: f32,
}

impl Default for CensusSgmParams {
    /// 7x7 census (48 bits), 192 levels (the presets' range), P1 7 and P2 84, penalties of
    /// the usual magnitude for a census cost of this many bits (not tuned on any benchmark).
    fn default() -> Self {
        Self {
            radius: 3,
            max_disp: 192,
            p1: 7.0,
            p2: 84.0,
        }
    }
}

/// BT.601 luma of every pixel.
fn luma(img: &RgbImage) -> Vec<f32> {
    img.pixels()
        .map(|p| 0.299 * p[0] as f32 + 0.587 * p[1] as f32 + 0.114 * p[2] as f32)
        .collect()
}

/// The census signature of every pixel of a `w` x `h` grey image (`radius` <= 3, checked by
/// [`census_sgm`]): bit `i` set where the `i`-th window pixel (row-major, the centre skipped)
/// is darker than the centre; the window clamped at the image border.
fn census(grey: &[f32], w: usize, h: usize, radius: usize) -> Vec<u64> {
    let r = radius as isize;
    let clamp = |v: isize, n: usize| v.clamp(0, n as isize - 1) as usize;
    let mut out = vec![0u64; w * h];
    for y in 0..h {
        for x in 0..w {
            let c = grey[y * w + x];
            let mut bits = 0u64;
            for dy in -r..=r {
                let row = clamp(y as isize + dy, h) * w;
                for dx in -r..=r {
                    if dy == 0 && dx == 0 {
                        continue;
                    }
                    let v = grey[row + clamp(x as isize + dx, w)];
                    bits = (bits << 1) | u64::from(v < c);
                }
            }
            out[y * w + x] = bits;
        }
    }
    out
}

/// Images of one non-zero size and a census that fits 64 bits.
fn check_inputs(left: &RgbImage, right: &RgbImage, p: &CensusSgmParams) -> Result<()> {
    if left.dimensions() != right.dimensions() {
        return Err(ModelError::Invalid(format!(
            "census + SGM: left {:?} and right {:?} differ in size",
            left.dimensions(),
            right.dimensions()
        )));
    }
    if left.width() == 0 || left.height() == 0 {
        return Err(ModelError::Invalid("census + SGM: empty images".into()));
    }
    if p.radius > 3 {
        return Err(ModelError::Invalid(format!(
            "census + SGM: radius {} > 3 does not fit 64 bits",
            p.radius
        )));
    }
    Ok(())
}

/// The disparity of every left pixel (full resolution, pixels) by census + SGM. Errors: images
/// of different or zero size, a census radius above 3 (more than 64 bits).
pub fn census_sgm(left: &RgbImage, right: &RgbImage, p: &CensusSgmParams) -> Result<DisparityMap> {
    check_inputs(left, right, p)?;
    let (w, h) = (left.width() as usize, left.height() as usize);
    let agg = aggregated_scores(left, right, p);
    let mut out = DisparityMap::new(w, h);
    for (i, o) in out.data.iter_mut().enumerate() {
        *o = winner(&agg, p.max_disp.max(1), w * h, i).disparity;
    }
    Ok(out)
}

/// The aggregated scores (higher is better), level-major: `agg[k * h * w + y * w + x]` for
/// disparity `k` of left pixel (x, y). Sizes are checked by the callers.
fn aggregated_scores(left: &RgbImage, right: &RgbImage, p: &CensusSgmParams) -> Vec<f32> {
    let (w, h) = (left.width() as usize, left.height() as usize);
    let d = p.max_disp.max(1);
    let cl = census(&luma(left), w, h, p.radius);
    let cr = census(&luma(right), w, h, p.radius);
    // Scores: minus the Hamming distance; a level that would match outside the right image
    // gets the worst distance there is.
    let bits = ((2 * p.radius + 1).pow(2) - 1) as f32;
    let hw = h * w;
    let mut score = vec![-bits; d * hw];
    for (k, plane) in score.chunks_mut(hw).enumerate() {
        for y in 0..h {
            let (l, r, s) = (
                &cl[y * w..(y + 1) * w],
                &cr[y * w..(y + 1) * w],
                &mut plane[y * w..(y + 1) * w],
            );
            for x in k..w {
                s[x] = -((l[x] ^ r[x - k]).count_ones() as f32);
            }
        }
    }
    let mut agg = vec![0f32; score.len()];
    crate::ops::semi_global_raw(&score, (1, d, h, w), p.p1, p.p2, 1.0, &mut agg);
    agg
}

/// The winning level of pixel `i` with its sub-pixel offset, and by how much it beats the best
/// level that is not its neighbour (the uniqueness margin, in score units; infinite with no
/// such level).
struct Winner {
    disparity: f32,
    margin: f32,
}

fn winner(agg: &[f32], d: usize, hw: usize, i: usize) -> Winner {
    let at = |k: usize| agg[k * hw + i];
    let mut best = 0;
    for k in 1..d {
        if at(k) > at(best) {
            best = k;
        }
    }
    let rival = (0..d)
        .filter(|k| k.abs_diff(best) > 1)
        .map(at)
        .fold(f32::NEG_INFINITY, f32::max);
    Winner {
        disparity: best as f32 + subpixel(best, d, at),
        margin: at(best) - rival,
    }
}

/// What [`left_right_checked`] keeps (the `[data.proxy_filter]` table of a training recipe).
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ProxyFilter {
    /// Left-right agreement asked of a kept disparity, px.
    pub tolerance: f32,
    /// Least lead of the winning level over every level that is not its neighbour, in units of
    /// P1: a winner by less is ambiguous (repetitive or flat texture). 0 keeps every winner
    /// that passes the other two tests.
    pub uniqueness: f32,
    /// Kept regions (4-connected, neighbours within 1 px) smaller than this many pixels are
    /// dropped: isolated agreements of noise, the speckles of a textureless wall.
    pub min_region: usize,
}

impl Default for ProxyFilter {
    /// 1 px agreement, no uniqueness test, regions of at least 100 pixels. Chosen on synthetic
    /// scenes with exact ground truth (640x480, rooms and streets, 3 scenes each, seeds outside
    /// every training and validation range): dropping the uniqueness test (a lead of 2 P1
    /// before) keeps 7.6 instead of 1.5 % of the rooms' pixels and 45.7 instead of 12.3 % of the
    /// streets', at the same precision (D1 of the kept labels 1.4 / 1.9 % against 0.5 / 2.5 %),
    /// and triples what is kept of real indoor pairs (9 -> 30 % of an OAK-D pair); the region
    /// test is what keeps the labels right (without it, D1 17 % in rooms).
    fn default() -> Self {
        Self {
            tolerance: 1.0,
            uniqueness: 0.0,
            min_region: 100,
        }
    }
}

/// Census + SGM disparities of the left view kept only where they are trustworthy: the winner
/// is unique (`filter.uniqueness`), the right view's own disparities (the matcher run on the
/// swapped, mirrored pair, which is again a rectified pair with positive disparities) agree
/// within `filter.tolerance` px at the pixel the left disparity points to, and the pixel lies
/// in a region of such pixels at least `filter.min_region` large. Rejected pixels (occlusions,
/// mismatches, flat or repetitive texture, matches outside the right image, disparity 0) are
/// 0, "no value". These are the proxy labels of real unlabelled pairs in training: sparse, but
/// right where a classical matcher is right. Errors as [`census_sgm`].
pub fn left_right_checked(
    left: &RgbImage,
    right: &RgbImage,
    p: &CensusSgmParams,
    filter: &ProxyFilter,
) -> Result<DisparityMap> {
    let flip = image::imageops::flip_horizontal;
    let (w, h) = (left.width() as usize, left.height() as usize);
    check_inputs(left, right, p)?;
    let d = p.max_disp.max(1);
    let agg = aggregated_scores(left, right, p);
    let mut dl = DisparityMap::new(w, h);
    for (i, o) in dl.data.iter_mut().enumerate() {
        let win = winner(&agg, d, w * h, i);
        if win.margin >= filter.uniqueness * p.p1 {
            *o = win.disparity;
        }
    }
    drop(agg);
    let dr_mirrored = census_sgm(&flip(right), &flip(left), p)?;
    for (y, row) in dl.data.chunks_mut(w).enumerate() {
        let r_row = &dr_mirrored.data[y * w..(y + 1) * w];
        for (x, d) in row.iter_mut().enumerate() {
            let xr = (x as f32 - *d).round();
            // The right pixel xr is column w-1-xr of the mirrored right disparity.
            let agrees = *d > 0.0
                && xr >= 0.0
                && (r_row[w - 1 - xr as usize] - *d).abs() <= filter.tolerance;
            if !agrees {
                *d = 0.0;
            }
        }
    }
    drop_small_regions(&mut dl, filter.min_region);
    Ok(dl)
}

/// Sets to 0 every 4-connected region of values (> 0, neighbours within 1 px of each other)
/// smaller than `min_region` pixels.
fn drop_small_regions(d: &mut DisparityMap, min_region: usize) {
    let (w, n) = (d.width, d.data.len());
    let mut seen = vec![false; n];
    let (mut region, mut stack) = (Vec::new(), Vec::new());
    for start in 0..n {
        if seen[start] || d.data[start] <= 0.0 {
            continue;
        }
        region.clear();
        seen[start] = true;
        stack.push(start);
        while let Some(i) = stack.pop() {
            region.push(i);
            let (x, v) = (i % w, d.data[i]);
            let neighbours = [
                (x > 0).then(|| i - 1),
                (x + 1 < w).then(|| i + 1),
                i.checked_sub(w),
                (i + w < n).then_some(i + w),
            ];
            for j in neighbours.into_iter().flatten() {
                if !seen[j] && d.data[j] > 0.0 && (d.data[j] - v).abs() <= 1.0 {
                    seen[j] = true;
                    stack.push(j);
                }
            }
        }
        if region.len() < min_region {
            for &i in &region {
                d.data[i] = 0.0;
            }
        }
    }
}

/// The offset in (-1/2, 1/2) of the vertex of the parabola through the best level and its two
/// neighbours (0 at either end of the range, or where the three are not a peak).
fn subpixel(best: usize, d: usize, at: impl Fn(usize) -> f32) -> f32 {
    if best == 0 || best + 1 >= d {
        return 0.0;
    }
    let (a, b, c) = (at(best - 1), at(best), at(best + 1));
    let curv = a - 2.0 * b + c;
    if curv >= 0.0 {
        return 0.0;
    }
    (0.5 * (a - c) / curv).clamp(-0.5, 0.5)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::synth::{SynthConfig, render_pair};

    #[test]
    fn census_bits_are_the_darker_window_pixels() {
        // 3x3 window on a 3x3 image: the centre 5 against 1..9 without itself.
        let grey: Vec<f32> = (1..=9).map(|v| v as f32).collect();
        let c = census(&grey, 3, 3, 1);
        // Window order 1 2 3 4 6 7 8 9: darker than 5 are 1 2 3 4.
        assert_eq!(c[4], 0b1111_0000);
        // The corner (value 1) with its window clamped: nothing is darker.
        assert_eq!(c[0], 0);
    }

    #[test]
    fn bad_inputs_are_errors() {
        let (a, b) = (RgbImage::new(8, 4), RgbImage::new(9, 4));
        let p = CensusSgmParams::default();
        let e = census_sgm(&a, &b, &p).unwrap_err().to_string();
        assert!(e.contains("differ in size"), "{e}");
        assert!(census_sgm(&RgbImage::new(0, 0), &RgbImage::new(0, 0), &p).is_err());
        let wide = CensusSgmParams { radius: 4, ..p };
        assert!(
            census_sgm(&a, &a, &wide)
                .unwrap_err()
                .to_string()
                .contains("64 bits")
        );
    }

    #[test]
    fn parabola_vertex_is_found() {
        // Samples of -(x - 4.3)^2 at 3, 4, 5: the vertex is 0.3 past level 4.
        let f = |k: usize| -((k as f32 - 4.3).powi(2));
        assert!((subpixel(4, 10, f) - 0.3).abs() < 1e-5);
        assert_eq!(subpixel(0, 10, f), 0.0);
        assert_eq!(subpixel(9, 10, f), 0.0);
    }

    #[test]
    fn recovers_a_fronto_parallel_shift_exactly() {
        // A textured image and itself shifted by 7 px: every pixel with a full window and a
        // match inside the image gets disparity 7 (exact integer shift, no sub-pixel offset).
        let cfg = SynthConfig {
            width: 96,
            height: 32,
            ..SynthConfig::default()
        };
        let tex = render_pair(&cfg, 3).left;
        let (w, h) = tex.dimensions();
        let shift = 7;
        let right = RgbImage::from_fn(w, h, |x, y| *tex.get_pixel((x + shift).min(w - 1), y));
        let p = CensusSgmParams {
            max_disp: 16,
            ..CensusSgmParams::default()
        };
        let d = census_sgm(&tex, &right, &p).unwrap();
        let mut wrong = 0;
        for y in 3..h as usize - 3 {
            for x in 3 + shift as usize..w as usize - 3 - shift as usize {
                if (d.get(x, y) - shift as f32).abs() > 0.5 {
                    wrong += 1;
                }
            }
        }
        assert_eq!(wrong, 0, "{wrong} pixels away from the shift");
    }

    /// A 160x64 synthetic scene (disparities up to 24 px) and the matcher over 32 levels.
    fn small_scene() -> (crate::synth::StereoSample, CensusSgmParams) {
        let cfg = SynthConfig {
            width: 160,
            height: 64,
            max_disp: 24.0,
            ..SynthConfig::default()
        };
        let p = CensusSgmParams {
            max_disp: 32,
            ..CensusSgmParams::default()
        };
        (render_pair(&cfg, 11), p)
    }

    #[test]
    fn is_close_to_the_ground_truth_of_synthetic_scenes() {
        // On the synthetic world's exact ground truth, the matcher is mostly right: this pins
        // that cost, aggregation and winner are wired correctly (a wrong sign or axis gives
        // most pixels wrong).
        let (s, p) = small_scene();
        let d = census_sgm(&s.left, &s.right, &p).unwrap();
        let (mut bad, mut n) = (0, 0);
        for (i, (&g, &o)) in s.disparity.data.iter().zip(&d.data).enumerate() {
            if g > 0.0 && s.occlusion.data[i] == 0 {
                n += 1;
                bad += usize::from((o - g).abs() > 3.0);
            }
        }
        assert!(n > 1000);
        assert!(
            (bad as f64) < 0.2 * n as f64,
            "{bad} of {n} non-occluded pixels off by > 3 px"
        );
    }

    #[test]
    fn small_regions_are_dropped_and_large_ones_kept() {
        // Row-major 6x3: a 2-pixel island of 5s, a 9-pixel region of 9..10 (steps <= 1 px)
        // beside a jump of 3 px that splits off a 1-pixel region of 13.
        let mut d = DisparityMap::new(6, 3);
        let v = [
            5.0, 5.0, 0.0, 9.0, 9.5, 13.0, //
            0.0, 0.0, 0.0, 9.0, 10.0, 10.0, //
            0.0, 0.0, 9.0, 9.0, 9.5, 10.0,
        ];
        d.data.copy_from_slice(&v);
        drop_small_regions(&mut d, 3);
        let want = [
            0.0, 0.0, 0.0, 9.0, 9.5, 0.0, //
            0.0, 0.0, 0.0, 9.0, 10.0, 10.0, //
            0.0, 0.0, 9.0, 9.0, 9.5, 10.0,
        ];
        assert_eq!(d.data, want);
    }

    #[test]
    fn left_right_check_keeps_the_matched_and_drops_the_occluded() {
        // A synthetic scene: the kept pixels are mostly right, and the exact occlusions are
        // mostly dropped (a left pixel seen by no right pixel has no consistent match).
        let (s, p) = small_scene();
        let dense = census_sgm(&s.left, &s.right, &p).unwrap();
        let kept = left_right_checked(&s.left, &s.right, &p, &ProxyFilter::default()).unwrap();
        let (mut n_kept, mut bad_kept, mut occ, mut occ_kept) = (0, 0, 0, 0);
        for (i, (&g, &k)) in s.disparity.data.iter().zip(&kept.data).enumerate() {
            assert!(
                k == 0.0 || k == dense.data[i],
                "a kept value is the dense one"
            );
            if g <= 0.0 {
                continue;
            }
            if s.occlusion.data[i] != 0 {
                occ += 1;
                occ_kept += usize::from(k > 0.0);
            } else if k > 0.0 {
                n_kept += 1;
                bad_kept += usize::from((k - g).abs() > 3.0);
            }
        }
        assert!(n_kept > 1000, "{n_kept} pixels kept");
        assert!(
            (bad_kept as f64) < 0.05 * n_kept as f64,
            "{bad_kept} of {n_kept} kept pixels off by > 3 px"
        );
        assert!(
            occ > 50 && occ_kept * 2 < occ,
            "{occ_kept} of {occ} occluded kept"
        );
        // The uniqueness test only removes: a lead of 2 P1 keeps a strict subset.
        let strict = ProxyFilter {
            uniqueness: 2.0,
            ..ProxyFilter::default()
        };
        let fewer = left_right_checked(&s.left, &s.right, &p, &strict).unwrap();
        let count = |d: &DisparityMap| d.data.iter().filter(|&&v| v > 0.0).count();
        assert!(
            fewer
                .data
                .iter()
                .zip(&kept.data)
                .all(|(&f, &k)| f == 0.0 || f == k),
            "a value kept by the stricter filter is kept by the default"
        );
        assert!(
            count(&fewer) < count(&kept),
            "the uniqueness test drops some"
        );
        // On an identical pair every disparity is 0 and 0 is "no value": nothing is kept.
        let none = left_right_checked(&s.left, &s.left, &p, &ProxyFilter::default()).unwrap();
        assert!(none.data.iter().filter(|&&d| d > 0.0).count() * 20 < none.data.len());
    }
}
