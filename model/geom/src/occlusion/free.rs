//! The order-free pass: per row, splat every pixel's footprint, then query every pixel's cell
//! (see "Order-free pass" in the parent module doc for why the order does not matter and when).
//!
//! Per row of width `w`, `cells = w * s`:
//! 1. *pixels* (SIMD along the row, [`Kernel`]): per pixel its footprint start `first` as in
//!    `cells`, stored as a z-buffer index (a pixel that splats nothing, no value or
//!    left-exclusive, gets the index of a dummy cell instead, which nothing reads), its own cell,
//!    and its threshold ([`Px`]);
//! 2. *splat* (scalar, two rows interleaved so that one row's store-to-load chains overlap the
//!    other's): `y[first] = max(y[first], d)`: one read-modify-write per pixel, not `s`;
//! 3. *window max* (in place, along the cells): `z[c] = max(y[c - s + 1 ..= c])`, the max over
//!    the footprints that cover cell `c`, i.e. the z-buffer the ordered scan ends with;
//! 4. *query* (scalar loads from the L1-resident row buffer): `z[own] > thr`, which is
//!    `scan_pixel`'s bit.
//!
//! Step 1 is the float operations of `scan_pixel`, in the same order (no FMA), so the cell
//! indices are the same integers; the ISA kernels and the portable per-pixel function [`px`]
//! are the one definition, tested against each other and the ordered scan bit for bit. On Zen
//! 4 scalar loads beat vector gathers for step 4 (measured). No step branches on the data; a
//! row's cost varies only through the splat's store-to-load forwarding when consecutive pixels
//! start at the same cell (strongly slanted surfaces).

use super::cells;

/// Cells the window max computes per chunk (the z-buffer is padded to a multiple).
pub(super) const CHUNK: usize = 16;
const _: () = assert!(CHUNK == 16);

/// Geometry of one row's z-buffer: `y[f]` lives at `z[f + s - 1]`, so the window of cell `c`
/// is `z[c .. c + s]`; the window max runs over whole chunks and the dummy lies past every
/// window it reads.
#[derive(Clone, Copy, Debug)]
pub(super) struct Layout {
    pub w: usize,
    pub s: usize,
    pub cells: usize,
    /// Cells the window max writes (`cells` rounded up to whole chunks).
    window: usize,
    /// Index the pixels that splat nothing write to.
    pub dummy: u32,
    /// Length of one row's z-buffer.
    pub len: usize,
}

impl Layout {
    pub fn new(w: usize, s: usize) -> Self {
        let cells = w * s;
        let window = cells.div_ceil(CHUNK) * CHUNK;
        // The window max reads up to `window - 1 + s - 1`; the dummy comes after that.
        let dummy = window + s - 1;
        Self {
            w,
            s,
            cells,
            window,
            dummy: dummy as u32,
            len: dummy + 1,
        }
    }
}

/// What the passes need of one pixel: where it splats, which cell it queries, and the value
/// that cell must exceed for the pixel to be marked.
#[derive(Clone, Copy, Debug, PartialEq)]
pub(super) struct Px {
    /// z-buffer index of its footprint start (the dummy when it splats nothing).
    pub at: u32,
    /// Its own cell.
    pub own: u32,
    /// `d + margin` for a pixel with a value in the right image; `-inf` (always marked) when
    /// left-exclusive, `+inf` (never) when it has no value. The z-buffer holds 0 or valid
    /// disparities, never NaN, so `z[own] > thr` is `scan_pixel`'s bit.
    pub thr: f32,
}

/// [`Px`] of pixel `u` (the portable definition; the SIMD kernels compute the same).
#[inline(always)]
pub(super) fn px(d: f32, u: usize, margin: f32, l: &Layout) -> Px {
    let valid = d.is_finite() & (d > 0.0);
    let x = u as f32 - d;
    let exclusive = x < 0.0;
    let (own, first) = cells(x.max(0.0), l.s as f32);
    let splats = valid & !exclusive;
    Px {
        at: if splats {
            (first.min(l.cells - l.s) + l.s - 1) as u32
        } else {
            l.dummy
        },
        own: own.min(l.cells - 1) as u32,
        thr: match (valid, exclusive) {
            (false, _) => f32::INFINITY,
            (true, true) => f32::NEG_INFINITY,
            (true, false) => d + margin,
        },
    }
}

/// One row's per-pixel arrays (struct of arrays, so the SIMD kernels store whole vectors).
pub(super) struct PxRow<'a> {
    pub at: &'a mut [u32],
    pub own: &'a mut [u32],
    pub thr: &'a mut [f32],
}

