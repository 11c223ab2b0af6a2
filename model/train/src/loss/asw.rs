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
//! * No exponential per pair: with per-pixel factors `e-(p) = exp(-(I_p - c) / gamma)` and
//!   `e+(p) = exp((I_p - c) / gamma)` (`c` the middle of the image's intensity range),
//!   `exp(-|I_a - I_b| / gamma) = min(e-(a) e+(b), e+(a) e-(b))`: one product is the weight, the
//!   other its inverse. Two products and a minimum per pair instead of a polynomial; the factors
//!   (2 exponentials per pixel) are exact to f32 rounding, so the weights are closer to `exp` than
//!   the polynomial [`exp_neg`] they replace (relative error about 1e-7 instead of 1e-5). The
//!   factors must stay finite: when half the intensity range over `gamma` exceeds 80 (never for
//!   0..255 images and the paper's gamma = 2, where it is 64) the pairs take [`exp_neg`] instead.
//!   Weights below f32's normal range (`|I_a - I_b| > 87 gamma`) are flushed to 0, with the
//!   CPU's flush-to-zero mode set for the loops on x86-64, so that they cost no denormal assists.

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
    /// The weight factors of the current intensity image (set by `start`, shared by the call's
    /// window sums); `None` when its range is too wide for them.
    factors: Option<Factors>,
}

impl AswAggregator {
    pub fn new(k: usize, gamma: f32) -> Self {
        Self {
            k,
            gamma,
            den: Vec::new(),
            tmp: Vec::new(),
            factors: None,
        }
    }

