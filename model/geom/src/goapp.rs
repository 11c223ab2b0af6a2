//! GOAPP: geometry-based occlusion-aware post-processing (paper Alg 2).
//!
//! For every row, occluded and left-exclusive pixels (mask from [`crate::occlusion`]) get new
//! disparities from their visible neighbours:
//! - the *leading run* (the occluded pixels before the row's first visible pixel: the
//!   left-exclusive band, which has no background to its left) is filled right to left, each pixel
//!   with the mean of the `N` pixels to its right;
//! - every other occluded pixel is filled left to right with the mean of the `N` pixels to its left,
//!   the background side of an occlusion (the occluder is always to the right, Eq 7).
//!
//! Filled values feed the next ones in both directions, as in the paper.
//!
//! # How the garbled pseudo-code is read
//! Alg 2 writes `D_{i,j} <- 1/N sum_{m=N+1}^{1} M(i, j+m)` and `sum_{m=-N-1}^{-1}`: it sums the mask
//! `M` where the disparity `D` is meant, and its bounds are off by one. We read them as
//! `mean(D[i, j+1 ..= j+N])` and `mean(D[i, j-N ..= j-1])`. The first loop's `k` is the last index of
//! the leading occluded run (`M[i, 0..=k] = 1`, `M[i, k+1] = 0`); the paper's second loop runs over
//! every column after `k` and we change only the occluded ones there, leaving visible pixels intact.
//! Near the row ends fewer than `N` neighbours exist: the mean is over those that do. The left
//! window of an interior hole stops at the first visible pixel: the leading run is not background.
//! A row with no visible pixel is left unchanged (there is nothing to fill from).
//!
//! Departure: the paper fills the leading run first; we fill it last, so that its right-hand
//! window (which can reach past the first visible pixel into an occluded pixel) reads filled values
//! instead of the unreliable predictions GOAPP exists to replace. The two orders differ only when an
//! occluded pixel lies within `N` of the row's first visible pixel.
//!
//! # Fixed latency
//! The work per image is the same whatever its content: both passes run over every column of
//! every row (the right-to-left pass that fills the leading run is not cut short at its end), the
//! window means are running sums (one add and one subtract per pixel), and whether a pixel is
//! kept or filled is a select, not a branch. A filled value depends on the previous ones, a
//! serial chain of a division and two adds per pixel; sixteen rows are processed together in SIMD
//! lanes (rows are independent), as two interleaved chains of eight lanes, so that chain is paid
//! once per sixteen pixels. On x86-64 with AVX2 the two passes are explicit AVX2 code (blends
//! from the mask, no branch on data); elsewhere a portable version of the same arithmetic runs,
//! and the two give bit-identical results (tested). The benchmark (`benches/benches/geometry.rs`)
//! times an unoccluded and a 40 %-occluded image side by side.

use crate::plane::{DisparityMap, Mask};

/// Default neighbourhood size `N` (paper: 10).
pub const DEFAULT_NEIGHBOURS: usize = 10;

/// Rows processed together: independent rows run in SIMD lanes, which hides the serial
/// dependency of a filled value on the previous ones (see "Fixed latency" above).
const LANES: usize = 16;
type Lanes = [f32; LANES];
/// Per-lane mask word: all ones = occluded, 0 = visible (the layout AVX2 blends read).
type MaskLanes = [u32; LANES];

/// GOAPP with its scratch preallocated; build once per width, apply to every frame.
#[derive(Clone, Debug)]
pub struct Goapp {
    neighbours: usize,
    /// `LANES` rows, column-interleaved: `rows[j][r]` is column `j` of row `r` of the block.
    rows: Vec<Lanes>,
    /// The block's occlusion mask, interleaved the same way.
    occluded: Vec<MaskLanes>,
    /// Run the AVX2 passes (detected once, in `new`).
    avx2: bool,
}

impl Goapp {
    pub fn new(width: usize, neighbours: usize) -> Self {
        Self {
            neighbours: neighbours.max(1),
            rows: vec![[0.0; LANES]; width],
            occluded: vec![[0; LANES]; width],
            avx2: simd::available(),
        }
    }

    /// The same arithmetic without SIMD intrinsics (for comparing the two paths).
    pub fn portable(mut self) -> Self {
        self.avx2 = false;
        self
    }

    pub fn neighbours(&self) -> usize {
        self.neighbours
    }