impl PxRow<'_> {
    /// How many pixels of `d` every array has room for (what a SIMD kernel may store).
    #[cfg(target_arch = "x86_64")]
    #[inline(always)]
    fn fits(&self, d: &[f32]) -> usize {
        d.len()
            .min(self.at.len())
            .min(self.own.len())
            .min(self.thr.len())
    }
}

/// Step 1 for one ISA.
///
/// # Safety
/// An implementation writes `at <= l.dummy` and `own < l.cells` for every pixel (as
/// [`px`] does): the splat and the query index the z-buffers with them unchecked.
pub(super) unsafe trait Kernel {
    /// `px(d[u], u, margin, l)` for the whole row into `out`.
    fn pixels(d: &[f32], out: PxRow, margin: f32, l: &Layout);
    /// Lane-wise max of two chunks without NaN.
    fn max(a: &[f32; CHUNK], b: &[f32; CHUNK]) -> [f32; CHUNK];
    /// Step 4, [`query`] compiled for this ISA. Safety: as [`query`].
    unsafe fn query(own: &[u32], thr: &[f32], z: &[f32], out: &mut [u8]) {
        // SAFETY: the caller's guarantee.
        unsafe { query(own, thr, z, out) }
    }
}

/// The portable kernel: the per-pixel definition in a plain loop.
pub(super) struct Portable;

// SAFETY: `px` clamps `at` and `own`.
unsafe impl Kernel for Portable {
    #[inline(always)]
    fn pixels(d: &[f32], out: PxRow, margin: f32, l: &Layout) {
        for (u, &v) in d.iter().enumerate() {
            let p = px(v, u, margin, l);
            (out.at[u], out.own[u], out.thr[u]) = (p.at, p.own, p.thr);
        }
    }

    #[inline(always)]
    fn max(a: &[f32; CHUNK], b: &[f32; CHUNK]) -> [f32; CHUNK] {
        std::array::from_fn(|i| a[i].max(b[i]))
    }
}

/// Step 2 for two rows at once: the two chains of z-buffer round trips are independent.
///
/// Safety: every index in the `u32` slices is below the length of its z-buffer.
#[inline(always)]
unsafe fn splat2(rows: [(&[u32], &[f32], &mut [f32]); 2]) {
    let [(i0, d0, z0), (i1, d1, z1)] = rows;
    for (((&a, &da), &b), &db) in i0.iter().zip(d0).zip(i1).zip(d1) {
        // SAFETY: the indices are in bounds (the caller's guarantee). `if >` is one max
        // instruction; a NaN (only ever sent to the dummy) keeps the cell.
        unsafe {
            let c = z0.get_unchecked_mut(a as usize);
            *c = if da > *c { da } else { *c };
            let c = z1.get_unchecked_mut(b as usize);
            *c = if db > *c { db } else { *c };
        }
    }
}

/// Step 2 for one row. Safety: as [`splat2`].
#[inline(always)]
unsafe fn splat1(idx: &[u32], d: &[f32], z: &mut [f32]) {
    for (&a, &v) in idx.iter().zip(d) {
        // SAFETY: the caller's guarantee.
        let c = unsafe { z.get_unchecked_mut(a as usize) };
        *c = if v > *c { v } else { *c };
    }
}

/// Step 3, in place: chunk by chunk, each chunk reads only cells at or after its own start,
/// which no earlier chunk has written. `S` = `l.s` (a constant for the common choices, so the
/// window unrolls), 0 = read `l.s`. The cells read are never NaN (0 or valid disparities), so
/// any max instruction gives `f32::max`; `K::max` is an explicit one because LLVM turns
/// `if b > a { b } else { a }` stored back in place into a masked store, slow on AMD CPUs.
#[inline(always)]
fn window_max<K: Kernel, const S: usize>(z: &mut [f32], l: &Layout) {
    let s = if S == 0 { l.s } else { S };
    for c0 in (0..l.window).step_by(CHUNK) {
        let mut m: [f32; CHUNK] = z[c0..c0 + CHUNK].try_into().expect("chunk");
        for k in 1..s {
            let next: &[f32; CHUNK] = z[c0 + k..c0 + k + CHUNK].try_into().expect("chunk");
            m = K::max(&m, next);
        }
        z[c0..c0 + CHUNK].copy_from_slice(&m);
    }
}

/// Step 4: scalar loads (on Zen 4 a vector gather of the same cells costs more than the 16
/// loads). Safety: every `own` is below `z.len()`.
#[inline(always)]
pub(super) unsafe fn query(own: &[u32], thr: &[f32], z: &[f32], out: &mut [u8]) {
    for ((o, &c), &t) in out.iter_mut().zip(own).zip(thr) {
        // SAFETY: the caller's guarantee.
        *o = u8::from(unsafe { *z.get_unchecked(c as usize) } > t);
    }
}

