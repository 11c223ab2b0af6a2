//! The two passes in AVX2 with the transposes fused into them (see "Speed" in the parent module
//! doc): the portable passes, operation for operation (same order of adds, subtracts and
//! divisions, no FMA), on `LANES / 8` interleaved 8-lane groups of the block.
//!
//! - Pass 1 (left to right) transposes each tile of 8 columns of the block's rows into a small
//!   column-major staging tile just before it needs those columns, and writes its output
//!   columns to `rows` (read back by pass 2 and by its own window's leaving column).
//! - Pass 2 (right to left) writes its output columns to a ring of the last `ring.len()`
//!   columns (its leaving column and the tile being finished), and transposes each finished
//!   tile straight back into the block's rows.
//!
//! The transposes are throughput work; the passes are a latency chain (divide, blend, add,
//! subtract per column): in one loop the core overlaps the two. No output is a blend of a value
//! loaded from the address it is stored to: LLVM turns that pattern into a masked store, which
//! is slow on AMD CPUs and defeats store-to-load forwarding.

use super::{LANES, Lanes, MaskLanes};
use std::arch::x86_64::*;

/// 8-lane groups in a block.
const GROUPS: usize = LANES / 8;
const _: () = assert!(LANES.is_multiple_of(8));

/// Pointers into a block of `LANES` rows of width `w` (row-major, as the image stores them).
#[derive(Clone, Copy)]
pub struct Block<'a> {
    pub disp: &'a [f32],
    pub mask: &'a [u8],
    pub w: usize,
}

#[inline(always)]
unsafe fn load(p: &Lanes, g: usize) -> __m256 {
    // SAFETY: g < GROUPS, so 8 * g + 8 <= LANES.
    unsafe { _mm256_loadu_ps(p.as_ptr().add(8 * g)) }
}

#[inline(always)]
unsafe fn store(p: &mut Lanes, g: usize, v: __m256) {
    // SAFETY: as in `load`.
    unsafe { _mm256_storeu_ps(p.as_mut_ptr().add(8 * g), v) }
}