    /// Fills the occluded pixels of `disp` in place. `mask` must have the same size; a mask of
    /// another size is a caller bug and leaves `disp` unchanged (returns `false`).
    pub fn apply(&mut self, disp: &mut DisparityMap, mask: &Mask) -> bool {
        if !disp.same_size(mask) {
            return false;
        }
        let w = disp.width;
        for y0 in (0..disp.height).step_by(LANES) {
            let lanes = LANES.min(disp.height - y0);
            let span = y0 * w..(y0 + lanes) * w;
            self.apply_rows(&mut disp.data[span.clone()], &mask.data[span], w);
        }
        true
    }

    /// One row, in place. `disp.len() == mask.len()`.
    pub fn apply_row(&mut self, disp: &mut [f32], mask: &[u8]) {
        let w = disp.len().min(mask.len());
        self.apply_rows(&mut disp[..w], &mask[..w], w);
    }

    /// Up to `LANES` consecutive rows of width `w` (`disp.len() == mask.len() == rows * w`).
    fn apply_rows(&mut self, disp: &mut [f32], mask: &[u8], w: usize) {
        if self.rows.len() < w {
            // Only when called with a wider row than promised; the steady state never gets here.
            self.rows.resize(w, [0.0; LANES]);
            self.occluded.resize(w, [0; LANES]);
        }
        let lanes = disp.len() / w.max(1);
        let (rows, occluded) = (&mut self.rows[..w], &mut self.occluded[..w]);
        // Each row's first visible pixel (w: none, the row stays as it is); lanes past the image
        // are visible zeros, computed and thrown away.
        let mut first_visible = [0i32; LANES];
        for (r, fv) in first_visible.iter_mut().enumerate().take(lanes) {
            *fv = first_visible_of(&mask[r * w..(r + 1) * w]);
        }
        // Interleave (the SIMD path transposes 8x8 tiles of full blocks; the rest is scalar).
        let done = if self.avx2 && lanes == LANES {
            simd::interleave(disp, mask, w, rows, occluded)
        } else {
            0
        };
        for r in 0..LANES {
            for j in done..w {
                let (d, m) = if r < lanes {
                    (disp[r * w + j], mask[r * w + j])
                } else {
                    (0.0, 0)
                };
                rows[j][r] = d;
                occluded[j][r] = u32::from(m != 0).wrapping_neg();
            }
        }
        if self.avx2 {
            simd::fill_after_first_visible(rows, occluded, &first_visible, self.neighbours);
            simd::fill_leading_runs(rows, &first_visible, self.neighbours);
        } else {
            fill_after_first_visible(rows, occluded, &first_visible, self.neighbours);
            fill_leading_runs(rows, &first_visible, self.neighbours);
        }
        let done = if self.avx2 && lanes == LANES {
            simd::deinterleave(rows, disp, w)
        } else {
            0
        };
        for r in 0..lanes {
            for j in done..w {
                disp[r * w + j] = rows[j][r];
            }
        }
    }
}

/// Index of the first visible pixel of a mask row (its length when there is none), as a min over
/// every pixel rather than an early exit: the mask is data, its pattern must not steer the cost.
fn first_visible_of(mask_row: &[u8]) -> i32 {
    let w = mask_row.len() as i32;
    mask_row
        .iter()
        .zip(0..w)
        .fold(w, |acc, (&m, j)| acc.min(if m != 0 { w } else { j }))
}

/// `if c { a } else { b }` as bit operations: the result always depends on both inputs, so the
/// compiler cannot turn it into a branch whose cost would depend on the mask.
#[inline(always)]
fn select(c: bool, a: f32, b: f32) -> f32 {
    let m = (c as u32).wrapping_neg();
    f32::from_bits((a.to_bits() & m) | (b.to_bits() & !m))
}

