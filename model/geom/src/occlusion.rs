//! Occlusion and left-exclusive regions from the left disparity map alone (paper Sec 3.1, Eq 7-8).
//!
//! A left pixel `p1 = (u1, v)` with disparity `d1` is *occluded* when another pixel `p2 = (u2, v)` of
//! the same row lands on the same right-image position, `u1 - d1 = u2 - d2`, and is nearer,
//! `Δu = Δd > 0` (Eq 7). It is *left-exclusive* when `d1 - u1 > 0`, i.e. it projects left of the
//! right image (Eq 8).
//!
//! # Discretisation: a forward z-buffer per row
//! Eq 7 asks for an exact equality between real numbers; with discrete pixels it becomes a
//! z-buffer over the right-view row. Each left pixel covers the interval `[u - 1/2, u + 1/2]`, which
//! (disparity taken constant over the pixel) lands on `[x - 1/2, x + 1/2]` with `x = u - d` in the
//! right view. The right-view row is divided into `S` sub-cells per pixel
//! ([`OcclusionParams::subcells`]); a pixel's footprint is the `S` sub-cells whose centres lie inside
//! its interval, and each sub-cell keeps the largest disparity (the nearest surface) splatted into it.
//! A pixel is occluded when the sub-cell holding its own centre `x` is covered by a disparity larger
//! than its own by more than [`OcclusionParams::margin`].
//!
//! Only pixels to the right (`u2 > u1`) can satisfy `Δu = Δd > 0`, so one right-to-left pass per row
//! suffices: query a pixel's cell, then splat its own footprint. O(W·S) per row, no allocation per
//! call ([`OcclusionDetector`] owns the one-row z-buffer).
//!
//! Why not the running minimum of `u - d` from the right: that marks a pixel whenever *any* pixel to
//! its right projects at or left of it, treating every depth edge as a wall. Left of a thin pole it
//! marks a band as wide as the disparity jump, where only a band as wide as the pole is hidden.
//! The z-buffer marks only what the pole's footprint covers.
//!
//! # Choices, measured against the exact ray-cast mask of [`crate::synth`]
//! F1 of the mask (derived from the exact GT disparity) against the ray-cast occlusion, 40
//! synthetic 320x96 scenes (seeds 2000..2040; the F1 test uses other scenes), from
//! `cargo test -p gousm-tests --test occlusion_vs_raycast -- --ignored --nocapture` (2026-12-13):
//!
//! | sub-cells \ margin | 0 | 0.25 | 0.5 | 1.0 | 2.0 |
//! |---|---|---|---|---|---|
//! | 1 | 0.891 | 0.954 | 0.962 | 0.964 | 0.961 |
//! | 2 | 0.959 | 0.959 | 0.963 | **0.966** | 0.962 |
//! | 4 | 0.962 | 0.962 | 0.963 | 0.967 | 0.963 |
//!
//! The running-minimum shortcut scores 0.911 on the same scenes.
//! - `subcells = 2`: half-pixel footprints place an occluder edge to ±0.25 px instead of ±0.5 px;
//!   four sub-cells gain 0.001 F1 for twice the splat work.
//! - `margin = 1.0` px: a slanted surface compresses in the right view, so neighbours on the same
//!   surface share sub-cells with slightly different disparities; the margin keeps them from
//!   occluding each other, while true occluders (depth jumps of more than a pixel) exceed it.
//! - Pixels with no value (`d <= 0` or non-finite) are never marked and never occlude.
//! - Left-exclusive is `u - d < 0` with pixel centres at integer `u`, as Eq 8 is written.
//!
//! Departure from the paper: none in the definition; the paper does not say how to discretise Eq 7.
//!
//! # Order-free pass
//! The ordered scan lets a pixel see only the footprints of the pixels to its right. Where
//! `margin >= 0` and `margin + 1/2 - 1/(2s) > 0` the order does not matter, so a row can splat
//! every footprint first and query every pixel's own cell after (module `free`):
//! - a pixel never hides itself: its own splat is `d`, and hiding takes more than `d + margin >= d`;
//! - a pixel `u2 <= u - 1` to the left whose footprint covers `u`'s own cell projects at
//!   `x2 > x - 1/2 - 1/(2s)` (a footprint ends half a pixel and half a sub-cell past its centre's
//!   cell), so `d2 = u2 - x2 < d - 1/2 + 1/(2s) <= d + margin`: it never hides `u`.
//!
//! With f32 rounding the inequality needs room: [`OcclusionParams::order_free`] asks for a gap
//! larger than `2^-18 (w + |margin| + 2)`, eight times a bound of the rounding error of the steps
//! above for values up to the row width `w`, and for `w * s < 2^22` (exact cell indices). The
//! defaults have a gap of 1.25 px; `s = 1, margin = 0` (no gap) or a negative margin take the
//! ordered scan ([`OcclusionPath::Ordered`]), which stays the reference: every path gives its
//! mask bit for bit (tested against it and against a brute force, on every path the CPU has).
//!
//! Per row the pass computes each pixel's footprint start, own cell and threshold in SIMD
//! vectors along the row (AVX-512F or AVX2, or portable code), splats with one scalar
//! read-modify-write per pixel into the start cell of a one-row buffer (10 KB at 1242 px,
//! L1-resident; two rows interleaved so that their store-to-load chains overlap), takes the
//! running max over `s` cells (the z-buffer the ordered scan ends with) and queries with scalar
//! loads: on Zen 4 they beat both gathers and the old rows-in-lanes z-buffers (8 to 32 rows
//! interleaved, 40-80 KB, gathers and scatters), which this pass replaced. No step branches on
//! the data; a row's cost moves only with store-to-load forwarding in the splat when
//! consecutive pixels start at the same cell (surfaces slanted by more than about 1/(2s) px of
//! disparity per pixel).
//!
//! # Speed
//! Thread CPU time, median of 200, 1242x375 (`cargo bench -p gousm-benches --bench geometry --
//! zzz_none`, its `cpu_table`), AMD EPYC (Zen 4, AVX-512), 2 cores under KVM, 2026-12-20, a
//! training job running on the other core (load average about 2.7, so the figures are above
//! the idle ones); "before" is the bench binary of the code before the order-free pass, run
//! alternately with this one:
//!
//! | 1242x375, thread CPU time (ms), range of three runs' medians | before | after |
//! |---|---|---|
//! | occlusion mask, `Avx512` (before: 32 rows in lanes, gathers + scatters) | 2.25-3.76 | 0.93-0.97 |
//! | occlusion mask, `Avx2` (before: 8 rows in lanes, gathers + per-lane stores) | 2.42-2.66 | 0.82-1.04 |
//! | occlusion mask, `Scalar` (before: ordered scan; after: order-free, portable) | 4.74-4.90 | 3.91-5.67 |
//! | occlusion mask, `Ordered` (the ordered scan, 4 rows interleaved) | - | 4.86-5.00 |
//! | GOAPP (see [`crate::goapp`]) | 1.06-1.10 | 0.66-0.79 |
//! | mask (`Avx512`) + GOAPP, the runtime's post stage | 3.96-4.76 | 1.45-1.71 |
//!
//! A second set of alternated runs ten minutes later, on a busier machine: mask + GOAPP
//! 3.61-4.65 ms before, 2.00-2.05 ms after. On the idle machine the code before measured 3.3-3.6 ms (AVX-512), 2.7-3.2 ms (AVX2), 5.4
//! ms (scalar), GOAPP 1.18-1.25 ms, the two together 3.6 ms. The 1 ms goal for the two together
//! is not reached. The order-free AVX2 and AVX-512 kernels are equally fast here: the splat and the
//! query are scalar loops, the vectors only compute indices.