/// Scratch of the order-free pass for two rows.
#[derive(Clone, Debug, Default)]
pub(super) struct Scratch {
    at: Vec<u32>,
    own: Vec<u32>,
    thr: Vec<f32>,
    z: Vec<f32>,
}

impl Scratch {
    /// Room for two rows of layout `l` (allocates only when the layout grew).
    pub fn fit(&mut self, l: &Layout) {
        let n = 2 * l.w;
        if self.at.len() < n {
            self.at.resize(n, 0);
            self.own.resize(n, 0);
            self.thr.resize(n, 0.0);
        }
        if self.z.len() < 2 * l.len {
            self.z.resize(2 * l.len, 0.0);
        }
    }
}

/// Masks `n` rows (`disp` and `out` hold `n * w` values, `n` 1 or 2); `sc` fits `l`.
#[inline(always)]
pub(super) fn rows<K: Kernel>(
    disp: &[f32],
    out: &mut [u8],
    sc: &mut Scratch,
    margin: f32,
    l: &Layout,
) {
    let (w, n) = (l.w, disp.len() / l.w);
    debug_assert!(n == 1 || n == 2);
    let z = &mut sc.z[..n * l.len];
    z.fill(0.0);
    for r in 0..n {
        let span = r * w..(r + 1) * w;
        let row = PxRow {
            at: &mut sc.at[span.clone()],
            own: &mut sc.own[span.clone()],
            thr: &mut sc.thr[span.clone()],
        };
        K::pixels(&disp[span], row, margin, l);
    }
    // SAFETY (splats and queries): `Kernel` implementations write `at <= l.dummy < l.len` and
    // `own < l.cells` (the trait's contract), and every z-buffer here is `l.len` long.
    if n == 2 {
        let (z0, z1) = z.split_at_mut(l.len);
        let (i0, i1) = sc.at[..2 * w].split_at(w);
        let (d0, d1) = disp.split_at(w);
        unsafe { splat2([(i0, d0, z0), (i1, d1, z1)]) };
    } else {
        unsafe { splat1(&sc.at[..w], disp, z) };
    }
    for r in 0..n {
        let zr = &mut z[r * l.len..(r + 1) * l.len];
        match l.s {
            1 => {}
            2 => window_max::<K, 2>(zr, l),
            4 => window_max::<K, 4>(zr, l),
            _ => window_max::<K, 0>(zr, l),
        }
    }
    for r in 0..n {
        let span = r * w..(r + 1) * w;
        let zr = &z[r * l.len..(r + 1) * l.len];
        unsafe {
            K::query(
                &sc.own[span.clone()],
                &sc.thr[span.clone()],
                zr,
                &mut out[span],
            )
        };
    }
}

#[cfg(target_arch = "x86_64")]
pub(super) mod x86 {
    use super::{CHUNK, Kernel, Layout, PxRow, Scratch, px};
    use std::arch::x86_64::*;

    /// AVX-512F, 16 pixels per vector.
    pub struct Avx512;
    /// AVX2, 8 pixels per vector.
    pub struct Avx2;

    // SAFETY: `pixels16` clamps like `px` (unsigned minimums), its tail is `px`.
    unsafe impl Kernel for Avx512 {
        /// The AVX2 build of the query: with AVX-512 enabled LLVM vectorises it into gathers,
        /// slower on Zen 4 than the scalar loads and packs it makes for AVX2. Called through
        /// an opaque pointer, once per row: LLVM inlines even an `inline(never)` AVX2 function
        /// into this AVX-512 one, and compiles it for AVX-512 again.
        unsafe fn query(own: &[u32], thr: &[f32], z: &[f32], out: &mut [u8]) {
            let f: QueryFn = query_avx2;
            // SAFETY: the caller's guarantee; a CPU with AVX-512F here has AVX2.
            unsafe { std::hint::black_box(f)(own, thr, z, out) }
        }
        #[inline(always)]
        fn pixels(d: &[f32], out: PxRow, margin: f32, l: &Layout) {
            // SAFETY: only reached through `rows_avx512`, whose callers checked AVX-512F.
            unsafe { pixels16(d, out, margin, l) }
        }
        #[inline(always)]
        fn max(a: &[f32; CHUNK], b: &[f32; CHUNK]) -> [f32; CHUNK] {
            let mut m = [0f32; CHUNK];
            // SAFETY: CHUNK = 16 floats, one vector; AVX-512F as above.
            unsafe {
                let v = _mm512_max_ps(_mm512_loadu_ps(a.as_ptr()), _mm512_loadu_ps(b.as_ptr()));
                _mm512_storeu_ps(m.as_mut_ptr(), v);
            }
            m
        }
    }