#[inline(always)]
unsafe fn load_mask(p: &MaskLanes, g: usize) -> __m256 {
    // SAFETY: as in `load`.
    unsafe { _mm256_loadu_ps(p.as_ptr().add(8 * g).cast()) }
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

/// Columns `j0..j0 + 8` of the block into the staging tile (column-major), the mask as
/// all-ones words where occluded. Needs `j0 + 8 <= w`.
#[inline]
#[target_feature(enable = "avx2")]
unsafe fn stage_tile(b: Block, j0: usize, tile: &mut [Lanes; 8], occ: &mut [MaskLanes; 8]) {
    let zero = _mm256_setzero_si256();
    for g in 0..GROUPS {
        let mut d = [_mm256_setzero_ps(); 8];
        let mut m = [_mm256_setzero_ps(); 8];
        for i in 0..8 {
            let at = (8 * g + i) * b.w + j0;
            // SAFETY: at + 8 <= LANES * w, the length of both slices (checked by the caller).
            unsafe {
                d[i] = _mm256_loadu_ps(b.disp.as_ptr().add(at));
                let bytes = _mm256_cvtepu8_epi32(_mm_loadl_epi64(b.mask.as_ptr().add(at).cast()));
                // m != 0 as all ones (the bytes are zero-extended, so > 0 is != 0)
                m[i] = _mm256_castsi256_ps(_mm256_cmpgt_epi32(bytes, zero));
            }
        }
        // SAFETY: register shuffles; k < 8 indexes the tiles, g < GROUPS.
        unsafe {
            let (dc, mc) = (transpose8(d), transpose8(m));
            for k in 0..8 {
                store(&mut tile[k], g, dc[k]);
                _mm256_storeu_ps(occ[k].as_mut_ptr().add(8 * g).cast(), mc[k]);
            }
        }
    }
}

/// The partial last tile (`j0 + 8 > w`), lane by lane.
fn stage_tail(b: Block, j0: usize, tile: &mut [Lanes; 8], occ: &mut [MaskLanes; 8]) {
    for (k, j) in (j0..b.w).enumerate() {
        for r in 0..LANES {
            tile[k][r] = b.disp[r * b.w + j];
            occ[k][r] = u32::from(b.mask[r * b.w + j] != 0).wrapping_neg();
        }
    }
}

/// Pass 1 (`super::fill_after_first_visible`) over a block, reading it through the staging
/// tile; output columns to `rows` (`w` of them). Returns each row's first visible pixel
/// (`super::first_visible_of`), which it finds on the way instead of in a scan of its own: the
/// pass needs, at column `j`, whether columns `j` and `j - n` are at or after it, and with
/// `c` = the count of columns up to `j` before it (`min(first_visible, j + 1)`), column
/// `l <= j` is before it exactly when `c > l`.
///
/// Safety: the CPU has AVX2; `b.disp` and `b.mask` hold `LANES * b.w` values.
#[target_feature(enable = "avx2")]
pub unsafe fn pass1(b: Block, rows: &mut [Lanes], n: usize) -> [i32; LANES] {
    let w = b.w;
    assert!(b.disp.len() >= LANES * w && b.mask.len() >= LANES * w && rows.len() >= w);
    let mut tile = [[0f32; LANES]; 8];
    let mut occ = [[0u32; LANES]; 8];
    let one = _mm256_set1_ps(1.0);
    let nv = _mm256_set1_epi32(n as i32);
    // `c`: the columns so far that lie before the first visible one. It is all the state
    // besides the sums (the registers do not hold more: four groups of sum, count and
    // first-visible state spilled to the stack, on the chain): the window's count is
    // `min(j - c, n)` (exact small integers, so the same floats as the running count of
    // `super::fill_after_first_visible`), and `c` grows while every column so far is occluded.
    let mut unseen = [_mm256_setzero_si256(); GROUPS];
    let mut sum = [_mm256_setzero_ps(); GROUPS];
    for j in 0..w {
        let k = j % 8;
        if k == 0 {
            if j + 8 <= w {
                // SAFETY: j + 8 <= w (the sizes are asserted above).
                unsafe { stage_tile(b, j, &mut tile, &mut occ) };
            } else {
                stage_tail(b, j, &mut tile, &mut occ);
            }
        }
        let jv = _mm256_set1_epi32(j as i32);
        let leaving = j.checked_sub(n).map(|l| (l, _mm256_set1_epi32(l as i32)));
        for g in 0..GROUPS {
            // SAFETY: g < GROUPS; j < w <= rows.len(); j - n < j.
            unsafe {
                let col = load(&tile[k], g);
                let occluded = load_mask(&occ[k], g);
                // The window's count before column j, from c = min(first_visible, j).
                let count =
                    _mm256_cvtepi32_ps(_mm256_min_epi32(_mm256_sub_epi32(jv, unseen[g]), nv));
                let fill = _mm256_div_ps(sum[g], _mm256_max_ps(count, one));
                // c = min(first_visible, j + 1): one more where all of 0..=j is occluded.
                let still = _mm256_and_si256(
                    _mm256_cmpeq_epi32(unseen[g], jv),
                    _mm256_castps_si256(occluded),
                );
                unseen[g] = _mm256_sub_epi32(unseen[g], still);
                // before = first_visible > j: not yet in the window (all-ones lanes).
                let before = _mm256_castsi256_ps(_mm256_cmpgt_epi32(unseen[g], jv));
                let sel = _mm256_andnot_ps(before, occluded);
                let v = _mm256_blendv_ps(col, fill, sel);
                store(&mut rows[j], g, v);
                // andnot(before, v), with the mask applied to `col` off the chain: where
                // `before`, `sel` is 0 and picks the masked `col` (0).
                let added = _mm256_blendv_ps(_mm256_andnot_ps(before, col), fill, sel);
                sum[g] = _mm256_add_ps(sum[g], added);
                if let Some((l, lv)) = leaving {
                    let kept = _mm256_castsi256_ps(_mm256_cmpgt_epi32(unseen[g], lv));
                    let old = load(&rows[l], g);
                    sum[g] = _mm256_sub_ps(sum[g], _mm256_andnot_ps(kept, old));
                }
            }
        }
    }
    let mut first_visible = [0i32; LANES];
    for (g, c) in unseen.iter().enumerate() {
        // SAFETY: 8 * g + 8 <= LANES.
        unsafe { _mm256_storeu_si256(first_visible.as_mut_ptr().add(8 * g).cast(), *c) };
    }
    first_visible
}

/// Pass 2 (`super::fill_leading_runs`) over `rows` (pass 1's output), writing the block's rows.
/// `ring` holds a power of two of columns, more than `n` and at least 8.
///
/// Safety: the CPU has AVX2; `disp` holds `LANES * w` values, `rows` `w` columns.
#[target_feature(enable = "avx2")]
pub unsafe fn pass2(
    rows: &[Lanes],
    ring: &mut [Lanes],
    disp: &mut [f32],
    w: usize,
    first_visible: &[i32; LANES],
    n: usize,
) {
    let r_mask = ring.len() - 1;
    assert!(ring.len().is_power_of_two() && ring.len() > n && ring.len() >= 8);
    assert!(disp.len() >= LANES * w && rows.len() >= w);
    let fv: [__m256i; GROUPS] = std::array::from_fn(|g| unsafe {
        // SAFETY: 8 * g + 8 <= LANES.
        _mm256_loadu_si256(first_visible.as_ptr().add(8 * g).cast())
    });
    let wv = _mm256_set1_epi32(w as i32);
    // Rows with no visible pixel (first_visible == w) are left unchanged.
    let has_visible: [__m256i; GROUPS] = std::array::from_fn(|g| _mm256_cmpgt_epi32(wv, fv[g]));
    let mut sum = [_mm256_setzero_ps(); GROUPS];
    let mut count = 0.0f32;
    for j in (0..w).rev() {
        let jv = _mm256_set1_epi32(j as i32);
        let fill_div = _mm256_set1_ps(count.max(1.0));
        for g in 0..GROUPS {
            // SAFETY: g < GROUPS; j < w <= rows.len(); ring indices are masked.
            unsafe {
                let col = load(&rows[j], g);
                let in_run = _mm256_castsi256_ps(_mm256_and_si256(
                    _mm256_cmpgt_epi32(fv[g], jv),
                    has_visible[g],
                ));
                let fill = _mm256_div_ps(sum[g], fill_div);
                let out = _mm256_blendv_ps(col, fill, in_run);
                store(&mut ring[j & r_mask], g, out);
                sum[g] = _mm256_add_ps(sum[g], out);
                if j + n < w {
                    sum[g] = _mm256_sub_ps(sum[g], load(&ring[(j + n) & r_mask], g));
                }
            }
        }
        count = (count + 1.0).min(n as f32);
        if j % 8 == 0 {
            if j + 8 <= w {
                // SAFETY: j + 8 <= w; the tile's 8 columns are in the ring (ring.len() >= 8).
                unsafe { unstage_tile(ring, r_mask, disp, w, j) };
            } else {
                unstage_tail(ring, r_mask, disp, w, j);
            }
        }
    }
}

/// Columns `j0..j0 + 8` from the ring back into the block's rows. Needs `j0 + 8 <= w`.
#[inline]
#[target_feature(enable = "avx2")]
unsafe fn unstage_tile(ring: &[Lanes], r_mask: usize, disp: &mut [f32], w: usize, j0: usize) {
    for g in 0..GROUPS {
        // SAFETY: ring indices are masked; (8 * g + i) * w + j0 + 8 <= LANES * w.
        unsafe {
            let c: [__m256; 8] = std::array::from_fn(|k| load(&ring[(j0 + k) & r_mask], g));
            let r = transpose8(c);
            for (i, ri) in r.iter().enumerate() {
                _mm256_storeu_ps(disp.as_mut_ptr().add((8 * g + i) * w + j0), *ri);
            }
        }
    }
}

/// The partial last tile (`j0 + 8 > w`), lane by lane.
fn unstage_tail(ring: &[Lanes], r_mask: usize, disp: &mut [f32], w: usize, j0: usize) {
    for j in j0..w {
        for r in 0..LANES {
            disp[r * w + j] = ring[j & r_mask][r];
        }
    }
}