use crate::plane::{DisparityMap, Mask};

mod free;

/// Mask value for occluded or left-exclusive pixels (files store 255).
pub const OCCLUDED: u8 = 1;

#[derive(Clone, Copy, Debug, PartialEq)]
pub struct OcclusionParams {
    /// Sub-cells per pixel in the right-view z-buffer (footprint resolution), >= 1.
    pub subcells: usize,
    /// Disparity (px) by which the covering surface must be nearer to count as an occluder.
    pub margin: f32,
}

impl Default for OcclusionParams {
    fn default() -> Self {
        Self {
            subcells: 2,
            margin: 1.0,
        }
    }
}

/// Rows scanned together by [`OcclusionDetector::detect`]: their z-buffers are independent, so
/// interleaving them overlaps each row's chain of z-buffer stores and the loads that follow them.
const ROWS: usize = 4;

/// Which implementation of the pass [`OcclusionDetector::detect`] uses (chosen once, at run
/// time, from what the CPU has and the parameters; every one gives the same mask bit for bit).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum OcclusionPath {
    /// Order-free pass, footprints and queries in AVX-512F vectors along the row.
    Avx512,
    /// Order-free pass, footprints and queries in AVX2 vectors along the row.
    Avx2,
    /// Order-free pass, portable.
    Scalar,
    /// The ordered right-to-left scan, `ROWS` rows interleaved in scalar code: the reference,
    /// and the path for parameters where the order-free pass is not exact.
    Ordered,
}