/// Left to right: an occluded pixel after the first visible one gets the mean of the (up to) `n`
/// pixels to its left, not reaching back before the first visible pixel. Selects, not branches:
/// every pixel takes the same path whatever the mask says.
fn fill_after_first_visible(
    rows: &mut [Lanes],
    occluded: &[MaskLanes],
    first_visible: &[i32; LANES],
    n: usize,
) {
    let mut sum: Lanes = [0.0; LANES];
    let mut count: Lanes = [0.0; LANES];
    for j in 0..rows.len() {
        let leaving = j.checked_sub(n).map(|k| rows[k]);
        let col = &mut rows[j];
        for r in 0..LANES {
            let in_window = j as i32 >= first_visible[r];
            let fill = sum[r] / count[r].max(1.0);
            let v = select(occluded[j][r] != 0 && in_window, fill, col[r]);
            col[r] = v;
            sum[r] += select(in_window, v, 0.0);
            count[r] += select(in_window, 1.0, 0.0);
            if let Some(old) = leaving {
                let leaves = (j - n) as i32 >= first_visible[r];
                sum[r] -= select(leaves, old[r], 0.0);
                count[r] -= select(leaves, 1.0, 0.0);
            }
        }
    }
}

/// Right to left: the leading run (before the first visible pixel) gets the mean of the (up to)
/// `n` pixels to its right, which by now are visible or already filled. Runs over the whole row
/// so its cost does not depend on the run's length.
fn fill_leading_runs(rows: &mut [Lanes], first_visible: &[i32; LANES], n: usize) {
    let w = rows.len() as i32;
    let mut sum: Lanes = [0.0; LANES];
    let mut count = 0.0f32;
    for j in (0..rows.len()).rev() {
        let col = rows[j];
        let mut out = col;
        for r in 0..LANES {
            let in_run = (j as i32) < first_visible[r] && first_visible[r] < w;
            let fill = sum[r] / count.max(1.0);
            out[r] = select(in_run, fill, col[r]);
        }
        rows[j] = out;
        // Window for column j - 1: rows[j ..= j + n - 1].
        let leaving = rows.get(j + n).copied();
        for r in 0..LANES {
            sum[r] += out[r];
            if let Some(old) = leaving {
                sum[r] -= old[r];
            }
        }
        count = (count + 1.0).min(n as f32);
    }
}

/// The two passes in AVX2: the portable passes above, operation for operation (same order of
/// adds, subtracts and divisions, no FMA), on two interleaved 8-lane halves of the block.
mod simd {
    use super::{LANES, Lanes, MaskLanes};

    pub fn available() -> bool {
        #[cfg(target_arch = "x86_64")]
        {
            std::arch::is_x86_feature_detected!("avx2")
        }
        #[cfg(not(target_arch = "x86_64"))]
        {
            false
        }
    }

    pub fn fill_after_first_visible(
        rows: &mut [Lanes],
        occluded: &[MaskLanes],
        first_visible: &[i32; LANES],
        n: usize,
    ) {
        #[cfg(target_arch = "x86_64")]
        // SAFETY: called only when `available()` (AVX2 detected at run time).
        unsafe {
            x86::fill_after_first_visible(rows, occluded, first_visible, n)
        }
        #[cfg(not(target_arch = "x86_64"))]
        super::fill_after_first_visible(rows, occluded, first_visible, n)
    }

    /// Columns `0..8 * (w / 8)` of a full block of rows into `rows` / `occluded`; returns how
    /// many columns it did (the caller does the rest). The safe entry restates the signature of
    /// the `#[target_feature]` kernel it checks and calls.
    pub fn interleave(
        disp: &[f32],
        mask: &[u8],
        w: usize,
        rows: &mut [Lanes],
        occluded: &mut [MaskLanes],
    ) -> usize {
        #[cfg(target_arch = "x86_64")]
        // SAFETY: called only when `available()`; the slices hold LANES rows of `w`.
        unsafe {
            x86::interleave(disp, mask, w, rows, occluded)
        }
        #[cfg(not(target_arch = "x86_64"))]
        0
    }

    /// The inverse of [`interleave`] for the disparities; returns the columns done.
    pub fn deinterleave(rows: &[Lanes], disp: &mut [f32], w: usize) -> usize {
        #[cfg(target_arch = "x86_64")]
        // SAFETY: called only when `available()`; `disp` holds LANES rows of `w`.
        unsafe {
            x86::deinterleave(rows, disp, w)
        }
        #[cfg(not(target_arch = "x86_64"))]
        0
    }

    pub fn fill_leading_runs(rows: &mut [Lanes], first_visible: &[i32; LANES], n: usize) {
        #[cfg(target_arch = "x86_64")]
        // SAFETY: called only when `available()` (AVX2 detected at run time).
        unsafe {
            x86::fill_leading_runs(rows, first_visible, n)
        }
        #[cfg(not(target_arch = "x86_64"))]
        super::fill_leading_runs(rows, first_visible, n)
    }

