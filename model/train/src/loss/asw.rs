//! Adaptive support weight (ASW) aggregation of a per-pixel cost (paper Sec 4.3, Eq 10).
//!
//! `C^ar_ij = sum_{xy in win(ij)} w_ij,xy s_xy C^r_xy / sum_{xy in win(ij)} w_ij,xy s_xy`, with the
//! window `x in [i-k, i+k-1]`, `y in [j-k, j+k-1]` (exactly the paper's 2k x 2k window, one column/row
//! more on the negative side), truncated at the image border, and
//! `w_ij,xy = exp(-|I_ij - I_xy| / gamma)`.
//!
//! * The paper writes `exp(-(I_ij - I_xy)/2)` without an absolute value; we use the magnitude (as in
//!   Yoon & Kweon's adaptive support weights the paper cites), otherwise the weights grow without
//!   bound for darker neighbours.
//! * Intensity scale: `I` is the Rec. 601 luma of the left image on the **0..255 scale** and
//!   `gamma = 2` (configurable). On a 0..1 scale `exp(-|dI|/2)` lies in `[0.61, 1]`: the weights would
//!   be nearly uniform and Eq 10 would degenerate into a box filter (whose masked mean is the plain
//!   mean up to borders). On 0..255 with gamma 2 the weights behave like Yoon & Kweon's colour term
//!   (they use gamma_c = 5 on 0..255 CIELab distances): support follows segments of similar intensity.
//! * `s_xy` is an optional support plane (1 everywhere for the paper's Eq 10; the occlusion keep-mask
//!   when `mask_in_aggregation` is chosen, so occluded costs do not leak into kept pixels).
//! * Exact, not approximated: every pixel visits all 4k^2 offsets. Weights never carry gradient, so
//!   Eq 10 is a fixed linear map `A` of the cost, and the masked mean of Eq 13 is the linear functional
//!   `sum_ij o_ij (A c)_ij = sum_xy (A^T o)_xy c_xy`. The training loss therefore needs only the
//!   adjoint weights `g = A^T o` ([`AswAggregator::adjoint`]), computed once per image and shared by
//!   all anytime stages, and the differentiable part is a weighted sum `sum g * C^r` with exact
//!   gradients. This is an exact rewrite (no separable or integral-image approximation).
//! * `exp` is [`exp_neg`], a vectorisable polynomial approximation (relative error below 1e-5, dominated by the rounding of `x log2 e`).

use gousm_model::ops::exp_neg;
use gousm_model::plane::Plane;

/// Reusable scratch for Eq 10 on one image size (no allocation per call once sized).
#[derive(Debug, Clone)]
pub struct AswAggregator {
    /// Half window size `k` (window `2k x 2k`); `0` disables aggregation (`C^ar = C^r`).
    pub k: usize,
    /// Weight temperature on the 0..255 intensity scale (paper: 2).
    pub gamma: f32,
    den: Vec<f32>,
    tmp: Vec<f32>,
}

impl AswAggregator {
    pub fn new(k: usize, gamma: f32) -> Self {
        Self {
            k,
            gamma,
            den: Vec::new(),
            tmp: Vec::new(),
        }
    }

    /// What [`Self::aggregate`] and [`Self::adjoint`] begin with: checks the sizes, sizes the
    /// scratch, and returns `(k, 1 / gamma)`; or, with `k = 0` (the identity map), copies `input`
    /// to `out` and returns `None`.
    fn start(
        &mut self,
        intensity: &Plane<f32>,
        input: &Plane<f32>,
        out: &mut Plane<f32>,
    ) -> Option<(isize, f32)> {
        let (w, h) = (intensity.width, intensity.height);
        assert!(input.same_size(intensity) && out.same_size(intensity));
        if self.k == 0 {
            out.data.copy_from_slice(&input.data);
            return None;
        }
        self.den.resize(w * h, 0.0);
        self.tmp.resize(w * h, 0.0);
        Some((self.k as isize, 1.0 / self.gamma))
    }

    /// The denominators `W_ij = sum w s` into `den` (overwrites `tmp` without a support plane).
    fn denominators(
        &mut self,
        intensity: &Plane<f32>,
        support: Option<&Plane<f32>>,
        k: isize,
        inv_gamma: f32,
    ) {
        match support {
            Some(s) => window_sum(intensity, &s.data, -k, k - 1, inv_gamma, &mut self.den),
            None => {
                self.tmp.fill(1.0);
                window_sum(intensity, &self.tmp, -k, k - 1, inv_gamma, &mut self.den);
            }
        }
    }

    /// Forward Eq 10: `out = A c` (with support plane `support`, `None` = all ones).
    pub fn aggregate(
        &mut self,
        intensity: &Plane<f32>,
        cost: &Plane<f32>,
        support: Option<&Plane<f32>>,
        out: &mut Plane<f32>,
    ) {
        let Some((k, inv_gamma)) = self.start(intensity, cost, out) else {
            return;
        };
        // numerator values s * c, denominator values s
        for (i, t) in self.tmp.iter_mut().enumerate() {
            *t = support.map_or(1.0, |s| s.data[i]) * cost.data[i];
        }
        window_sum(intensity, &self.tmp, -k, k - 1, inv_gamma, &mut out.data);
        self.denominators(intensity, support, k, inv_gamma);
        for (o, d) in out.data.iter_mut().zip(&self.den) {
            *o = if *d > 0.0 { *o / *d } else { 0.0 };
        }
    }

