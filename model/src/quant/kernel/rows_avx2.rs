//! The AVX2 row kernels ([`Path::Avx2Rows`]): the row kernels of [`Path::Avx512Rows`] (same
//! zero-point-padded input, same weight packing, same 16-lane layout of output pixels and
//! channels, same threading) for CPUs without AVX-512 or VNNI, such as AMD Zen 2/3.
//!
//! * One 16-lane vector of the AVX-512 kernels is two `ymm` halves here (lanes 0-7 and 8-15),
//!   so the weight packing and the epilogue constants are shared, and the pixel-packed widths
//!   (1, 4, 8 output channels) keep their lanes.
//! * The multiply is the **sign kernel** of the AVX2 tiles (see the module doc of `kernel`):
//!   `vpmaddubsw(|a - 128|, sign(w, a - 128))`, exact for weights in -127..=127, widened by
//!   `vpmaddwd` by 1; it sums `(a - 128) * w`, so the zero-point correction uses `zp - 128`.
//!   A layer with a -128 weight (which the symmetric quantisation never produces) runs on the
//!   AVX2 tiles' split kernel instead ([`uses_rows`]).
//! * The activations of a half come from one dword broadcast (16 channels: one pixel per
//!   vector, both halves; 8 channels: one pixel per half), two broadcasts (4 channels: two
//!   pixels per half) or plain loads (1 channel, 4- or 8-byte pixels: eight pixels per half),
//!   for 1 channel of 16 or 32 input channels at stride 1 plain loads of whole pixels with
//!   the channels in the lanes (`CHANNEL_LANES`), and a dword gather for other wide pixels.
//! * The epilogue is the AVX-512 one written over 16 plain lanes ([`Epi::lanes16`]): the same
//!   operations in the same order, so the outputs are bit-identical (tested); LLVM vectorises
//!   the lane loops for AVX2.

use super::rows::RowCall;
use super::rows::x86rows::{Epi, lanes, row_offset, tap_offsets};
use super::*;
use std::arch::x86_64::*;

/// Logical 16-lane vectors per tile (8 ymm accumulators of 16 registers).
const T: usize = 4;

/// # Safety
/// AVX2 available; `c.p` made by the padded fill for `c.shape`; rows `r0..r1` of the output
/// (row = (b, z, y)); no weight of `c.w` is -128.
#[target_feature(enable = "avx2,fma")]
pub(super) unsafe fn run_rows(c: &RowCall, r0: usize, r1: usize) {
    let (shape, p, w, rw, epi) = (c.shape, c.p, c.w, c.rw, c.epi);
    let cp = shape.cin_pad();
    let cb = row_cb(shape.cout);
    let step = shape.stride[2] * cp;
    let tap_off = tap_offsets(shape, &p);
    // The sign kernel sums (a - 128) * w.
    let lanes = lanes(w, c.zp as i32 - 128, epi);
    let e = Epi::new(epi, &lanes, shape.cout, cb);
    let gidx: [i32; 8] = std::array::from_fn(|l| (l * step) as i32);
    let gidx = unsafe { _mm256_loadu_si256(gidx.as_ptr() as *const __m256i) };
    let mode = match cb {
        16 => CHANNELS16,
        8 => CHANNELS8,
        4 => CHANNELS4,
        _ if super::rows::channels_in_lanes(shape, 32) => CHANNEL_LANES,
        _ if step == 4 => PIXELS1_DENSE,
        _ if step == 8 => PIXELS1_PAIRS,
        _ => PIXELS1_GATHER,
    };
    let rows = Rows {
        shape,
        p: &p,
        w,
        rw,
        e: &e,
        tap_off: &tap_off,
        gidx,
    };
    // SAFETY: the caller's contract.
    unsafe {
        match mode {
            CHANNELS16 => rows.run::<CHANNELS16>(r0, r1),
            CHANNELS8 => rows.run::<CHANNELS8>(r0, r1),
            CHANNELS4 => rows.run::<CHANNELS4>(r0, r1),
            PIXELS1_DENSE => rows.run::<PIXELS1_DENSE>(r0, r1),
            PIXELS1_PAIRS => rows.run::<PIXELS1_PAIRS>(r0, r1),
            CHANNEL_LANES => rows.run::<CHANNEL_LANES>(r0, r1),
            _ => rows.run::<PIXELS1_GATHER>(r0, r1),
        }
    }
}

/// What every output row of one call shares.
struct Rows<'a> {
    shape: &'a ConvShape,
    p: &'a PadGeom,
    w: &'a PackedWeights,
    rw: &'a [i8],
    e: &'a Epi<'a>,
    tap_off: &'a [isize],
    gidx: __m256i,
}