    // SAFETY: as for `Avx512`, with `pixels8`.
    unsafe impl Kernel for Avx2 {
        #[inline(always)]
        fn pixels(d: &[f32], out: PxRow, margin: f32, l: &Layout) {
            // SAFETY: only reached through `rows_avx2`, whose callers checked AVX2.
            unsafe { pixels8(d, out, margin, l) }
        }
        #[inline(always)]
        fn max(a: &[f32; CHUNK], b: &[f32; CHUNK]) -> [f32; CHUNK] {
            let mut m = [0f32; CHUNK];
            // SAFETY: CHUNK = 16 floats, two vectors; AVX2 as above.
            unsafe {
                for h in [0, 8] {
                    let v = _mm256_max_ps(
                        _mm256_loadu_ps(a.as_ptr().add(h)),
                        _mm256_loadu_ps(b.as_ptr().add(h)),
                    );
                    _mm256_storeu_ps(m.as_mut_ptr().add(h), v);
                }
            }
            m
        }
    }

    /// [`super::rows`] compiled for AVX-512F. Safety: the CPU has AVX-512F.
    #[target_feature(enable = "avx512f")]
    pub unsafe fn rows_avx512(
        disp: &[f32],
        out: &mut [u8],
        sc: &mut Scratch,
        margin: f32,
        l: &Layout,
    ) {
        super::rows::<Avx512>(disp, out, sc, margin, l)
    }

    /// The signature of step 4.
    type QueryFn = unsafe fn(&[u32], &[f32], &[f32], &mut [u8]);

    /// [`super::query`] compiled for AVX2. Safety: the CPU has AVX2; as `query`.
    #[target_feature(enable = "avx2")]
    unsafe fn query_avx2(own: &[u32], thr: &[f32], z: &[f32], out: &mut [u8]) {
        // SAFETY: the caller's guarantee.
        unsafe { super::query(own, thr, z, out) }
    }

    /// [`super::rows`] compiled for AVX2. Safety: the CPU has AVX2.
    #[target_feature(enable = "avx2")]
    pub unsafe fn rows_avx2(
        disp: &[f32],
        out: &mut [u8],
        sc: &mut Scratch,
        margin: f32,
        l: &Layout,
    ) {
        super::rows::<Avx2>(disp, out, sc, margin, l)
    }

    /// Pixels `u..n` the portable way (the rest of a row after the last whole vector).
    fn tail(d: &[f32], out: PxRow, u: usize, n: usize, margin: f32, l: &Layout) {
        for (j, &v) in d.iter().enumerate().take(n).skip(u) {
            let p = px(v, j, margin, l);
            (out.at[j], out.own[j], out.thr[j]) = (p.at, p.own, p.thr);
        }
    }