impl OcclusionPath {
    /// The fastest path this CPU runs (for parameters that allow the order-free pass).
    pub fn detect() -> Self {
        #[cfg(target_arch = "x86_64")]
        {
            if std::arch::is_x86_feature_detected!("avx512f") {
                return OcclusionPath::Avx512;
            }
            if std::arch::is_x86_feature_detected!("avx2") {
                return OcclusionPath::Avx2;
            }
        }
        OcclusionPath::Scalar
    }

    /// Every path, fastest first.
    pub const ALL: [OcclusionPath; 4] = [
        OcclusionPath::Avx512,
        OcclusionPath::Avx2,
        OcclusionPath::Scalar,
        OcclusionPath::Ordered,
    ];

    /// Whether this CPU can run the path.
    pub fn is_available(self) -> bool {
        match self {
            OcclusionPath::Scalar | OcclusionPath::Ordered => true,
            #[cfg(target_arch = "x86_64")]
            OcclusionPath::Avx512 => std::arch::is_x86_feature_detected!("avx512f"),
            #[cfg(target_arch = "x86_64")]
            OcclusionPath::Avx2 => std::arch::is_x86_feature_detected!("avx2"),
            #[cfg(not(target_arch = "x86_64"))]
            _ => false,
        }
    }

    /// Whether the path is one of the order-free pass (see the module doc).
    pub fn is_order_free(self) -> bool {
        matches!(
            self,
            OcclusionPath::Avx512 | OcclusionPath::Avx2 | OcclusionPath::Scalar
        )
    }
}

impl OcclusionParams {
    /// Whether the order-free pass gives the ordered scan's mask for rows of width `w`: a pixel
    /// never hides itself (`margin >= 0`) and no pixel hides one to its right, which needs
    /// `margin + 1/2 - 1/(2s) > 0` with room for the f32 rounding of values up to `w` (see the
    /// module doc); and the cell indices must be exact in f32 (`w * s < 2^22`, as in `simd`).
    pub fn order_free(&self, w: usize) -> bool {
        let (s, m) = (self.subcells.max(1) as f64, self.margin as f64);
        // Eight times a bound of the rounding error of the steps in the argument.
        let rounding = (w as f64 + m.abs() + 2.0) * (-18f64).exp2();
        m.is_finite() && m >= 0.0 && m + 0.5 - 0.5 / s > rounding && w * self.subcells < 1 << 22
    }
}

/// Per-row z-buffers owned by the caller: build once per image width, reuse for every frame.
#[derive(Clone, Debug)]
pub struct OcclusionDetector {
    params: OcclusionParams,
    /// The width promised to [`Self::new`] (the path was chosen for it).
    width: usize,
    /// `ROWS` z-buffers of `width * subcells` cells, one after the other (ordered scan).
    zbuf: Vec<f32>,
    /// Scratch of the order-free pass.
    free: free::Scratch,
    path: OcclusionPath,
}

impl OcclusionDetector {
    pub fn new(width: usize, params: OcclusionParams) -> Self {
        let params = OcclusionParams {
            subcells: params.subcells.max(1),
            ..params
        };
        let det = Self {
            params,
            width,
            zbuf: Vec::new(),
            free: free::Scratch::default(),
            path: OcclusionPath::Ordered,
        };
        det.with_path(OcclusionPath::detect())
    }