    #[cfg(target_arch = "x86_64")]
    mod x86 {
        use super::{LANES, Lanes, MaskLanes};
        use std::arch::x86_64::*;

        const _: () = assert!(LANES == 16);

        /// Lanes 0..8 and 8..16 of a 16-lane array.
        #[inline(always)]
        unsafe fn load2(p: &[f32; LANES]) -> [__m256; 2] {
            unsafe {
                [
                    _mm256_loadu_ps(p.as_ptr()),
                    _mm256_loadu_ps(p.as_ptr().add(8)),
                ]
            }
        }

        #[inline(always)]
        unsafe fn store2(p: &mut [f32; LANES], v: [__m256; 2]) {
            unsafe {
                _mm256_storeu_ps(p.as_mut_ptr(), v[0]);
                _mm256_storeu_ps(p.as_mut_ptr().add(8), v[1]);
            }
        }

        #[inline(always)]
        unsafe fn load2i(p: &[i32; LANES]) -> [__m256i; 2] {
            unsafe {
                [
                    _mm256_loadu_si256(p.as_ptr().cast()),
                    _mm256_loadu_si256(p.as_ptr().add(8).cast()),
                ]
            }
        }

        #[inline(always)]
        unsafe fn load2m(p: &MaskLanes) -> [__m256; 2] {
            unsafe {
                [
                    _mm256_loadu_ps(p.as_ptr().cast()),
                    _mm256_loadu_ps(p.as_ptr().add(8).cast()),
                ]
            }
        }

        /// 8x8 transpose: `r[i]` = row i of a tile in, column i of it out.
        #[inline(always)]
        unsafe fn transpose8(r: [__m256; 8]) -> [__m256; 8] {
            unsafe {
                let t0 = _mm256_unpacklo_ps(r[0], r[1]);
                let t1 = _mm256_unpackhi_ps(r[0], r[1]);
                let t2 = _mm256_unpacklo_ps(r[2], r[3]);
                let t3 = _mm256_unpackhi_ps(r[2], r[3]);
                let t4 = _mm256_unpacklo_ps(r[4], r[5]);
                let t5 = _mm256_unpackhi_ps(r[4], r[5]);
                let t6 = _mm256_unpacklo_ps(r[6], r[7]);
                let t7 = _mm256_unpackhi_ps(r[6], r[7]);
                let u0 = _mm256_shuffle_ps::<0x44>(t0, t2);
                let u1 = _mm256_shuffle_ps::<0xEE>(t0, t2);
                let u2 = _mm256_shuffle_ps::<0x44>(t1, t3);
                let u3 = _mm256_shuffle_ps::<0xEE>(t1, t3);
                let u4 = _mm256_shuffle_ps::<0x44>(t4, t6);
                let u5 = _mm256_shuffle_ps::<0xEE>(t4, t6);
                let u6 = _mm256_shuffle_ps::<0x44>(t5, t7);
                let u7 = _mm256_shuffle_ps::<0xEE>(t5, t7);
                [
                    _mm256_permute2f128_ps::<0x20>(u0, u4),
                    _mm256_permute2f128_ps::<0x20>(u1, u5),
                    _mm256_permute2f128_ps::<0x20>(u2, u6),
                    _mm256_permute2f128_ps::<0x20>(u3, u7),
                    _mm256_permute2f128_ps::<0x31>(u0, u4),
                    _mm256_permute2f128_ps::<0x31>(u1, u5),
                    _mm256_permute2f128_ps::<0x31>(u2, u6),
                    _mm256_permute2f128_ps::<0x31>(u3, u7),
                ]
            }
        }