    /// [`px`] on 16 pixels: the same float operations in the same order, no FMA; truncating
    /// conversions and unsigned minimums give the clamped cell indices (a NaN or out-of-range
    /// value converts to 0x8000_0000, which the minimum clamps, as `as usize` saturates).
    #[target_feature(enable = "avx512f")]
    unsafe fn pixels16(d: &[f32], out: PxRow, margin: f32, l: &Layout) {
        let n = out.fits(d);
        let zero = _mm512_setzero_ps();
        let (half, sf) = (_mm512_set1_ps(0.5), _mm512_set1_ps(l.s as f32));
        let half_s = _mm512_set1_ps(0.5 * l.s as f32);
        let inf = _mm512_set1_ps(f32::INFINITY);
        let (last_cell, last_first) = (
            _mm512_set1_epi32(l.cells as i32 - 1),
            _mm512_set1_epi32((l.cells - l.s) as i32),
        );
        let (offset, dummy) = (
            _mm512_set1_epi32(l.s as i32 - 1),
            _mm512_set1_epi32(l.dummy as i32),
        );
        let (vmargin, neg_inf) = (_mm512_set1_ps(margin), _mm512_set1_ps(f32::NEG_INFINITY));
        let lane = _mm512_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15);
        let mut u = 0;
        while u + 16 <= n {
            // SAFETY: u + 16 <= n, the length of every slice.
            unsafe {
                let dv = _mm512_loadu_ps(d.as_ptr().add(u));
                let uf = _mm512_cvtepi32_ps(_mm512_add_epi32(_mm512_set1_epi32(u as i32), lane));
                let valid = _mm512_cmp_ps_mask::<_CMP_LT_OQ>(_mm512_abs_ps(dv), inf)
                    & _mm512_cmp_ps_mask::<_CMP_GT_OQ>(dv, zero);
                let x = _mm512_sub_ps(uf, dv);
                let exclusive = _mm512_cmp_ps_mask::<_CMP_LT_OQ>(x, zero);
                // max(x, 0) gives 0 for NaN, as f32::max
                let xs = _mm512_mul_ps(_mm512_add_ps(_mm512_max_ps(x, zero), half), sf);
                let own = _mm512_min_epu32(_mm512_cvttps_epi32(xs), last_cell);
                let first = _mm512_min_epu32(
                    _mm512_cvttps_epi32(_mm512_add_ps(_mm512_sub_ps(xs, half_s), half)),
                    last_first,
                );
                let splats = valid & !exclusive;
                let at = _mm512_mask_mov_epi32(dummy, splats, _mm512_add_epi32(first, offset));
                let thr = _mm512_mask_mov_ps(inf, valid, neg_inf);
                let thr = _mm512_mask_mov_ps(thr, splats, _mm512_add_ps(dv, vmargin));
                _mm512_storeu_si512(out.at.as_mut_ptr().add(u).cast(), at);
                _mm512_storeu_si512(out.own.as_mut_ptr().add(u).cast(), own);
                _mm512_storeu_ps(out.thr.as_mut_ptr().add(u), thr);
            }
            u += 16;
        }
        tail(d, out, u, n, margin, l);
    }

    /// [`pixels16`] in AVX2, 8 pixels per vector (lane masks as all-ones words).
    #[target_feature(enable = "avx2")]
    unsafe fn pixels8(d: &[f32], out: PxRow, margin: f32, l: &Layout) {
        let n = out.fits(d);
        let zero = _mm256_setzero_ps();
        let (half, sf) = (_mm256_set1_ps(0.5), _mm256_set1_ps(l.s as f32));
        let half_s = _mm256_set1_ps(0.5 * l.s as f32);
        let inf = _mm256_set1_ps(f32::INFINITY);
        let abs_mask = _mm256_castsi256_ps(_mm256_set1_epi32(0x7fff_ffff));
        let (last_cell, last_first) = (
            _mm256_set1_epi32(l.cells as i32 - 1),
            _mm256_set1_epi32((l.cells - l.s) as i32),
        );
        let (offset, dummy) = (
            _mm256_set1_epi32(l.s as i32 - 1),
            _mm256_set1_epi32(l.dummy as i32),
        );
        let (vmargin, neg_inf) = (_mm256_set1_ps(margin), _mm256_set1_ps(f32::NEG_INFINITY));
        let lane = _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7);
        let mut u = 0;
        while u + 8 <= n {
            // SAFETY: u + 8 <= n, the length of every slice.
            unsafe {
                let dv = _mm256_loadu_ps(d.as_ptr().add(u));
                let uf = _mm256_cvtepi32_ps(_mm256_add_epi32(_mm256_set1_epi32(u as i32), lane));
                let valid = _mm256_and_ps(
                    _mm256_cmp_ps::<_CMP_LT_OQ>(_mm256_and_ps(dv, abs_mask), inf),
                    _mm256_cmp_ps::<_CMP_GT_OQ>(dv, zero),
                );
                let x = _mm256_sub_ps(uf, dv);
                let exclusive = _mm256_cmp_ps::<_CMP_LT_OQ>(x, zero);
                // max(x, 0) gives 0 for NaN, as f32::max
                let xs = _mm256_mul_ps(_mm256_add_ps(_mm256_max_ps(x, zero), half), sf);
                let own = _mm256_min_epu32(_mm256_cvttps_epi32(xs), last_cell);
                let first = _mm256_min_epu32(
                    _mm256_cvttps_epi32(_mm256_add_ps(_mm256_sub_ps(xs, half_s), half)),
                    last_first,
                );
                let splats = _mm256_andnot_ps(exclusive, valid);
                let at = _mm256_blendv_epi8(
                    dummy,
                    _mm256_add_epi32(first, offset),
                    _mm256_castps_si256(splats),
                );
                let thr = _mm256_blendv_ps(inf, neg_inf, valid);
                let thr = _mm256_blendv_ps(thr, _mm256_add_ps(dv, vmargin), splats);
                _mm256_storeu_si256(out.at.as_mut_ptr().add(u).cast(), at);
                _mm256_storeu_si256(out.own.as_mut_ptr().add(u).cast(), own);
                _mm256_storeu_ps(out.thr.as_mut_ptr().add(u), thr);
            }
            u += 8;
        }
        tail(d, out, u, n, margin, l);
    }
}