    /// The same detector on another path (for comparing paths in tests and benches). A path
    /// this CPU cannot run falls back to the portable one; an order-free path falls back to
    /// [`OcclusionPath::Ordered`] where the parameters do not allow it.
    pub fn with_path(mut self, path: OcclusionPath) -> Self {
        let free = self.params.order_free(self.width);
        let path = match path {
            p if !p.is_available() && free => OcclusionPath::Scalar,
            p if !p.is_available() => OcclusionPath::Ordered,
            p if p.is_order_free() && !free => OcclusionPath::Ordered,
            p => p,
        };
        self.path = path;
        let (w, s) = (self.width, self.params.subcells);
        if path.is_order_free() {
            self.free.fit(&free::Layout::new(w, s));
        }
        self.zbuf.resize(ROWS * w * s, 0.0);
        self
    }

    pub fn path(&self) -> OcclusionPath {
        self.path
    }

    pub fn params(&self) -> OcclusionParams {
        self.params
    }

    /// Makes room for rows of width `w` (only when called with a wider row than promised; the
    /// steady state never resizes) and clears the z-buffers of `rows` rows.
    fn zbufs(&mut self, w: usize, rows: usize) -> &mut [f32] {
        let cells = w * self.params.subcells;
        if self.zbuf.len() < ROWS * cells {
            self.zbuf.resize(ROWS * cells, 0.0);
        }
        let z = &mut self.zbuf[..rows * cells];
        z.fill(0.0);
        z
    }

    /// Mask of one row: `out[u] = 1` when pixel `u` is occluded or left-exclusive.
    /// `disp` and `out` must have the width given to [`OcclusionDetector::new`] (or less).
    pub fn detect_row(&mut self, disp: &[f32], out: &mut [u8]) {
        let w = disp.len().min(out.len());
        let (s, margin) = (self.params.subcells, self.params.margin);
        let zbuf = self.zbufs(w, 1);
        let (disp, out) = (&disp[..w], &mut out[..w]);
        // The footprint width is a constant for the common choices, so the splat loop unrolls.
        match s {
            1 => scan_rows::<1>(zbuf, [disp], [out], margin, 1),
            2 => scan_rows::<1>(zbuf, [disp], [out], margin, 2),
            4 => scan_rows::<1>(zbuf, [disp], [out], margin, 4),
            _ => scan_rows::<1>(zbuf, [disp], [out], margin, s),
        }
    }

    /// Mask of a whole image into the caller's buffer (resized only if its size is wrong).
    /// Rows go in groups of `ROWS` (the same result as [`Self::detect_row`] on each).
    pub fn detect(&mut self, disp: &DisparityMap, mask: &mut Mask) {
        if !mask.same_size(disp) {
            *mask = Mask::new(disp.width, disp.height);
        }
        self.detect_rows(&disp.data, &mut mask.data, disp.width);
    }

    /// [`Self::detect`] on consecutive rows of width `w` (`disp` and `mask` hold the same
    /// whole number of rows; extra values are left alone): a band of an image, so that bands
    /// can run on several threads with the same result.
    pub fn detect_rows(&mut self, disp: &[f32], mask: &mut [u8], w: usize) {
        if w == 0 {
            return;
        }
        let height = disp.len().min(mask.len()) / w;
        let (disp, mask) = (&disp[..height * w], &mut mask[..height * w]);
        let (s, margin) = (self.params.subcells, self.params.margin);
        if self.path.is_order_free() && self.params.order_free(w) {
            self.detect_order_free(disp, mask, w);
            return;
        }
        // The ordered scan, `ROWS` rows at a time; the rows left one by one.
        let groups = height / ROWS;
        let block = ROWS * w;
        for (d, m) in disp.chunks_exact(block).zip(mask.chunks_exact_mut(block)) {
            let zbuf = self.zbufs(w, ROWS);
            let rows: [&[f32]; ROWS] = std::array::from_fn(|r| &d[r * w..(r + 1) * w]);
            let mut outs = m.chunks_exact_mut(w);
            let outs: [&mut [u8]; ROWS] = std::array::from_fn(|_| outs.next().unwrap_or_default());
            match s {
                2 => scan_rows::<ROWS>(zbuf, rows, outs, margin, 2),
                _ => scan_rows::<ROWS>(zbuf, rows, outs, margin, s),
            }
        }
        for y in groups * ROWS..height {
            let row = &disp[y * w..(y + 1) * w];
            self.detect_row(row, &mut mask[y * w..(y + 1) * w]);
        }
    }
}