        #[target_feature(enable = "avx2")]
        pub unsafe fn interleave(
            disp: &[f32],
            mask: &[u8],
            w: usize,
            rows: &mut [Lanes],
            occluded: &mut [MaskLanes],
        ) -> usize {
            let tiles = w / 8;
            assert!(disp.len() >= LANES * w && mask.len() >= LANES * w);
            assert!(rows.len() >= w && occluded.len() >= w);
            let zero = _mm256_setzero_si256();
            for half in 0..2 {
                for t in 0..tiles {
                    let j0 = 8 * t;
                    let mut d = [_mm256_setzero_ps(); 8];
                    let mut m = [_mm256_setzero_ps(); 8];
                    for i in 0..8 {
                        let at = (8 * half + i) * w + j0;
                        // SAFETY: at + 8 <= LANES * w (asserted above).
                        unsafe {
                            d[i] = _mm256_loadu_ps(disp.as_ptr().add(at));
                            let bytes = _mm_loadl_epi64(mask.as_ptr().add(at).cast());
                            let visible = _mm256_cmpeq_epi32(_mm256_cvtepu8_epi32(bytes), zero);
                            // all ones where occluded (m != 0)
                            m[i] = _mm256_castsi256_ps(_mm256_xor_si256(
                                visible,
                                _mm256_cmpeq_epi32(zero, zero),
                            ));
                        }
                    }
                    let (dc, mc) = unsafe { (transpose8(d), transpose8(m)) };
                    for k in 0..8 {
                        // SAFETY: j0 + k < w <= rows.len(); lanes 8*half..8*half+8 of 16.
                        unsafe {
                            _mm256_storeu_ps(rows[j0 + k].as_mut_ptr().add(8 * half), dc[k]);
                            _mm256_storeu_ps(
                                occluded[j0 + k].as_mut_ptr().add(8 * half).cast(),
                                mc[k],
                            );
                        }
                    }
                }
            }
            8 * tiles
        }

        #[target_feature(enable = "avx2")]
        pub unsafe fn deinterleave(rows: &[Lanes], disp: &mut [f32], w: usize) -> usize {
            let tiles = w / 8;
            assert!(disp.len() >= LANES * w && rows.len() >= w);
            for half in 0..2 {
                for t in 0..tiles {
                    let j0 = 8 * t;
                    let mut c = [_mm256_setzero_ps(); 8];
                    for (k, ck) in c.iter_mut().enumerate() {
                        // SAFETY: j0 + k < w <= rows.len().
                        *ck = unsafe { _mm256_loadu_ps(rows[j0 + k].as_ptr().add(8 * half)) };
                    }
                    let r = unsafe { transpose8(c) };
                    for (i, ri) in r.iter().enumerate() {
                        // SAFETY: (8 * half + i) * w + j0 + 8 <= LANES * w (asserted above).
                        unsafe {
                            _mm256_storeu_ps(disp.as_mut_ptr().add((8 * half + i) * w + j0), *ri)
                        };
                    }
                }
            }
            8 * tiles
        }

        #[target_feature(enable = "avx2")]
        pub unsafe fn fill_after_first_visible(
            rows: &mut [Lanes],
            occluded: &[MaskLanes],
            first_visible: &[i32; LANES],
            n: usize,
        ) {
            let fv = unsafe { load2i(first_visible) };
            let (zero, one) = (_mm256_setzero_ps(), _mm256_set1_ps(1.0));
            let mut sum = [zero; 2];
            let mut count = [zero; 2];
            for j in 0..rows.len().min(occluded.len()) {
                let jv = _mm256_set1_epi32(j as i32);
                let col = unsafe { load2(&rows[j]) };
                let occ = unsafe { load2m(&occluded[j]) };
                let leaving = if j >= n {
                    Some((
                        unsafe { load2(&rows[j - n]) },
                        _mm256_set1_epi32((j - n) as i32),
                    ))
                } else {
                    None
                };
                let mut out = col;
                for h in 0..2 {
                    // before = first_visible > j: not yet in the window (all-ones lanes).
                    let before = _mm256_castsi256_ps(_mm256_cmpgt_epi32(fv[h], jv));
                    let fill = _mm256_div_ps(sum[h], _mm256_max_ps(count[h], one));
                    let v = _mm256_blendv_ps(col[h], fill, _mm256_andnot_ps(before, occ[h]));
                    out[h] = v;
                    sum[h] = _mm256_add_ps(sum[h], _mm256_andnot_ps(before, v));
                    count[h] = _mm256_add_ps(count[h], _mm256_andnot_ps(before, one));
                    if let Some((old, kv)) = leaving {
                        let kept = _mm256_castsi256_ps(_mm256_cmpgt_epi32(fv[h], kv));
                        sum[h] = _mm256_sub_ps(sum[h], _mm256_andnot_ps(kept, old[h]));
                        count[h] = _mm256_sub_ps(count[h], _mm256_andnot_ps(kept, one));
                    }
                }
                unsafe { store2(&mut rows[j], out) };
            }
        }