impl Rows<'_> {
    /// Output rows `r0..r1` with the activation form `M`.
    ///
    /// # Safety
    /// As [`run_rows`].
    #[target_feature(enable = "avx2,fma")]
    unsafe fn run<const M: u8>(&self, r0: usize, r1: usize) {
        let (shape, p) = (self.shape, self.p);
        let [_, _, ow] = shape.output();
        let cp = shape.cin_pad();
        let cb = row_cb(shape.cout);
        let np = 16 / cb;
        let step = shape.stride[2] * cp;
        let nblk = shape.cout.div_ceil(16);
        let panel = self.w.panel();
        let base = p.base.0 as *const u8;
        for r in r0..r1 {
            let row_off = row_offset(shape, p, r);
            let m_row = r * ow;
            let mut x0 = 0;
            while x0 < ow {
                let big = x0 + T * np <= ow;
                let k = Kernel {
                    // SAFETY (all tiles): reads stay inside the padded buffer (its slack).
                    a: unsafe { base.add(row_off + x0 * step) },
                    tap_off: self.tap_off,
                    cg: cp / 4,
                    step,
                    gidx: self.gidx,
                };
                for nb0 in 0..nblk {
                    let wp = if cb == 16 {
                        unsafe { self.w.data.as_ptr().add(nb0 * panel) }
                    } else {
                        self.rw.as_ptr()
                    };
                    unsafe {
                        if big {
                            let acc = k.tile::<T, M>(wp);
                            for (i, v) in acc.iter().enumerate() {
                                self.e.lanes16(v, m_row + x0 + i * np, nb0, np);
                            }
                        } else {
                            let acc = k.tile::<1, M>(wp);
                            self.e.lanes16(&acc[0], m_row + x0, nb0, np.min(ow - x0));
                        }
                    }
                }
                x0 += if big { T * np } else { np };
            }
        }
    }
}

// How the activations of one 16-lane vector are formed (see the module doc): a const generic
// of the tile kernel, so that each form is its own loop with its accumulators in registers.
/// 16+ output channels: one pixel per vector, its dword broadcast to both halves.
const CHANNELS16: u8 = 0;
/// 5-8 output channels: two pixels per vector, one per half.
const CHANNELS8: u8 = 1;
/// 2-4 output channels: four pixels per vector, two per half.
const CHANNELS4: u8 = 2;
/// One output channel, 4-byte pixels: sixteen pixels per vector, one plain load per half.
const PIXELS1_DENSE: u8 = 3;
/// One output channel, 8-byte pixel steps: sixteen pixels per vector, per half two loads and a
/// dword permutation each (no gather).
const PIXELS1_PAIRS: u8 = 4;
/// One output channel, wider pixels: sixteen pixels per vector, a dword gather per half.
const PIXELS1_GATHER: u8 = 5;
/// One output channel of 16 or 32 input channels at stride 1: the input channels in the lanes
/// ([`Kernel::channel_lanes`]), plain loads instead of the gather.
const CHANNEL_LANES: u8 = 6;

/// The operands of one tile: the tap (0, 0, 0) of its first pixel in the padded input.
struct Kernel<'a> {
    a: *const u8,
    tap_off: &'a [isize],
    cg: usize,
    step: usize,
    /// Lane -> byte offset of its pixel (`lane * step`), for the gather.
    gidx: __m256i,
}