impl OcclusionDetector {
    /// [`Self::detect`] on an order-free path: rows in pairs (see `free`).
    fn detect_order_free(&mut self, disp: &[f32], mask: &mut [u8], w: usize) {
        let l = free::Layout::new(w, self.params.subcells);
        // Allocates only for an image wider than promised; the steady state never resizes.
        self.free.fit(&l);
        let (sc, margin) = (&mut self.free, self.params.margin);
        for (d, m) in disp.chunks(2 * w).zip(mask.chunks_mut(2 * w)) {
            match self.path {
                #[cfg(target_arch = "x86_64")]
                // SAFETY: the path is only set when the CPU has AVX-512F (`with_path`).
                OcclusionPath::Avx512 => unsafe { free::x86::rows_avx512(d, m, sc, margin, &l) },
                #[cfg(target_arch = "x86_64")]
                // SAFETY: as above, with AVX2.
                OcclusionPath::Avx2 => unsafe { free::x86::rows_avx2(d, m, sc, margin, &l) },
                _ => free::rows::<free::Portable>(d, m, sc, margin, &l),
            }
        }
    }
}

/// Position of a pixel in the right-view z-buffer, in sub-cell units: sub-cell `c` covers
/// `[c/s - 1/2, (c+1)/s - 1/2)` of the right-view row. Returns (own cell, first footprint cell).
/// Both are non-negative for `x >= 0`, so truncation is `floor` (no `round` call) and, for a
/// row of width `w`, `first + s <= w * s`: the footprint never leaves the buffer.
#[inline(always)]
fn cells(x: f32, s: f32) -> (usize, usize) {
    let xs = (x + 0.5) * s;
    // Footprint [x - 1/2, x + 1/2]: the s sub-cells whose centres lie inside it, i.e. starting
    // at round(xs - s/2) (round half up = floor(v + 1/2) for v >= 0).
    (xs as usize, (xs - 0.5 * s + 0.5) as usize)
}

/// One right-to-left pass over `R` rows at once, each with its own z-buffer (`zbuf` holds `R`
/// of `w * s` cells): for every pixel, query its own cell, then splat its footprint (see module
/// doc). Inlined into call sites with a literal `s`, so the footprint loop unrolls.
#[inline(always)]
fn scan_rows<const R: usize>(
    zbuf: &mut [f32],
    disp: [&[f32]; R],
    out: [&mut [u8]; R],
    margin: f32,
    s: usize,
) {
    let w = disp.iter().map(|d| d.len()).min().unwrap_or(0);
    let cells_per_row = w * s;
    if cells_per_row == 0 {
        return;
    }
    let mut zb = zbuf.chunks_exact_mut(cells_per_row);
    let zbufs: [&mut [f32]; R] = std::array::from_fn(|_| zb.next().unwrap_or_default());
    for u in (0..w).rev() {
        for r in 0..R {
            out[r][u] = scan_pixel(zbufs[r], disp[r][u], u, margin, s);
        }
    }
}

/// One pixel of the pass, without branches on the data: the mask is data, its pattern must not
/// steer the cost (the runtime's fixed-latency stage).
/// - no value (`d <= 0` or non-finite): never marked, splats nothing (a max with 0);
/// - left-exclusive (Eq 8, `u - d < 0`): marked, splats nothing (it lies outside the right
///   image and can only hide other pixels that are outside too);
/// - otherwise marked when its own cell holds a disparity larger by more than `margin`, then
///   its footprint keeps the max of what is there and its own disparity.
#[inline(always)]
fn scan_pixel(zbuf: &mut [f32], d: f32, u: usize, margin: f32, s: usize) -> u8 {
    let valid = d.is_finite() & (d > 0.0);
    let x = u as f32 - d;
    let exclusive = x < 0.0;
    // max(0): invalid and exclusive pixels still compute (harmless) in-range cells.
    let (own, first) = cells(x.max(0.0), s as f32);
    let hidden = zbuf[own.min(zbuf.len() - 1)] > d + margin;
    let splat = if valid & !exclusive { d } else { 0.0 };
    let first = first.min(zbuf.len() - s);
    for z in &mut zbuf[first..first + s] {
        *z = z.max(splat);
    }
    u8::from(valid & (exclusive | hidden))
}