        #[target_feature(enable = "avx2")]
        pub unsafe fn fill_leading_runs(
            rows: &mut [Lanes],
            first_visible: &[i32; LANES],
            n: usize,
        ) {
            let w = rows.len();
            let fv = unsafe { load2i(first_visible) };
            let wv = _mm256_set1_epi32(w as i32);
            // Rows with no visible pixel (first_visible == w) are left unchanged.
            let has_visible = [0, 1].map(|h| _mm256_cmpgt_epi32(wv, fv[h]));
            let mut sum = [_mm256_setzero_ps(); 2];
            let mut count = 0.0f32;
            for j in (0..w).rev() {
                let jv = _mm256_set1_epi32(j as i32);
                let col = unsafe { load2(&rows[j]) };
                let fill_div = _mm256_set1_ps(count.max(1.0));
                let mut out = col;
                for h in 0..2 {
                    let in_run = _mm256_castsi256_ps(_mm256_and_si256(
                        _mm256_cmpgt_epi32(fv[h], jv),
                        has_visible[h],
                    ));
                    let fill = _mm256_div_ps(sum[h], fill_div);
                    out[h] = _mm256_blendv_ps(col[h], fill, in_run);
                }
                unsafe { store2(&mut rows[j], out) };
                let leaving = if j + n < w {
                    Some(unsafe { load2(&rows[j + n]) })
                } else {
                    None
                };
                for h in 0..2 {
                    sum[h] = _mm256_add_ps(sum[h], out[h]);
                    if let Some(old) = leaving {
                        sum[h] = _mm256_sub_ps(sum[h], old[h]);
                    }
                }
                count = (count + 1.0).min(n as f32);
            }
        }
    }
}