    /// What [`Self::aggregate`] and [`Self::adjoint`] begin with: checks the sizes, sizes the
    /// scratch and the weight factors of `intensity` (once per call, for both window sums), and
    /// returns `(k, 1 / gamma)`; or, with `k = 0` (the identity map), copies `input` to `out` and
    /// returns `None`.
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
        let inv_gamma = 1.0 / self.gamma;
        Factors::update(&mut self.factors, intensity, inv_gamma);
        Some((self.k as isize, inv_gamma))
    }

    /// The denominators `W_ij = sum w s` into `den` (overwrites `tmp` without a support plane).
    fn denominators(
        &mut self,
        intensity: &Plane<f32>,
        support: Option<&Plane<f32>>,
        k: isize,
        inv_gamma: f32,
    ) {
        let values = match support {
            Some(s) => &s.data,
            None => {
                self.tmp.fill(1.0);
                &self.tmp
            }
        };
        window_sum(
            intensity,
            self.factors.as_ref(),
            values,
            (-k, k - 1),
            inv_gamma,
            &mut self.den,
        );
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
        let f = self.factors.as_ref();
        window_sum(
            intensity,
            f,
            &self.tmp,
            (-k, k - 1),
            inv_gamma,
            &mut out.data,
        );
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
        let f = self.factors.as_ref();
        window_sum(
            intensity,
            f,
            &self.tmp,
            (-(k - 1), k),
            inv_gamma,
            &mut out.data,
        );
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
///
/// The weight of a pair of pixels is symmetric, so for the offsets `d` whose opposite `-d` is in
/// the window too (`|dy|, |dx| <= m`, `m = min(-lo, hi)`) each pair is weighted once and adds to
/// both ends ([`pair_rows`]): 559 instead of 1,024 exponentials per pixel for the paper's
/// `k = 16`. The rest (the row `dy = 0` and the window's one-sided border) is summed directly.
/// A thread owns the pairs whose upper row lies in its rows; what they add to the `m` rows
/// below its last one goes to a spill buffer, added after the threads end.
/// `factors` are those of `intensity` ([`Factors::update`]), or `None` for the polynomial.
fn window_sum(
    intensity: &Plane<f32>,
    factors: Option<&Factors>,
    v: &[f32],
    (lo, hi): (isize, isize),
    inv_gamma: f32,
    out: &mut [f32],
) {
    let (w, h) = (intensity.width, intensity.height);
    // A training run on one thread (`RAYON_NUM_THREADS=1`) leaves the other cores alone.
    let limit = std::env::var("RAYON_NUM_THREADS")
        .ok()
        .and_then(|s| s.parse::<usize>().ok())
        .filter(|&n| n > 0)
        .unwrap_or(4);
    let threads = if w * h >= 65_536 {
        std::thread::available_parallelism()
            .map_or(1, |n| n.get())
            .min(4)
            .min(limit)
    } else {
        1
    };
    let win = Window {
        intensity,
        factors,
        v,
        lo,
        hi,
        m: (-lo).min(hi).max(0),
        inv_gamma,
    };
    let rows_per = h.div_ceil(threads).max(1);
    // One spill per chunk (a stride of at least 1 keeps the chunks when m = 0).
    let spill_len = win.m as usize * w;
    let stride = spill_len.max(1);
    let mut spills = vec![0f32; threads * stride];
    let mut chunks: Vec<(usize, &mut [f32], &mut [f32])> = out
        .chunks_mut(rows_per * w)
        .zip(spills.chunks_mut(stride))
        .enumerate()
        .map(|(ci, (chunk, spill))| (ci * rows_per, chunk, &mut spill[..spill_len]))
        .collect();
    if let [(y0, chunk, spill)] = chunks.as_mut_slice() {
        win.rows(*y0, chunk, spill);
    } else {
        std::thread::scope(|sc| {
            for (y0, chunk, spill) in chunks.iter_mut() {
                let win = &win;
                sc.spawn(move || win.rows(*y0, chunk, spill));
            }
        });
    }
    // Each chunk's spill holds what its pairs add to the m rows below it.
    for ci in 0..h.div_ceil(rows_per) {
        let first = ((ci + 1) * rows_per).min(h);
        let last = (first + win.m as usize).min(h);
        let spill = &spills[ci * stride..][..(last - first) * w];
        for (o, s) in out[first * w..last * w].iter_mut().zip(spill) {
            *o += *s;
        }
    }
}

/// The per-pixel factors `e-` and `e+` of the weights (module doc), or `None` when the
/// intensity range is too wide for them to stay finite.
#[derive(Debug, Clone)]
struct Factors {
    minus: Vec<f32>,
    plus: Vec<f32>,
}

impl Factors {
    /// Largest `|I - c| / gamma` for which the factors are used (e^80 < f32::MAX = e^88.7).
    const MAX_EXPONENT: f32 = 80.0;

    /// The factors of `intensity` into `slot` (its buffers reused), or `None` there when the
    /// range is too wide.
    fn update(slot: &mut Option<Self>, intensity: &Plane<f32>, inv_gamma: f32) {
        let (lo, hi) = intensity
            .data
            .iter()
            .fold((f32::INFINITY, f32::NEG_INFINITY), |(a, b), &v| {
                (a.min(v), b.max(v))
            });
        let half = 0.5 * (hi - lo) * inv_gamma;
        if !(half.is_finite() && half <= Self::MAX_EXPONENT) {
            *slot = None;
            return;
        }
        let c = 0.5 * (lo + hi);
        let t = |v: f32| (v - c) * inv_gamma;
        let f = slot.get_or_insert_with(|| Self {
            minus: Vec::new(),
            plus: Vec::new(),
        });
        f.minus.clear();
        f.minus
            .extend(intensity.data.iter().map(|&v| (-t(v)).exp()));
        f.plus.clear();
        f.plus.extend(intensity.data.iter().map(|&v| t(v).exp()));
    }
}

/// Sets the x86-64 flush-to-zero and denormals-are-zero modes for as long as it lives (the
/// weights of very different intensities underflow; denormal results would cost assists).
struct FlushDenormals {
    #[cfg(target_arch = "x86_64")]
    saved: u32,
}

impl FlushDenormals {
    #[allow(deprecated)] // _mm_getcsr / _mm_setcsr: the documented way to reach MXCSR
    fn new() -> Self {
        #[cfg(target_arch = "x86_64")]
        {
            use std::arch::x86_64::{_mm_getcsr, _mm_setcsr};
            // SAFETY: MXCSR is this thread's; FTZ (bit 15) and DAZ (bit 6) change only how
            // denormals are treated, and `drop` restores the caller's mode.
            let saved = unsafe { _mm_getcsr() };
            unsafe { _mm_setcsr(saved | 0x8040) };
            Self { saved }
        }
        #[cfg(not(target_arch = "x86_64"))]
        Self {}
    }
}

impl Drop for FlushDenormals {
    #[allow(deprecated)]
    fn drop(&mut self) {
        // SAFETY: restores the mode saved in `new` on the same thread.
        #[cfg(target_arch = "x86_64")]
        unsafe {
            std::arch::x86_64::_mm_setcsr(self.saved)
        };
    }
}

/// The operands of one [`window_sum`].
struct Window<'a> {
    intensity: &'a Plane<f32>,
    factors: Option<&'a Factors>,
    v: &'a [f32],
    lo: isize,
    hi: isize,
    /// Half width of the symmetric part of the window.
    m: isize,
    inv_gamma: f32,
}