    /// Adjoint of Eq 10: `out = A^T outer` where `outer` are the per-pixel weights applied to
    /// `C^ar` afterwards (the normalised keep-mask of Eq 13).
    pub fn adjoint(
        &mut self,
        intensity: &Plane<f32>,
        outer: &Plane<f32>,
        support: Option<&Plane<f32>>,
        out: &mut Plane<f32>,
    ) {
        let Some((k, inv_gamma)) = self.start(intensity, outer, out) else {
            return;
        };
        // pass 1: denominators W_ij
        self.denominators(intensity, support, k, inv_gamma);
        // q_ij = o_ij / W_ij
        for ((t, o), d) in self.tmp.iter_mut().zip(&outer.data).zip(&self.den) {
            *t = if *d > 0.0 { *o / *d } else { 0.0 };
        }
        // pass 2: g_xy = s_xy sum_{ij : xy in win(ij)} w q_ij ; i - x in [-(k-1), k]
        window_sum(intensity, &self.tmp, -(k - 1), k, inv_gamma, &mut out.data);
        if let Some(s) = support {
            for (o, s) in out.data.iter_mut().zip(&s.data) {
                *o *= *s;
            }
        }
    }
}

/// `out[y][x] = sum_{dy, dx in [lo, hi]} exp(-|I[y][x] - I[y+dy][x+dx]| / gamma) * v[y+dy][x+dx]`,
/// offsets outside the image skipped. Rows are split over the available cores (threads only above
/// 64k pixels, at most `RAYON_NUM_THREADS` when set).
fn window_sum(
    intensity: &Plane<f32>,
    v: &[f32],
    lo: isize,
    hi: isize,
    inv_gamma: f32,
    out: &mut [f32],
) {
    let (w, h) = (intensity.width, intensity.height);
    let threads = if w * h >= 65_536 {
        std::thread::available_parallelism()
            .map_or(1, |n| n.get())
            .min(4)
    } else {
        1
    };
    let rows_per = h.div_ceil(threads).max(1);
    if threads == 1 {
        window_rows(intensity, v, lo, hi, inv_gamma, 0, out);
        return;
    }
    std::thread::scope(|sc| {
        for (ci, chunk) in out.chunks_mut(rows_per * w).enumerate() {
            sc.spawn(move || window_rows(intensity, v, lo, hi, inv_gamma, ci * rows_per, chunk));
        }
    });
}

fn window_rows(
    intensity: &Plane<f32>,
    v: &[f32],
    lo: isize,
    hi: isize,
    inv_gamma: f32,
    y0: usize,
    out: &mut [f32],
) {
    #[cfg(target_arch = "x86_64")]
    {
        if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma")
        {
            // SAFETY: the CPU supports the features the function is compiled for.
            unsafe { window_rows_avx2(intensity, v, lo, hi, inv_gamma, y0, out) };
            return;
        }
    }
    window_rows_generic(intensity, v, lo, hi, inv_gamma, y0, out);
}

/// The same loop compiled with AVX2 + FMA (8 lanes) for CPUs that have them.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn window_rows_avx2(
    intensity: &Plane<f32>,
    v: &[f32],
    lo: isize,
    hi: isize,
    inv_gamma: f32,
    y0: usize,
    out: &mut [f32],
) {
    window_rows_generic(intensity, v, lo, hi, inv_gamma, y0, out);
}