/// Convenience for offline use (allocates); the runtime keeps a [`Goapp`].
pub fn goapp(disp: &mut DisparityMap, mask: &Mask, neighbours: usize) -> bool {
    Goapp::new(disp.width, neighbours).apply(disp, mask)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::Rng;

    /// Straight reading of Alg 2 (in our order: interior holes, then the leading run) with
    /// explicit window loops (O(W*N)).
    fn reference_row(d: &mut [f32], m: &[u8], n: usize) {
        let w = d.len();
        let Some(k1) = m.iter().position(|&v| v == 0) else {
            return;
        };
        for j in k1..w {
            if m[j] != 0 {
                let lo = j.saturating_sub(n).max(k1);
                let vals: Vec<f32> = (lo..j).map(|i| d[i]).collect();
                d[j] = (vals.iter().map(|&v| v as f64).sum::<f64>() / vals.len() as f64) as f32;
            }
        }
        for j in (0..k1).rev() {
            let hi = (j + n).min(w - 1);
            let vals: Vec<f32> = (j + 1..=hi).map(|i| d[i]).collect();
            d[j] = (vals.iter().map(|&v| v as f64).sum::<f64>() / vals.len() as f64) as f32;
        }
    }

    fn random_case(rng: &mut Rng, w: usize) -> (Vec<f32>, Vec<u8>) {
        let d: Vec<f32> = (0..w).map(|_| rng.range(0.0, 50.0)).collect();
        let mut m = vec![0u8; w];
        let lead = rng.below(w.min(12) + 1);
        m[..lead].fill(1);
        let mut j = lead;
        while j < w {
            if rng.bool(0.1) {
                let len = 1 + rng.below(15);
                for v in m.iter_mut().skip(j).take(len) {
                    *v = 1;
                }
                j += len;
            }
            j += 1;
        }
        (d, m)
    }

    #[test]
    fn equals_reference_on_random_rows() {
        let mut rng = Rng::new(11);
        for trial in 0..500 {
            let w = 1 + rng.below(60);
            let n = 1 + trial % 12;
            let (d, m) = random_case(&mut rng, w);
            let mut fast = d.clone();
            Goapp::new(w, n).apply_row(&mut fast, &m);
            let mut slow = d.clone();
            reference_row(&mut slow, &m, n);
            for (a, b) in fast.iter().zip(&slow) {
                assert!(
                    (a - b).abs() <= 1e-4 * b.abs().max(1.0),
                    "trial {trial}: {fast:?} vs {slow:?}"
                );
            }
        }
    }

    #[test]
    fn whole_image_in_lanes_equals_reference_per_row() {
        let mut rng = Rng::new(21);
        let (w, h) = (45, 19); // a full block of 16 rows and a partial one
        let mut disp = DisparityMap::new(w, h);
        let mut mask = Mask::new(w, h);
        for y in 0..h {
            let (d, mut m) = random_case(&mut rng, w);
            if y == 4 {
                m.fill(1); // a row with no visible pixel stays as it is
            }
            disp.row_mut(y).copy_from_slice(&d);
            mask.row_mut(y).copy_from_slice(&m);
        }
        let mut expected = disp.clone();
        for y in 0..h {
            reference_row(expected.row_mut(y), mask.row(y), 7);
        }
        assert!(Goapp::new(w, 7).apply(&mut disp, &mask));
        for (a, b) in disp.data.iter().zip(&expected.data) {
            assert!((a - b).abs() <= 1e-4 * b.abs().max(1.0), "{a} vs {b}");
        }
    }

    #[test]
    fn visible_untouched_occluded_filled_finite() {
        let mut rng = Rng::new(5);
        let (w, h) = (80, 20);
        let mut disp = DisparityMap::new(w, h);
        let mut mask = Mask::new(w, h);
        for y in 0..h {
            let (d, m) = random_case(&mut rng, w);
            disp.row_mut(y).copy_from_slice(&d);
            mask.row_mut(y).copy_from_slice(&m);
        }
        // Mark occluded pixels with a sentinel that no mean of visible values can produce.
        let original = disp.clone();
        for (d, &m) in disp.data.iter_mut().zip(&mask.data) {
            if m != 0 {
                *d = -1000.0;
            }
        }
        let mut g = Goapp::new(w, DEFAULT_NEIGHBOURS);
        assert!(g.apply(&mut disp, &mask));
        for i in 0..w * h {
            assert!(disp.data[i].is_finite());
            if mask.data[i] == 0 {
                assert_eq!(disp.data[i], original.data[i]);
            } else {
                assert!((0.0..=50.0).contains(&disp.data[i]), "{}", disp.data[i]);
            }
        }
    }

    #[test]
    fn simd_and_portable_paths_are_bit_identical() {
        let mut rng = Rng::new(31);
        for (w, h, n) in [
            (45usize, 19usize, 7usize),
            (130, 40, 10),
            (9, 33, 1),
            (64, 16, 30),
        ] {
            let mut disp = DisparityMap::new(w, h);
            let mut mask = Mask::new(w, h);
            for y in 0..h {
                let (d, mut m) = random_case(&mut rng, w);
                if y % 7 == 3 {
                    m.fill(1);
                }
                disp.row_mut(y).copy_from_slice(&d);
                mask.row_mut(y).copy_from_slice(&m);
            }
            let mut a = disp.clone();
            let mut b = disp.clone();
            Goapp::new(w, n).apply(&mut a, &mask);
            Goapp::new(w, n).portable().apply(&mut b, &mask);
            let bits = |d: &DisparityMap| d.data.iter().map(|v| v.to_bits()).collect::<Vec<_>>();
            assert_eq!(bits(&a), bits(&b), "{w}x{h} n {n}");
        }
    }

    #[test]
    fn hand_computed_row() {
        // N = 2: leading run [0, 1] from the right, an interior hole at 4 from the left.
        let mut d = vec![0.0, 0.0, 4.0, 8.0, 99.0, 2.0];
        let m = [1, 1, 0, 0, 1, 0];
        Goapp::new(6, 2).apply_row(&mut d, &m);
        // j=1: mean(4, 8) = 6; j=0: mean(6, 4) = 5; j=4: mean(4, 8) = 6.
        assert_eq!(d, vec![5.0, 6.0, 4.0, 8.0, 6.0, 2.0]);
    }

    #[test]
    fn fully_occluded_row_and_wrong_mask_size_unchanged() {
        let mut d = vec![1.0, 2.0, 3.0];
        Goapp::new(3, 10).apply_row(&mut d, &[1, 1, 1]);
        assert_eq!(d, vec![1.0, 2.0, 3.0]);
        let mut disp = DisparityMap::filled(3, 2, 1.0);
        assert!(!goapp(&mut disp, &Mask::new(2, 2), 10));
    }
}