impl Window<'_> {
    /// Rows `y0..` of the output (`out`, whole rows) and the spill rows below them.
    fn rows(&self, y0: usize, out: &mut [f32], spill: &mut [f32]) {
        let _ftz = FlushDenormals::new();
        if self.factors.is_some() {
            self.rows_on::<true>(y0, out, spill)
        } else {
            self.rows_on::<false>(y0, out, spill)
        }
    }

    /// The planes the pair weights come from: the factors `a = e-`, `b = e+` (`FACTORS`, which
    /// [`Self::rows`] sets only when there are factors) or the intensities (`a = b = I`).
    #[inline(always)]
    fn weight_planes<const FACTORS: bool>(&self) -> (&[f32], &[f32]) {
        match self.factors {
            Some(f) if FACTORS => (&f.minus, &f.plus),
            _ => (&self.intensity.data, &self.intensity.data),
        }
    }

    /// [`Self::rows_generic`], compiled with AVX2 + FMA (8 lanes) where the CPU has them.
    fn rows_on<const FACTORS: bool>(&self, y0: usize, out: &mut [f32], spill: &mut [f32]) {
        #[cfg(target_arch = "x86_64")]
        {
            if std::arch::is_x86_feature_detected!("avx2")
                && std::arch::is_x86_feature_detected!("fma")
            {
                // SAFETY: the CPU supports the features the function is compiled for.
                unsafe { self.rows_avx2::<FACTORS>(y0, out, spill) };
                return;
            }
        }
        self.rows_generic::<FACTORS>(y0, out, spill);
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn rows_avx2<const FACTORS: bool>(&self, y0: usize, out: &mut [f32], spill: &mut [f32]) {
        self.rows_generic::<FACTORS>(y0, out, spill);
    }

    /// The rows' sums, with the pair weights from the factors (`FACTORS`) or from the
    /// intensities (through [`exp_neg`]); see [`Self::weight_planes`].
    #[inline(always)]
    fn rows_generic<const FACTORS: bool>(&self, y0: usize, out: &mut [f32], spill: &mut [f32]) {
        let (a, b) = self.weight_planes::<FACTORS>();
        let w = self.intensity.width;
        let h = self.intensity.height as isize;
        let (v, ig, m) = (self.v, self.inv_gamma, self.m);
        fn row(p: &[f32], w: usize, y: isize) -> &[f32] {
            let y = y as usize;
            &p[y * w..(y + 1) * w]
        }
        let n = out.len() / w;
        out.fill(0.0);
        spill.fill(0.0);
        for r in 0..n {
            let y = (y0 + r) as isize;
            let (ca, cb, vy) = (row(a, w, y), row(b, w, y), row(v, w, y));
            // One-sided offsets: the row dy = 0 and the border outside the symmetric part.
            for dy in self.lo..=self.hi {
                let yy = y + dy;
                if yy < 0 || yy >= h {
                    continue;
                }
                let (na_row, nb_row, vrow) = (row(a, w, yy), row(b, w, yy), row(v, w, yy));
                let orow = &mut out[r * w..(r + 1) * w];
                for dx in self.lo..=self.hi {
                    if dy != 0 && dy.abs() <= m && dx.abs() <= m {
                        continue;
                    }
                    let Some((x0, x1, nx0)) = span(w, dx) else {
                        continue;
                    };
                    let len = x1 - x0;
                    let (o, c_a, c_b) = (&mut orow[x0..x1], &ca[x0..x1], &cb[x0..x1]);
                    let (n_a, n_b) = (&na_row[nx0..nx0 + len], &nb_row[nx0..nx0 + len]);
                    let vv = &vrow[nx0..nx0 + len];
                    for i in 0..len {
                        o[i] += weight::<FACTORS>(c_a[i], c_b[i], n_a[i], n_b[i], ig) * vv[i];
                    }
                }
            }
            // Pairs (y, x) - (y + dy, x + dx), dy in 1..=m: one weight, both ends.
            for dy in 1..=m {
                let yy = y + dy;
                if yy >= h {
                    break;
                }
                let (na_row, nb_row, vrow) = (row(a, w, yy), row(b, w, yy), row(v, w, yy));
                let below = r + dy as usize;
                let (orow, orow2) = if below < n {
                    let (top, bottom) = out.split_at_mut(below * w);
                    (&mut top[r * w..(r + 1) * w], &mut bottom[..w])
                } else {
                    let s = (below - n) * w;
                    (&mut out[r * w..(r + 1) * w], &mut spill[s..s + w])
                };
                let (c, n) = ([ca, cb, vy], [na_row, nb_row, vrow]);
                pair_rows::<FACTORS>(c, n, m, ig, orow, orow2);
            }
        }
    }
}

