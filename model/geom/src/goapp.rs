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
//! serial chain of a division and two adds per pixel; 32 rows are processed together in SIMD
//! lanes (rows are independent), as four interleaved chains of eight lanes, so that chain is
//! paid once per 32 pixels. A short last block of rows is padded with visible zeros to 32 rows,
//! so every block runs the same code. On x86-64 with AVX2 the two passes are explicit AVX2 code
//! (blends from the mask, no branch on data); elsewhere a portable version of the same
//! arithmetic runs, and the two give bit-identical results (tested). The benchmark
//! (`benches/benches/geometry.rs`) times an unoccluded and a 40 %-occluded image side by side.
//!
//! # Speed
//! The AVX2 passes (module `fused`) transpose the block's rows into columns tile by tile
//! (8 columns) inside pass 1, just before they are needed, and back inside pass 2: the
//! transposes are throughput work and the passes a latency chain, so the core overlaps them,
//! and the block makes one trip through memory instead of three. Pass 1 also finds each row's
//! first visible pixel (a count of the columns before it, from the staged mask) instead of a
//! scan of its own, and derives the window's count from it rather than carrying one: with four
//! groups of lanes the carried counts had pushed the sums out of the registers, onto the stack
//! and into the chain (about 10 % of GOAPP's time, alternated runs). No output is a blend of a value loaded from the address it is stored to:
//! LLVM turns that pattern into a masked store (`vmaskmovps`), which on AMD CPUs is slow and
//! defeats store-to-load forwarding; it was most of the old pass 2's time.
//! Measured, kept: 32 rows in four chains instead of 16 in two (16: two to three times slower in alternated runs,
//! 48: no clear gain under the noise of a shared machine). Not done: multiplying by a reciprocal
//! of the count (it would change the rounding, hence the definition) and an AVX-512 version.
//!
//! Thread CPU time, 1242x375, `N` = 10 (`cargo bench -p gousm-benches --bench geometry --
//! zzz_none`, its `cpu_table`), AMD EPYC (Zen 4), 2 cores under KVM, 2026-12-20, a training job
//! running on the other core (load average about 2.7: above the idle figures), range of the
//! medians (of 200) of three runs alternated with the bench binary of the previous code:
//!
//! | 1242x375, ms | before (16 rows, separate transposes) | after |
//! |---|---|---|
//! | GOAPP on the occlusion mask (input copy subtracted) | 1.06-1.10 | 0.66-0.79 |
//! | occlusion mask (AVX-512) + GOAPP | 3.96-4.76 | 1.45-1.71 |
//!
//! On a busier machine later (three alternated runs, the code before taking 5.66-6.15 ms for
//! mask + GOAPP instead of 3.6 idle) mask + GOAPP took 2.32-2.88 ms, but GOAPP alone showed no
//! clear gain (before 1.01-1.43, after 1.29-1.87 ms; the figure subtracts a separately timed,
//! memory-bound copy of the input, which varies as much under such load). Those runs include the
//! count derived in pass 1, which in alternated runs of a small timing loop (six each, 1242x375,
//! same machine) took GOAPP from 0.50-0.65 to 0.43-0.64 ms (medians 0.51 and 0.46).

use crate::plane::{DisparityMap, Mask};

/// Rows processed together (see "Fixed latency"): a band of rows that starts at a multiple of
/// this is processed exactly as inside the whole image.
pub const BAND_ROWS: usize = LANES;

/// Default neighbourhood size `N` (paper: 10).
pub const DEFAULT_NEIGHBOURS: usize = 10;

/// Rows processed together: independent rows run in SIMD lanes, which hides the serial
/// dependency of a filled value on the previous ones (see "Fixed latency" above). Four chains
/// of eight AVX2 lanes: the divider and the shuffles of the transposes have the throughput.
const LANES: usize = 32;
type Lanes = [f32; LANES];
/// Per-lane mask word: all ones = occluded, 0 = visible (the layout AVX2 blends read).
type MaskLanes = [u32; LANES];

/// GOAPP with its scratch preallocated; build once per width, apply to every frame.
#[derive(Clone, Debug)]
pub struct Goapp {
    neighbours: usize,
    /// `LANES` rows, column-interleaved: `rows[j][r]` is column `j` of row `r` of the block.
    rows: Vec<Lanes>,
    /// The block's occlusion mask, interleaved the same way (portable path).
    occluded: Vec<MaskLanes>,
    /// The last columns of pass 2 (AVX2 path): a power of two, more than `neighbours`, >= 8.
    ring: Vec<Lanes>,
    /// A short last block of rows, padded to `LANES` rows (disparities, mask).
    pad: (Vec<f32>, Vec<u8>),
    /// Run the AVX2 passes (detected once, in `new`).
    avx2: bool,
}