/// Convenience for offline use (allocates a detector); the runtime keeps an [`OcclusionDetector`].
pub fn occlusion_mask(disp: &DisparityMap, params: &OcclusionParams, mask: &mut Mask) {
    OcclusionDetector::new(disp.width, *params).detect(disp, mask);
}

/// Share of pixels marked in a mask.
pub fn occluded_fraction(mask: &Mask) -> f64 {
    if mask.data.is_empty() {
        return 0.0;
    }
    mask.data.iter().filter(|&&m| m != 0).count() as f64 / mask.data.len() as f64
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::Rng;

    /// Brute force of the same discretisation: for every pixel, every pixel to its right whose
    /// footprint covers its centre's sub-cell with a larger disparity (by the margin).
    fn brute_force_row(disp: &[f32], p: OcclusionParams) -> Vec<u8> {
        let w = disp.len();
        let s = p.subcells as f32;
        let cells = w * p.subcells;
        let valid = |d: f32| d.is_finite() && d > 0.0;
        (0..w)
            .map(|u| {
                let d = disp[u];
                if !valid(d) {
                    return 0;
                }
                let x = u as f32 - d;
                if x < 0.0 {
                    return 1;
                }
                let own = (((x + 0.5) * s) as usize).min(cells - 1);
                let hidden = (u + 1..w).any(|u2| {
                    let d2 = disp[u2];
                    if !valid(d2) || (u2 as f32 - d2) < 0.0 {
                        return false;
                    }
                    let xs2 = (u2 as f32 - d2 + 0.5) * s;
                    let first = (xs2 - s * 0.5).round().max(0.0) as usize;
                    (first..(first + p.subcells).min(cells)).contains(&own) && d2 > d + p.margin
                });
                u8::from(hidden)
            })
            .collect()
    }

    #[test]
    fn matches_brute_force_on_random_rows() {
        let mut rng = Rng::new(3);
        for trial in 0..300 {
            let w = 1 + rng.below(80);
            let params = OcclusionParams {
                subcells: 1 + trial % 4,
                margin: [0.0, 0.5, 1.0][trial % 3],
            };
            // Piecewise-constant rows with jumps (many occlusions), some holes.
            let mut row = vec![0f32; w];
            let mut level = rng.range(0.0, 30.0);
            for v in row.iter_mut() {
                if rng.bool(0.15) {
                    level = rng.range(0.0, 30.0);
                }
                *v = if rng.bool(0.05) {
                    0.0
                } else {
                    level + rng.range(-0.3, 0.3)
                };
            }
            let mut det = OcclusionDetector::new(w, params);
            let mut out = vec![9u8; w];
            det.detect_row(&row, &mut out);
            assert_eq!(out, brute_force_row(&row, params), "trial {trial} {row:?}");
        }
    }

    #[test]
    fn whole_image_in_row_groups_equals_row_by_row() {
        // `detect` scans ROWS rows at once; every row must equal `detect_row` on it alone, for
        // heights that are and are not multiples of ROWS and every sub-cell path.
        let mut rng = Rng::new(17);
        for (w, h, subcells) in [(57usize, 9usize, 2usize), (33, 8, 1), (40, 7, 3), (1, 5, 2)] {
            let params = OcclusionParams {
                subcells,
                margin: 1.0,
            };
            let mut d = DisparityMap::new(w, h);
            let mut level = 5.0;
            for v in d.data.iter_mut() {
                if rng.bool(0.1) {
                    level = rng.range(0.0, 25.0);
                }
                *v = match rng.below(40) {
                    0 => 0.0,
                    1 => f32::NAN,
                    2 => f32::INFINITY,
                    _ => level + rng.range(-0.3, 0.3),
                };
            }
            let mut det = OcclusionDetector::new(w, params);
            let mut m = Mask::new(w, h);
            det.detect(&d, &mut m);
            for y in 0..h {
                let mut row = vec![9u8; w];
                det.detect_row(d.row(y), &mut row);
                assert_eq!(m.row(y), &row[..], "{w}x{h} s{subcells} row {y}");
                let p = brute_force_row(d.row(y), params);
                assert_eq!(row, p, "{w}x{h} s{subcells} row {y} vs brute force");
            }
        }
    }

    /// A random disparity image with depth jumps, holes and every kind of non-value.
    fn random_image(rng: &mut Rng, w: usize, h: usize) -> DisparityMap {
        let mut d = DisparityMap::new(w, h);
        let mut level = 5.0;
        for v in d.data.iter_mut() {
            if rng.bool(0.12) {
                level = rng.range(0.0, 1.2 * w as f32);
            }
            *v = match rng.below(60) {
                0 => 0.0,
                1 => f32::NAN,
                2 => f32::INFINITY,
                3 => f32::NEG_INFINITY,
                4 => -level,
                5 => 3.0e9,  // beyond i32 cell indices
                6 => -3.0e9, // u - d beyond them
                7 => level.floor() + 0.5,
                _ => level + rng.range(-0.6, 0.6),
            };
        }
        d
    }

    #[test]
    fn every_path_equals_the_ordered_scan_and_brute_force_bit_for_bit() {
        let available: Vec<_> = OcclusionPath::ALL
            .into_iter()
            .filter(|p| p.is_available())
            .collect();
        let skipped: Vec<_> = OcclusionPath::ALL
            .into_iter()
            .filter(|p| !p.is_available())
            .collect();
        // Written to stderr directly (not eprintln!, which the test harness captures), so that
        // a skipped path shows in every test run.
        use std::io::Write;
        let _ = writeln!(
            std::io::stderr(),
            "occlusion paths tested: {available:?}; skipped (not on this CPU): {skipped:?}"
        );
        let mut rng = Rng::new(23);
        // Heights around the rows each path scans together (2, 4, 8, 32) and their sums, odd
        // widths (SIMD tails).
        let sizes = [
            (1, 17),
            (2, 16),
            (7, 8),
            (31, 9),
            (64, 15),
            (97, 31),
            (130, 32),
            (45, 33),
            (20, 64),
            (3, 71),
        ];
        for (trial, &(w, h)) in sizes.iter().cycle().take(80).enumerate() {
            // Margins at and just above the order-free bound of every sub-cell count.
            let params = OcclusionParams {
                subcells: 1 + trial % 4,
                margin: [0.0, 0.5, 1.0, 2.0, 0.01][trial % 5],
            };
            let d = random_image(&mut rng, w, h);
            let mut masks = Vec::new();
            for &path in &available {
                let mut det = OcclusionDetector::new(w, params).with_path(path);
                let expected = if path.is_order_free() && !params.order_free(w) {
                    OcclusionPath::Ordered
                } else {
                    path
                };
                assert_eq!(det.path(), expected);
                let mut m = Mask::new(w, h);
                m.data.fill(7);
                // Twice: the z-buffers are cleared between calls.
                det.detect(&d, &mut m);
                det.detect(&d, &mut m);
                masks.push((path, m));
            }
            let ordered = &masks.last().expect("ordered path").1;
            for (path, m) in &masks {
                assert_eq!(
                    m.data, ordered.data,
                    "{path:?} vs ordered, {w}x{h} {params:?}"
                );
            }
            for y in 0..h {
                assert_eq!(
                    ordered.row(y),
                    &brute_force_row(d.row(y), params)[..],
                    "{w}x{h} {params:?} row {y} vs brute force"
                );
            }
        }
    }

    #[test]
    fn order_free_paths_on_wide_images_with_slants_equal_brute_force() {
        // Rows the width of the runtime's, with slanted surfaces (many pixels sharing footprint
        // cells, the case the order-free argument is about) and depth jumps.
        let mut rng = Rng::new(29);
        let (w, h) = (1242, 7);
        let mut d = DisparityMap::new(w, h);
        for y in 0..h {
            let (mut level, mut slope) = (20.0f32, 0.0f32);
            for u in 0..w {
                if rng.bool(0.02) {
                    level = rng.range(1.0, 200.0);
                    slope = [0.0, 0.3, 0.7, 1.0, -0.6][rng.below(5)];
                }
                level = (level + slope).max(0.5);
                d.set(u, y, level);
            }
        }
        for params in [
            OcclusionParams::default(),
            OcclusionParams {
                subcells: 4,
                margin: 0.0,
            },
            OcclusionParams {
                subcells: 1,
                margin: 0.05,
            },
        ] {
            assert!(params.order_free(w));
            let mut want = Mask::new(w, h);
            OcclusionDetector::new(w, params)
                .with_path(OcclusionPath::Ordered)
                .detect(&d, &mut want);
            for y in 0..h {
                assert_eq!(want.row(y), &brute_force_row(d.row(y), params)[..]);
            }
            for path in OcclusionPath::ALL.into_iter().filter(|p| p.is_available()) {
                let mut m = Mask::new(w, h);
                OcclusionDetector::new(w, params)
                    .with_path(path)
                    .detect(&d, &mut m);
                assert_eq!(m.data, want.data, "{path:?} {params:?}");
            }
        }
    }

    #[test]
    fn order_free_bound() {
        let p = |subcells, margin| OcclusionParams { subcells, margin };
        assert!(p(2, 1.0).order_free(1242));
        assert!(p(2, 0.0).order_free(1242));
        assert!(p(1, 0.01).order_free(1242));
        // The argument needs margin + 1/2 - 1/(2s) > 0 and margin >= 0.
        assert!(!p(1, 0.0).order_free(1242));
        assert!(!p(2, -0.1).order_free(1242));
        assert!(!p(2, f32::NAN).order_free(1242));
        // Too wide for exact cell indices.
        assert!(!p(2, 1.0).order_free(1 << 21));
    }

    #[test]
    fn a_path_the_cpu_lacks_falls_back_to_the_portable_one() {
        let det = OcclusionDetector::new(8, OcclusionParams::default());
        assert!(det.path().is_available());
        for p in OcclusionPath::ALL {
            let got = det.clone().with_path(p).path();
            assert_eq!(
                got,
                if p.is_available() {
                    p
                } else {
                    OcclusionPath::Scalar
                }
            );
        }
    }

    /// The mask of one row with the default parameters.
    fn default_mask(row: &[f32]) -> Vec<u8> {
        let mut out = vec![0; row.len()];
        OcclusionDetector::new(row.len(), OcclusionParams::default()).detect_row(row, &mut out);
        out
    }

    /// The columns from `first` on that [`default_mask`] marks in a row of `w` pixels at
    /// disparity `background`, with `near` over `cols`.
    fn marked_behind(
        w: usize,
        background: f32,
        (cols, near): (std::ops::Range<usize>, f32),
        first: usize,
    ) -> Vec<usize> {
        let mut row = vec![background; w];
        row[cols].fill(near);
        let out = default_mask(&row);
        (first..w).filter(|&u| out[u] == 1).collect()
    }

    #[test]
    fn thin_pole_hides_a_band_as_wide_as_the_pole_not_the_jump() {
        // Background at d = 10, a pole 3 px wide at d = 30 at columns 60..63.
        let marked = marked_behind(100, 10.0, (60..63, 30.0), 0);
        // Left-exclusive: u - 10 < 0 -> u < 10.
        let exclusive: Vec<usize> = (0..10).collect();
        // Hidden band: background u with u - 10 in the pole's right-view span [60-30-0.5, 62-30+0.5].
        let band: Vec<usize> = (40..43).collect();
        assert_eq!(marked, [exclusive, band].concat());
    }

    #[test]
    fn wide_occluder_hides_a_band_as_wide_as_the_jump() {
        let marked = marked_behind(120, 5.0, (50..100, 13.0), 5);
        assert_eq!(marked, (42..50).collect::<Vec<_>>());
    }

    #[test]
    fn slanted_plane_does_not_occlude_itself() {
        // d rising 0.4 px per pixel: compressed in the right view but fully visible.
        let row: Vec<f32> = (0..200).map(|u| 20.0 + 0.4 * u as f32).collect();
        let out = default_mask(&row);
        assert!(
            out.iter()
                .enumerate()
                .all(|(u, &m)| m == u8::from((u as f32) < row[u]))
        );
    }

    #[test]
    fn whole_image_matches_rows_and_resizes_mask() {
        let mut d = DisparityMap::filled(30, 4, 3.0);
        d.set(20, 2, 12.0);
        d.set(21, 2, 12.0);
        let mut m = Mask::new(1, 1);
        occlusion_mask(&d, &OcclusionParams::default(), &mut m);
        assert!(m.same_size(&d));
        assert_eq!(m.get(11, 2), 1);
        assert_eq!(m.get(11, 1), 0);
        assert!((occluded_fraction(&m) - (3.0 * 4.0 + 2.0) / 120.0).abs() < 1e-9);
    }
}