/// The columns `a..b` of a row whose neighbours at `dx` are inside the row (they start at `na`).
fn span(w: usize, dx: isize) -> Option<(usize, usize, usize)> {
    let w = w as isize;
    let (a, b) = ((-dx).max(0), (w - dx).min(w));
    (a < b).then(|| (a as usize, b as usize, (a + dx) as usize))
}

/// The weight of a pair from its two pixels' operands (see [`Window::rows_generic`]).
#[inline(always)]
fn weight<const FACTORS: bool>(c_a: f32, c_b: f32, n_a: f32, n_b: f32, ig: f32) -> f32 {
    if FACTORS {
        (c_a * n_b).min(c_b * n_a)
    } else {
        exp_neg((c_a - n_a).abs() * ig)
    }
}

/// For `dx` in `-m..=m`: `wgt` = the weight of `c[x]` and `n[x + dx]`, `o[x] += wgt * vn[x + dx]`
/// and `o2[x + dx] += wgt * vc[x]` (`o2` the output row of `n`). `c` and `n` are the two rows'
/// `[a, b, v]`.
#[inline(always)]
fn pair_rows<const FACTORS: bool>(
    c: [&[f32]; 3],
    n: [&[f32]; 3],
    m: isize,
    ig: f32,
    o: &mut [f32],
    o2: &mut [f32],
) {
    let w = c[0].len();
    for dx in -m..=m {
        let Some((x0, x1, nx0)) = span(w, dx) else {
            continue;
        };
        let len = x1 - x0;
        let [c_a, c_b, vc] = c.map(|r| &r[x0..x1]);
        let [n_a, n_b, vn] = n.map(|r| &r[nx0..nx0 + len]);
        let (o, o2) = (&mut o[x0..x1], &mut o2[nx0..nx0 + len]);
        for i in 0..len {
            let wgt = weight::<FACTORS>(c_a[i], c_b[i], n_a[i], n_b[i], ig);
            o[i] += wgt * vn[i];
            o2[i] += wgt * vc[i];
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

    /// `<a, b>`, summed in f64.
    fn dot(a: &Plane<f32>, b: &Plane<f32>) -> f64 {
        a.data
            .iter()
            .zip(&b.data)
            .map(|(x, y)| (x * y) as f64)
            .sum()
    }

    /// A support plane of random zeros and ones.
    fn random_support(w: usize, h: usize, rng: &mut Rng) -> Plane<f32> {
        Plane::from_vec(w, h, (0..w * h).map(|_| rng.below(2) as f32).collect()).unwrap()
    }

    /// On a random `w x h` image (intensities `0..intensity_hi`), cost and support plane, the
    /// aggregation (gamma 2) equals the literal Eq 10 ([`brute`]), without and with the support.
    fn assert_random_scene_is_brute(
        rng: &mut Rng,
        (w, h, k): (usize, usize, usize),
        intensity_hi: f32,
    ) {
        let img = random_plane(w, h, 0.0, intensity_hi, rng);
        let c = random_plane(w, h, 0.0, 1.0, rng);
        let s = random_support(w, h, rng);
        let mut agg = AswAggregator::new(k, 2.0);
        for sup in [None, Some(&s)] {
            let mut out = Plane::new(w, h);
            agg.aggregate(&img, &c, sup, &mut out);
            let r = brute(&img, &c, sup, k as isize, 2.0);
            for (i, (a, b)) in out.data.iter().zip(&r.data).enumerate() {
                assert!((a - b).abs() < 1e-5, "{w}x{h} k{k} pixel {i}: {a} vs {b}");
            }
        }
    }

    /// The plain mean of `c` over the `2k x 2k` window of pixel `(x, y)` (inside the image).
    fn box_mean(c: &Plane<f32>, x: usize, y: usize, k: usize) -> f32 {
        let mut s = 0.0;
        for yy in y - k..y + k {
            for xx in x - k..x + k {
                s += c.get(xx, yy);
            }
        }
        s / (4 * k * k) as f32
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
            assert_random_scene_is_brute(&mut rng, (w, h, k), 40.0);
        }
    }

    #[test]
    fn both_weight_forms_match_brute_force_over_the_full_intensity_range() {
        // 0..255 intensities: gamma 2 takes the factors (half range / gamma = 64), gamma 0.5
        // the polynomial exp (256 > 80); both give Eq 10, extreme pairs' weights included.
        let mut rng = Rng::new(21);
        let (w, h, k) = (23usize, 17usize, 4usize);
        let mut img = random_plane(w, h, 0.0, 255.0, &mut rng);
        img.data[5] = 0.0;
        img.data[6] = 255.0;
        let c = random_plane(w, h, 0.0, 1.0, &mut rng);
        for gamma in [2.0f32, 0.5] {
            let mut factors = None;
            Factors::update(&mut factors, &img, 1.0 / gamma);
            let uses_factors = factors.is_some();
            assert_eq!(uses_factors, gamma == 2.0);
            let mut out = Plane::new(w, h);
            AswAggregator::new(k, gamma).aggregate(&img, &c, None, &mut out);
            let r = brute(&img, &c, None, k as isize, gamma);
            for (i, (a, b)) in out.data.iter().zip(&r.data).enumerate() {
                assert!((a - b).abs() < 1e-5, "gamma {gamma} pixel {i}: {a} vs {b}");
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
            let s = random_support(w, h, &mut rng);
            let mut agg = AswAggregator::new(k, 2.0);
            for sup in [None, Some(&s)] {
                let mut ac = Plane::new(w, h);
                agg.aggregate(&img, &c, sup, &mut ac);
                let mut ato = Plane::new(w, h);
                agg.adjoint(&img, &o, sup, &mut ato);
                let (lhs, rhs) = (dot(&ac, &o), dot(&c, &ato));
                assert!((lhs - rhs).abs() < 1e-4 * lhs.abs().max(1.0), "{lhs} {rhs}");
            }
        }
    }

    #[test]
    fn threaded_pairs_and_spills_match_brute_force() {
        // Above 64k pixels the rows split over threads, and the pairs of a chunk's last rows
        // add to the next chunk through its spill: every pixel equals the literal Eq 10.
        let mut rng = Rng::new(11);
        let (w, h, k) = (257usize, 260usize, 3usize);
        assert_random_scene_is_brute(&mut rng, (w, h, k), 30.0);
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
        assert!((out.get(x, y) - box_mean(&c, x, y, k)).abs() < 1e-5);
        // row at the threads' chunk boundary equals the brute force as well
        let yb = h.div_ceil(2);
        assert!((out.get(x, yb) - box_mean(&c, x, yb, k)).abs() < 1e-5);
    }
}