impl Kernel<'_> {
    /// The corrected-later accumulators `sum((a - 128) * w)` of `V` consecutive vectors;
    /// `w` is the block's weight panel (16 channels) or the lane-replicated row weights.
    #[inline]
    #[target_feature(enable = "avx2")]
    unsafe fn tile<const V: usize, const M: u8>(&self, w: *const i8) -> [[i32; 16]; V] {
        if M == CHANNEL_LANES {
            // SAFETY: as this function.
            return std::array::from_fn(|i| unsafe {
                match self.cg {
                    4 => self.channel_lanes::<8>(w, i * 16),
                    _ => self.channel_lanes::<16>(w, i * 16),
                }
            });
        }
        unsafe {
            let flip = _mm256_set1_epi8(0x80u8 as i8);
            let ones = _mm256_set1_epi16(1);
            // Lanes 0-3 take dwords 0, 2, 4, 6 of the first load, lanes 4-7 of the second.
            let pairs = _mm256_setr_epi32(0, 2, 4, 6, 0, 2, 4, 6);
            let mut acc = [[_mm256_setzero_si256(); 2]; V];
            let np = match M {
                CHANNELS16 => 1,
                CHANNELS8 => 2,
                CHANNELS4 => 4,
                _ => 16,
            };
            let dword = |p: *const u8| (p as *const i32).read_unaligned();
            for (t, &off) in self.tap_off.iter().enumerate() {
                let at = self.a.offset(off);
                let wt = w.add(t * self.cg * 64);
                for g in 0..self.cg {
                    // PIXELS1_PAIRS: dword 2p + g of the 8 pixels in two 32-byte loads.
                    let pick = _mm256_add_epi32(pairs, _mm256_set1_epi32(g as i32));
                    let w0 = _mm256_loadu_si256(wt.add(g * 64) as *const __m256i);
                    // Lanes 8-15 carry other channels only with 16 channels per pixel; the
                    // pixel-packed weights repeat lanes 0-7.
                    let w1 = if M == CHANNELS16 {
                        _mm256_loadu_si256(wt.add(g * 64 + 32) as *const __m256i)
                    } else {
                        w0
                    };
                    for (i, acc_i) in acc.iter_mut().enumerate() {
                        let px = at.add(i * np * self.step + g * 4);
                        let pixel = |k: usize| px.add(k * self.step);
                        let (lo, hi) = match M {
                            CHANNELS16 => {
                                let v = _mm256_set1_epi32(dword(px));
                                (v, v)
                            }
                            CHANNELS8 => (
                                _mm256_set1_epi32(dword(pixel(0))),
                                _mm256_set1_epi32(dword(pixel(1))),
                            ),
                            CHANNELS4 => {
                                let two = |k: usize| {
                                    _mm256_set_m128i(
                                        _mm_set1_epi32(dword(pixel(k + 1))),
                                        _mm_set1_epi32(dword(pixel(k))),
                                    )
                                };
                                (two(0), two(2))
                            }
                            PIXELS1_DENSE => (
                                _mm256_loadu_si256(px as *const __m256i),
                                _mm256_loadu_si256(pixel(8) as *const __m256i),
                            ),
                            PIXELS1_PAIRS => {
                                let eight = |p: *const u8| {
                                    let p = p.sub(g * 4);
                                    let a = _mm256_loadu_si256(p as *const __m256i);
                                    let b = _mm256_loadu_si256(p.add(32) as *const __m256i);
                                    _mm256_blend_epi32::<0xF0>(
                                        _mm256_permutevar8x32_epi32(a, pick),
                                        _mm256_permutevar8x32_epi32(b, pick),
                                    )
                                };
                                (eight(px), eight(pixel(8)))
                            }
                            _ => (
                                _mm256_i32gather_epi32::<1>(px as *const i32, self.gidx),
                                _mm256_i32gather_epi32::<1>(pixel(8) as *const i32, self.gidx),
                            ),
                        };
                        for (h, (av, wv)) in [(lo, w0), (hi, w1)].into_iter().enumerate() {
                            // a - 128 as i8 (the top bit flipped) and its magnitude 0..=128.
                            let s = _mm256_xor_si256(av, flip);
                            let pr =
                                _mm256_maddubs_epi16(_mm256_abs_epi8(s), _mm256_sign_epi8(wv, s));
                            acc_i[h] = _mm256_add_epi32(acc_i[h], _mm256_madd_epi16(pr, ones));
                        }
                    }
                }
            }
            let mut out = [[0i32; 16]; V];
            for (o, a) in out.iter_mut().zip(&acc) {
                _mm256_storeu_si256(o.as_mut_ptr() as *mut __m256i, a[0]);
                _mm256_storeu_si256(o.as_mut_ptr().add(8) as *mut __m256i, a[1]);
            }
            out
        }
    }

    /// The 16 pixels from `px0` of a one-channel layer with the input channels in the lanes
    /// (the AVX-512 `tile_lanes`): at every tap `NV` 32-byte loads hold the pixels whole (`32 /
    /// cp` each), multiplied by the tap's weights repeated per pixel (`w`: `[taps][64]`, the
    /// first 32 bytes used) with the sign kernel; each pixel's sum is then spread over its `cp
    /// / 4` lanes, added up after the taps. `NV = cp / 2`.
    #[inline]
    #[target_feature(enable = "avx2")]
    unsafe fn channel_lanes<const NV: usize>(&self, w: *const i8, px0: usize) -> [i32; 16] {
        unsafe {
            let flip = _mm256_set1_epi8(0x80u8 as i8);
            let ones = _mm256_set1_epi16(1);
            let mut acc = [_mm256_setzero_si256(); NV];
            let a = self.a.add(px0 * self.step);
            for (t, &off) in self.tap_off.iter().enumerate() {
                let at = a.offset(off);
                let wv = _mm256_loadu_si256(w.add(t * 64) as *const __m256i);
                for (i, acc_i) in acc.iter_mut().enumerate() {
                    let s = _mm256_xor_si256(
                        _mm256_loadu_si256(at.add(i * 32) as *const __m256i),
                        flip,
                    );
                    let pr = _mm256_maddubs_epi16(_mm256_abs_epi8(s), _mm256_sign_epi8(wv, s));
                    *acc_i = _mm256_add_epi32(*acc_i, _mm256_madd_epi16(pr, ones));
                }
            }
            // Lane l of load i is lane i * 8 + l of the pixels' run: pixel p owns `NV / 2`.
            let mut flat = [[0i32; 8]; NV];
            for (f, a) in flat.iter_mut().zip(&acc) {
                _mm256_storeu_si256(f.as_mut_ptr() as *mut __m256i, *a);
            }
            let flat = flat.as_flattened();
            let per = NV / 2;
            std::array::from_fn(|p| {
                flat[p * per..(p + 1) * per]
                    .iter()
                    .fold(0i32, |s, &v| s.wrapping_add(v))
            })
        }
    }
}