impl Goapp {
    pub fn new(width: usize, neighbours: usize) -> Self {
        let neighbours = neighbours.max(1);
        Self {
            neighbours,
            rows: vec![[0.0; LANES]; width],
            occluded: vec![[0; LANES]; width],
            ring: vec![[0.0; LANES]; (neighbours + 1).next_power_of_two().max(8)],
            pad: (vec![0.0; LANES * width], vec![0; LANES * width]),
            avx2: simd_available(),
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
        self.apply_band(&mut disp.data, &mask.data, disp.width);
        true
    }

    /// [`Self::apply`] on consecutive rows of width `w` (`disp` and `mask` hold the same whole
    /// number of rows): a band of an image. Bands that start at a multiple of [`BAND_ROWS`]
    /// rows give, together, exactly the whole image's result (the same blocks of rows).
    pub fn apply_band(&mut self, disp: &mut [f32], mask: &[u8], w: usize) {
        if w == 0 {
            return;
        }
        let height = disp.len().min(mask.len()) / w;
        for y0 in (0..height).step_by(LANES) {
            let lanes = LANES.min(height - y0);
            let span = y0 * w..(y0 + lanes) * w;
            self.apply_rows(&mut disp[span.clone()], &mask[span], w);
        }
    }

    /// One row, in place. `disp.len() == mask.len()`.
    pub fn apply_row(&mut self, disp: &mut [f32], mask: &[u8]) {
        let w = disp.len().min(mask.len());
        self.apply_rows(&mut disp[..w], &mask[..w], w);
    }

    /// Up to `LANES` consecutive rows of width `w` (`disp.len() == mask.len() == rows * w`).
    /// Fewer rows go through the padded block (the lanes past the image are visible zeros,
    /// computed and thrown away), so that every block runs the same code.
    fn apply_rows(&mut self, disp: &mut [f32], mask: &[u8], w: usize) {
        if self.rows.len() < w {
            // Only when called with a wider row than promised; the steady state never gets here.
            self.rows.resize(w, [0.0; LANES]);
            self.occluded.resize(w, [0; LANES]);
        }
        let (pad_d, pad_m) = &mut self.pad;
        if pad_d.len() < LANES * w {
            pad_d.resize(LANES * w, 0.0);
            pad_m.resize(LANES * w, 0);
        }
        let n = disp.len();
        if n == LANES * w {
            self.apply_block(disp, mask, w);
        } else {
            let (mut pd, mut pm) = std::mem::take(&mut self.pad);
            pd[..n].copy_from_slice(disp);
            pd[n..LANES * w].fill(0.0);
            pm[..n].copy_from_slice(mask);
            pm[n..LANES * w].fill(0);
            self.apply_block(&mut pd[..LANES * w], &pm[..LANES * w], w);
            disp.copy_from_slice(&pd[..n]);
            self.pad = (pd, pm);
        }
    }

    /// A full block of `LANES` rows, in place.
    fn apply_block(&mut self, disp: &mut [f32], mask: &[u8], w: usize) {
        let n = self.neighbours;
        let rows = &mut self.rows[..w];
        #[cfg(target_arch = "x86_64")]
        if self.avx2 {
            let b = fused::Block { disp, mask, w };
            // SAFETY: `avx2` is only set when the CPU has AVX2; the block holds LANES rows of
            // `w`, `rows` `w` columns, the ring a power of two > n, >= 8 columns (`new`).
            unsafe {
                let first_visible = fused::pass1(b, rows, n);
                fused::pass2(rows, &mut self.ring, disp, w, &first_visible, n);
            }
            return;
        }
        let mut first_visible = [0i32; LANES];
        for (r, fv) in first_visible.iter_mut().enumerate() {
            *fv = first_visible_of(&mask[r * w..(r + 1) * w]);
        }
        let occluded = &mut self.occluded[..w];
        for r in 0..LANES {
            for j in 0..w {
                rows[j][r] = disp[r * w + j];
                occluded[j][r] = u32::from(mask[r * w + j] != 0).wrapping_neg();
            }
        }
        fill_after_first_visible(rows, occluded, &first_visible, n);
        fill_leading_runs(rows, &first_visible, n);
        for r in 0..LANES {
            for j in 0..w {
                disp[r * w + j] = rows[j][r];
            }
        }
    }
}

/// Whether the AVX2 passes can run.
fn simd_available() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::arch::is_x86_feature_detected!("avx2")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

#[cfg(target_arch = "x86_64")]
mod fused;

/// Index of the first visible pixel of a mask row (its length when there is none), as a min over
/// every pixel rather than an early exit: the mask is data, its pattern must not steer the cost.
/// Eight mask bytes per step: in `(v - 0x01..01) & !v & 0x80..80` the lowest set bit marks the
/// first zero byte of the little-endian word `v` (bits above it may be false positives).
fn first_visible_of(mask_row: &[u8]) -> i32 {
    const ONES: u64 = 0x0101_0101_0101_0101;
    let w = mask_row.len() as i32;
    let words = mask_row.chunks_exact(8);
    let tail = words.remainder();
    let first = words.zip((0..w).step_by(8)).fold(w, |acc, (b, j)| {
        let v = u64::from_le_bytes(b.try_into().expect("8 bytes"));
        let zero = v.wrapping_sub(ONES) & !v & (ONES << 7);
        let at = j + (zero.trailing_zeros() / 8) as i32;
        acc.min(if zero != 0 { at } else { w })
    });
    let j0 = w - tail.len() as i32;
    tail.iter()
        .zip(j0..w)
        .fold(first, |acc, (&m, j)| acc.min(if m != 0 { w } else { j }))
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
            // Several full blocks and a padded one, a tile tail (1242 % 8 = 2), a long window.
            (1242, 75, 10),
            (37, 65, 40),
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
    fn first_visible_of_equals_the_first_zero() {
        let mut rng = Rng::new(41);
        for _ in 0..2000 {
            let w = rng.below(40);
            let m: Vec<u8> = (0..w)
                .map(|_| {
                    if rng.bool(0.9) {
                        1 + rng.below(255) as u8
                    } else {
                        0
                    }
                })
                .collect();
            let want = m.iter().position(|&v| v == 0).unwrap_or(w) as i32;
            assert_eq!(first_visible_of(&m), want, "{m:?}");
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