#[inline(always)]
fn window_rows_generic(
    intensity: &Plane<f32>,
    v: &[f32],
    lo: isize,
    hi: isize,
    inv_gamma: f32,
    y0: usize,
    out: &mut [f32],
) {
    let (w, h) = (intensity.width as isize, intensity.height as isize);
    let img = &intensity.data;
    for (r, orow) in out.chunks_mut(w as usize).enumerate() {
        orow.fill(0.0);
        let y = (y0 + r) as isize;
        let crow = &img[(y * w) as usize..((y + 1) * w) as usize];
        for dy in lo..=hi {
            let yy = y + dy;
            if yy < 0 || yy >= h {
                continue;
            }
            let nrow = &img[(yy * w) as usize..((yy + 1) * w) as usize];
            let vrow = &v[(yy * w) as usize..((yy + 1) * w) as usize];
            for dx in lo..=hi {
                let x_lo = (-dx).max(0);
                let x_hi = (w - dx).min(w);
                if x_lo >= x_hi {
                    continue;
                }
                let (a, b) = (x_lo as usize, x_hi as usize);
                let (na, nb) = ((x_lo + dx) as usize, (x_hi + dx) as usize);
                let o = &mut orow[a..b];
                let c = &crow[a..b];
                let n = &nrow[na..nb];
                let vv = &vrow[na..nb];
                for i in 0..o.len() {
                    o[i] += exp_neg((c[i] - n[i]).abs() * inv_gamma) * vv[i];
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use gousm_model::rng::Rng;

    fn random_plane(w: usize, h: usize, lo: f32, hi: f32, rng: &mut Rng) -> Plane<f32> {
        Plane::from_vec(w, h, (0..w * h).map(|_| rng.range(lo, hi)).collect()).unwrap()
    }

    /// Literal Eq 10 (with |.| and support plane), straight from the formula.
    fn brute(
        i: &Plane<f32>,
        c: &Plane<f32>,
        s: Option<&Plane<f32>>,
        k: isize,
        gamma: f32,
    ) -> Plane<f32> {
        let (w, h) = (i.width as isize, i.height as isize);
        let mut out = Plane::new(i.width, i.height);
        for y in 0..h {
            for x in 0..w {
                let (mut num, mut den) = (0.0f64, 0.0f64);
                for yy in y - k..y + k {
                    for xx in x - k..x + k {
                        if xx < 0 || yy < 0 || xx >= w || yy >= h {
                            continue;
                        }
                        let (p, q) = (x as usize, y as usize);
                        let (pp, qq) = (xx as usize, yy as usize);
                        let wt = (-((i.get(p, q) - i.get(pp, qq)).abs() / gamma) as f64).exp()
                            * s.map_or(1.0, |s| s.get(pp, qq) as f64);
                        num += wt * c.get(pp, qq) as f64;
                        den += wt;
                    }
                }
                out.set(
                    x as usize,
                    y as usize,
                    if den > 0.0 { (num / den) as f32 } else { 0.0 },
                );
            }
        }
        out
    }

    #[test]
    fn aggregate_matches_brute_force() {
        let mut rng = Rng::new(3);
        for &(w, h, k) in &[(13usize, 9usize, 2usize), (7, 11, 3), (20, 6, 4), (5, 5, 1)] {
            let img = random_plane(w, h, 0.0, 40.0, &mut rng);
            let c = random_plane(w, h, 0.0, 1.0, &mut rng);
            let s =
                Plane::from_vec(w, h, (0..w * h).map(|_| rng.below(2) as f32).collect()).unwrap();
            let mut agg = AswAggregator::new(k, 2.0);
            for sup in [None, Some(&s)] {
                let mut out = Plane::new(w, h);
                agg.aggregate(&img, &c, sup, &mut out);
                let r = brute(&img, &c, sup, k as isize, 2.0);
                for (a, b) in out.data.iter().zip(&r.data) {
                    assert!((a - b).abs() < 1e-5, "{w}x{h} k{k}: {a} vs {b}");
                }
            }
        }
    }

    #[test]
    fn adjoint_is_transpose() {
        // <A c, o> == <c, A^T o> for random c, o.
        let mut rng = Rng::new(5);
        for &(w, h, k) in &[(12usize, 10usize, 3usize), (9, 4, 2), (16, 16, 5)] {
            let img = random_plane(w, h, 0.0, 30.0, &mut rng);
            let c = random_plane(w, h, 0.0, 1.0, &mut rng);
            let o = random_plane(w, h, 0.0, 1.0, &mut rng);
            let s =
                Plane::from_vec(w, h, (0..w * h).map(|_| rng.below(2) as f32).collect()).unwrap();
            let mut agg = AswAggregator::new(k, 2.0);
            for sup in [None, Some(&s)] {
                let mut ac = Plane::new(w, h);
                agg.aggregate(&img, &c, sup, &mut ac);
                let mut ato = Plane::new(w, h);
                agg.adjoint(&img, &o, sup, &mut ato);
                let lhs: f64 = ac
                    .data
                    .iter()
                    .zip(&o.data)
                    .map(|(a, b)| (a * b) as f64)
                    .sum();
                let rhs: f64 = c
                    .data
                    .iter()
                    .zip(&ato.data)
                    .map(|(a, b)| (a * b) as f64)
                    .sum();
                assert!((lhs - rhs).abs() < 1e-4 * lhs.abs().max(1.0), "{lhs} {rhs}");
            }
        }
    }

    #[test]
    fn uniform_image_is_box_filter_and_threads_agree() {
        // Constant intensity: weights all 1 -> box mean; large image exercises the threaded path.
        let (w, h, k) = (300usize, 230usize, 2usize);
        let img = Plane::filled(w, h, 7.0);
        let mut rng = Rng::new(9);
        let c = random_plane(w, h, 0.0, 1.0, &mut rng);
        let mut out = Plane::new(w, h);
        AswAggregator::new(k, 2.0).aggregate(&img, &c, None, &mut out);
        let (x, y) = (100usize, 50usize);
        let mut s = 0.0;
        for yy in y - k..y + k {
            for xx in x - k..x + k {
                s += c.get(xx, yy);
            }
        }
        assert!((out.get(x, y) - s / 16.0).abs() < 1e-5);
        // row at the threads' chunk boundary equals the brute force as well
        let yb = h.div_ceil(2);
        let mut s = 0.0;
        for yy in yb - k..yb + k {
            for xx in x - k..x + k {
                s += c.get(xx, yy);
            }
        }
        assert!((out.get(x, yb) - s / 16.0).abs() < 1e-5);
    }
}
