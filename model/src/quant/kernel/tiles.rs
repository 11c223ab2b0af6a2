//! The tile kernels: an indirection table of input pointers per tile of output positions, one
//! micro-kernel per instruction set (AVX-512 VNNI, AVX-VNNI, AVX2 sign and split, scalar), and
//! the threading of the tile paths (contiguous ranges of tiles under `std::thread::scope`).

use super::*;

/// Convolution by the given path: calls `sink` for every tile of the output. `input` is the
/// `N D H W cin_pad` u8 tensor with zero point `zp`.
pub fn conv_run(
    path: Path,
    shape: &ConvShape,
    input: &[u8],
    zp: u8,
    w: &PackedWeights,
    threads: usize,
    sink: &dyn TileSink,
) -> Result<(), String> {
    shape.validate()?;
    path.check_available()?;
    w.check_fits(shape)?;
    if input.len() != shape.input_len() {
        return Err(format!(
            "input has {} bytes, {shape:?} needs {}",
            input.len(),
            shape.input_len()
        ));
    }
    // The row path's tile fallback.
    let path = match path {
        Path::Avx512Rows => Path::Avx512Vnni,
        Path::Avx2Rows => Path::Avx2,
        p => p,
    };
    let mr = path.mr();
    let m = shape.m();
    let tiles = m.div_ceil(mr);
    let threads = threads.clamp(1, 16).min(tiles.div_ceil(64)).max(1);
    let ctx = Ctx::new(path, shape, input, zp, w);
    if threads == 1 {
        ctx.run_range(0, m, sink);
        return Ok(());
    }
    let per = tiles.div_ceil(threads);
    std::thread::scope(|s| {
        for i in 1..threads {
            let (b, e) = ((i * per * mr).min(m), ((i + 1) * per * mr).min(m));
            let ctx = &ctx;
            if b < e {
                s.spawn(move || ctx.run_range(b, e, sink));
            }
        }
        ctx.run_range(0, (per * mr).min(m), sink);
    });
    Ok(())
}

struct Ctx<'a> {
    path: Path,
    shape: ConvShape,
    out: [usize; 3],
    input: &'a [u8],
    zp: u8,
    w: &'a PackedWeights,
    zrow: Vec<u8>,
    /// Byte offset of each tap from the tap (0,0,0) position.
    tap_off: Vec<isize>,
}

impl<'a> Ctx<'a> {
    fn new(path: Path, shape: &ConvShape, input: &'a [u8], zp: u8, w: &'a PackedWeights) -> Self {
        let cp = shape.cin_pad();
        let [_, ih, iw] = shape.input;
        let [kd, kh, kw] = shape.kernel;
        let mut tap_off = Vec::with_capacity(kd * kh * kw);
        for td in 0..kd {
            for ty in 0..kh {
                for tx in 0..kw {
                    let dz = td * shape.dilation[0];
                    let dy = ty * shape.dilation[1];
                    let dx = tx * shape.dilation[2];
                    tap_off.push((((dz * ih + dy) * iw + dx) * cp) as isize);
                }
            }
        }
        Self {
            path,
            shape: *shape,
            out: shape.output(),
            input,
            zp,
            w,
            zrow: vec![zp; cp.max(4)],
            tap_off,
        }
    }

    /// Fills `ptrs[r * taps + t]` for rows `m0..m0 + rows` (rows beyond repeat row 0).
    fn fill_ptrs(&self, m0: usize, rows: usize, mr: usize, ptrs: &mut [*const u8]) {
        let s = &self.shape;
        let [od, oh, ow] = self.out;
        let [id, ih, iw] = s.input;
        let [kd, kh, kw] = s.kernel;
        let cp = s.cin_pad();
        let base = self.input.as_ptr();
        let taps = kd * kh * kw;
        // Coordinates of row 0, then advanced row by row (no division per row).
        let (mut x, mut y, mut z, mut b) = (
            m0 % ow,
            (m0 / ow) % oh,
            (m0 / (ow * oh)) % od,
            m0 / (ow * oh * od),
        );
        for r in 0..rows {
            if r > 0 {
                x += 1;
                if x == ow {
                    x = 0;
                    y += 1;
                    if y == oh {
                        y = 0;
                        z += 1;
                        if z == od {
                            z = 0;
                            b += 1;
                        }
                    }
                }
            }
            let z0 = (z * s.stride[0]) as isize - s.pad[0] as isize;
            let y0 = (y * s.stride[1]) as isize - s.pad[1] as isize;
            let x0 = (x * s.stride[2]) as isize - s.pad[2] as isize;
            let span = |i: usize| (s.dilation[i] * (s.kernel[i] - 1)) as isize;
            let interior = z0 >= 0
                && y0 >= 0
                && x0 >= 0
                && z0 + span(0) < id as isize
                && y0 + span(1) < ih as isize
                && x0 + span(2) < iw as isize;
            if interior {
                let off = ((((b * id) as isize + z0) * ih as isize + y0) * iw as isize + x0)
                    * cp as isize;
                // In bounds: interior check above.
                let row = &mut ptrs[r * taps..(r + 1) * taps];
                for (p, &o) in row.iter_mut().zip(&self.tap_off) {
                    *p = base.wrapping_offset(off + o);
                }
            } else {
                let mut t = 0;
                for td in 0..kd {
                    let iz = z0 + (td * s.dilation[0]) as isize;
                    for ty in 0..kh {
                        let iy = y0 + (ty * s.dilation[1]) as isize;
                        for tx in 0..kw {
                            let ix = x0 + (tx * s.dilation[2]) as isize;
                            let inside = iz >= 0
                                && iy >= 0
                                && ix >= 0
                                && iz < id as isize
                                && iy < ih as isize
                                && ix < iw as isize;
                            ptrs[r * taps + t] = if inside {
                                let off = (((b * id) as isize + iz) * ih as isize + iy)
                                    * iw as isize
                                    + ix;
                                base.wrapping_offset(off * cp as isize)
                            } else {
                                self.zrow.as_ptr()
                            };
                            t += 1;
                        }
                    }
                }
            }
        }
        for r in rows..mr {
            ptrs.copy_within(0..taps, r * taps);
        }
    }

    fn run_range(&self, mb: usize, me: usize, sink: &dyn TileSink) {
        let mr = self.path.mr();
        let nbmax = self.path.nb();
        let taps = self.w.taps();
        let cg = self.w.groups();
        let panel = self.w.panel();
        let nblk = self.w.blocks();
        let narrow = self.w.cout <= NARROW;
        let mut ptrs = vec![std::ptr::null::<u8>(); taps * mr];
        let mut acc = [0i32; ACC_TILE];
        // The AVX2 sign kernel sums (a - 128) * w: correct with zp - 128 instead of zp.
        let sign = self.path == Path::Avx2 && !self.w.has_min;
        let zp = self.zp as i32 - if sign { 128 } else { 0 };
        let mut m0 = mb;
        while m0 < me {
            let rows = mr.min(me - m0);
            self.fill_ptrs(m0, rows, mr, &mut ptrs);
            let mut nb0 = 0;
            while nb0 < nblk {
                let nbs = nbmax.min(nblk - nb0);
                let wp = &self.w.data[nb0 * panel..];
                let tile = TileOperands {
                    ptrs: &ptrs,
                    mr,
                    taps,
                    cg,
                    w: wp,
                    panel,
                    nbs,
                };
                // SAFETY: every pointer in `ptrs` addresses `cin_pad` readable bytes (input or zrow),
                // `wp` holds `nbs` panels, `acc` holds mr x 32 values; the path is available.
                unsafe { micro(self.path, tile, narrow, sign, &mut acc) };
                let n0 = nb0 * 16;
                let ncols = (nbs * 16).min(self.w.cout - n0);
                for r in 0..rows {
                    for j in 0..ncols {
                        acc[r * ACC_LD + j] -= zp * self.w.wsum[n0 + j];
                    }
                }
                sink.write(m0, rows, n0, ncols, &acc, ACC_LD);
                nb0 += nbs;
            }
            m0 += rows;
        }
    }
}

/// One tile's operands: `mr` rows of `taps` input pointers (row-major), each addressing `4 * cg`
/// bytes (`cg` groups of 4 channels), and `nbs` panels of `panel` bytes of packed weights.
#[derive(Clone, Copy)]
struct TileOperands<'a> {
    ptrs: &'a [*const u8],
    mr: usize,
    taps: usize,
    cg: usize,
    w: &'a [i8],
    panel: usize,
    nbs: usize,
}

/// Dispatches one tile to the path's micro-kernel. `sign`: on [`Path::Avx2`], the sign kernel
/// (weights without -128; it sums `(a - 128) * w`), else the split kernel.
///
/// # Safety
/// Every pointer in `tile.ptrs` must address `4 * cg` readable bytes; `path` must be available
/// on this CPU.
unsafe fn micro(
    path: Path,
    tile: TileOperands,
    narrow: bool,
    sign: bool,
    acc: &mut [i32; ACC_TILE],
) {
    let TileOperands {
        ptrs,
        mr,
        taps,
        cg,
        w,
        panel,
        nbs,
    } = tile;
    debug_assert!(mr <= MR_MAX && ptrs.len() >= taps * mr && w.len() >= nbs * panel);
    match path {
        #[cfg(target_arch = "x86_64")]
        Path::Avx512Vnni => unsafe {
            if narrow {
                x86::avx512_n8::<8>(ptrs.as_ptr(), taps, cg, w.as_ptr(), acc.as_mut_ptr())
            } else if nbs == 2 {
                x86::avx512::<8, 2>(ptrs.as_ptr(), taps, cg, w.as_ptr(), panel, acc.as_mut_ptr())
            } else {
                x86::avx512::<8, 1>(ptrs.as_ptr(), taps, cg, w.as_ptr(), panel, acc.as_mut_ptr())
            }
        },
        #[cfg(target_arch = "x86_64")]
        Path::AvxVnni => unsafe {
            x86::avxvnni::<6>(ptrs.as_ptr(), taps, cg, w.as_ptr(), acc.as_mut_ptr())
        },
        #[cfg(target_arch = "x86_64")]
        Path::Avx2 => unsafe {
            if sign && narrow {
                x86::avx2_sign_n8::<4>(ptrs.as_ptr(), taps, cg, w.as_ptr(), acc.as_mut_ptr())
            } else if sign {
                x86::avx2_sign::<4>(ptrs.as_ptr(), taps, cg, w.as_ptr(), acc.as_mut_ptr())
            } else {
                x86::avx2::<4>(ptrs.as_ptr(), taps, cg, w.as_ptr(), acc.as_mut_ptr())
            }
        },
        _ => scalar_micro(tile, acc),
    }
}

/// The portable micro-kernel, for the scalar path.
fn scalar_micro(tile: TileOperands, acc: &mut [i32; ACC_TILE]) {
    let TileOperands { ptrs, w, .. } = tile;
    let (taps, cg) = (tile.taps, tile.cg);
    for r in 0..tile.mr {
        for nb in 0..tile.nbs {
            let mut a32 = [0i32; 16];
            for t in 0..taps {
                // SAFETY: the caller guarantees each pointer addresses 4 * cg bytes.
                let a = unsafe { std::slice::from_raw_parts(ptrs[r * taps + t], 4 * cg) };
                let wt = &w[nb * tile.panel + t * cg * 64..][..cg * 64];
                for g in 0..cg {
                    let a4 = &a[g * 4..g * 4 + 4];
                    let w64 = &wt[g * 64..g * 64 + 64];
                    for j in 0..16 {
                        let mut s = 0i32;
                        for q in 0..4 {
                            s += a4[q] as i32 * w64[j * 4 + q] as i32;
                        }
                        a32[j] += s;
                    }
                }
            }
            acc[r * ACC_LD + nb * 16..r * ACC_LD + nb * 16 + 16].copy_from_slice(&a32);
        }
    }
}

#[cfg(target_arch = "x86_64")]
mod x86 {
    //! The tile micro-kernels: one body ([`tile`]), generic over the instruction set's
    //! u8 x i8 dot product ([`Dot`]), instantiated once per instruction set by a thin
    //! `#[target_feature]` wrapper, so that the trait's `#[inline(always)]` intrinsics inline
    //! into code compiled for that set.
    use std::arch::x86_64::*;

    /// One instruction set's u8 x i8 dot product into i32 lanes: `dot(acc, a, w)` adds to each
    /// i32 lane the sum of the 4 products of `a`'s 4 activation bytes (the same in every lane)
    /// with the lane's 4 weight bytes.
    trait Dot {
        type V: Copy;
        /// The broadcast activation as the dot product wants it.
        type A: Copy;
        /// i32 lanes of a vector.
        const LANES: usize;
        unsafe fn zero() -> Self::V;
        unsafe fn load(p: *const i8) -> Self::V;
        unsafe fn store(p: *mut i32, v: Self::V);
        unsafe fn prepare(a4: i32) -> Self::A;
        unsafe fn dot(acc: Self::V, a: Self::A, w: Self::V) -> Self::V;
    }

    /// The tile: `MR` rows x `NV` vectors of [`Dot::LANES`] columns, vector `v` of a group's
    /// weights at byte `woff[v]` from the group's start, its accumulators stored at column
    /// `v * LANES` of rows 32 apart.
    ///
    /// # Safety
    /// See [`super::micro`]; the CPU has `D`'s instructions (the caller is compiled for them).
    #[inline(always)]
    unsafe fn tile<D: Dot, const MR: usize, const NV: usize>(
        ptrs: *const *const u8,
        taps: usize,
        cg: usize,
        w: *const i8,
        woff: [usize; NV],
        acc_out: *mut i32,
    ) {
        unsafe {
            let mut acc = [[D::zero(); NV]; MR];
            for t in 0..taps {
                let mut p = [std::ptr::null::<u8>(); MR];
                for (r, pr) in p.iter_mut().enumerate() {
                    *pr = *ptrs.add(r * taps + t);
                }
                let wt = w.add(t * cg * 64);
                for g in 0..cg {
                    let wv = woff.map(|o| D::load(wt.add(g * 64 + o)));
                    for r in 0..MR {
                        let a = D::prepare((p[r].add(g * 4) as *const i32).read_unaligned());
                        for v in 0..NV {
                            acc[r][v] = D::dot(acc[r][v], a, wv[v]);
                        }
                    }
                }
            }
            for (r, row) in acc.iter().enumerate() {
                for (v, x) in row.iter().enumerate() {
                    D::store(acc_out.add(r * 32 + v * D::LANES), *x);
                }
            }
        }
    }

    /// AVX-512 VNNI, zmm: 16 columns a vector.
    struct Vnni512;
    /// AVX-512 VNNI on ymm (AVX-512VL): 8 columns a vector.
    struct Vnni512Ymm;
    /// AVX-VNNI (VEX, 256-bit): 8 columns a vector.
    struct AvxVnni;
    /// AVX2, `vpmaddubsw` made exact by moving the activation to the signed range and the sign
    /// onto the weights (see the module doc): `vpmaddubsw(|a - 128|, sign(w, a - 128))`, pairs
    /// at most 2 x 128 x 127 = 32512, widened by `vpmaddwd` by 1. Sums `(a - 128) * w`; no
    /// weight may be -128.
    struct Avx2Sign;
    /// AVX2, `vpmaddubsw` made exact by splitting each activation byte into its low 7 bits and
    /// its top bit (see the module doc).
    struct Avx2Split;

    /// The types, loads, stores and zero of a register `$v` of `$lanes` i32 columns (each
    /// the one intrinsic named), the broadcast activation of type `$a`.
    macro_rules! vector_io {
        ($v:ty, $a:ty, $lanes:literal, $zero:ident, $load:ident, $store:ident) => {
            type V = $v;
            type A = $a;
            const LANES: usize = $lanes;
            #[inline(always)]
            unsafe fn zero() -> $v {
                unsafe { $zero() }
            }
            #[inline(always)]
            unsafe fn load(p: *const i8) -> $v {
                unsafe { $load(p as *const $v) }
            }
            #[inline(always)]
            unsafe fn store(p: *mut i32, v: $v) {
                unsafe { $store(p as *mut $v, v) }
            }
        };
    }

    /// The ymm types, loads, stores and zero of the 8-column instruction sets, the broadcast
    /// activation of type `$a`.
    macro_rules! ymm_io {
        ($a:ty) => {
            vector_io!(
                __m256i,
                $a,
                8,
                _mm256_setzero_si256,
                _mm256_loadu_si256,
                _mm256_storeu_si256
            );
        };
    }

    /// The instruction sets with a native u8 x i8 dot product instruction `$dot` on `$v`
    /// (activations broadcast by `$splat`), their loads and stores given by `$io`.
    macro_rules! native_dot {
        ($isa:ty, $v:ty, $splat:ident, $dot:ident, { $($io:tt)* }) => {
            impl Dot for $isa {
                $($io)*
                #[inline(always)]
                unsafe fn prepare(a4: i32) -> $v {
                    unsafe { $splat(a4) }
                }
                #[inline(always)]
                unsafe fn dot(acc: $v, a: $v, w: $v) -> $v {
                    unsafe { $dot(acc, a, w) }
                }
            }
        };
    }

    native_dot!(Vnni512, __m512i, _mm512_set1_epi32, _mm512_dpbusd_epi32, {
        vector_io!(
            __m512i,
            __m512i,
            16,
            _mm512_setzero_si512,
            _mm512_loadu_si512,
            _mm512_storeu_si512
        );
    });
    native_dot!(
        Vnni512Ymm,
        __m256i,
        _mm256_set1_epi32,
        _mm256_dpbusd_epi32,
        {
            ymm_io!(__m256i);
        }
    );
    native_dot!(
        AvxVnni,
        __m256i,
        _mm256_set1_epi32,
        _mm256_dpbusd_avx_epi32,
        {
            ymm_io!(__m256i);
        }
    );

    impl Dot for Avx2Sign {
        // The activation: `a - 128` as i8 (the top bit flipped) and its magnitude 0..=128 as u8.
        ymm_io!((__m256i, __m256i));
        #[inline(always)]
        unsafe fn prepare(a4: i32) -> (__m256i, __m256i) {
            unsafe {
                let s = _mm256_xor_si256(_mm256_set1_epi32(a4), _mm256_set1_epi8(0x80u8 as i8));
                (s, _mm256_abs_epi8(s))
            }
        }
        #[inline(always)]
        unsafe fn dot(acc: __m256i, (s, u): (__m256i, __m256i), w: __m256i) -> __m256i {
            unsafe {
                let pr = _mm256_maddubs_epi16(u, _mm256_sign_epi8(w, s));
                _mm256_add_epi32(acc, _mm256_madd_epi16(pr, _mm256_set1_epi16(1)))
            }
        }
    }

    impl Dot for Avx2Split {
        // The activation: the low 7 bits and the top bit of each activation byte.
        ymm_io!((__m256i, __m256i));
        #[inline(always)]
        unsafe fn prepare(a4: i32) -> (__m256i, __m256i) {
            unsafe {
                let a = _mm256_set1_epi32(a4);
                (
                    _mm256_and_si256(a, _mm256_set1_epi8(0x7f)),
                    _mm256_and_si256(a, _mm256_set1_epi8(0x80u8 as i8)),
                )
            }
        }
        #[inline(always)]
        unsafe fn dot(acc: __m256i, (lo, hi): (__m256i, __m256i), w: __m256i) -> __m256i {
            unsafe {
                let ones = _mm256_set1_epi16(1);
                let pl = _mm256_madd_epi16(_mm256_maddubs_epi16(lo, w), ones);
                let ph = _mm256_madd_epi16(_mm256_maddubs_epi16(hi, w), ones);
                _mm256_add_epi32(acc, _mm256_add_epi32(pl, ph))
            }
        }
    }

    /// AVX-512 VNNI: `MR` rows x `NB` blocks of 16 channels (the second block's weights one
    /// `panel` further).
    ///
    /// # Safety
    /// See [`super::micro`]; needs avx512f, avx512bw, avx512vnni.
    #[target_feature(enable = "avx512f,avx512bw,avx512vnni")]
    pub unsafe fn avx512<const MR: usize, const NB: usize>(
        ptrs: *const *const u8,
        taps: usize,
        cg: usize,
        w: *const i8,
        panel: usize,
        acc_out: *mut i32,
    ) {
        let woff = std::array::from_fn(|v| v * panel);
        unsafe { tile::<Vnni512, MR, NB>(ptrs, taps, cg, w, woff, acc_out) }
    }

    /// The `#[target_feature]` instantiations of [`tile`] with a fixed weight layout: `MR` rows
    /// x `NV` vectors, the group's vectors at the byte offsets given.
    macro_rules! instantiate {
        ($(#[$doc:meta])* $name:ident, $features:literal, $dot:ty, $nv:literal, $woff:expr) => {
            $(#[$doc])*
            ///
            /// # Safety
            /// See [`super::micro`]; the CPU has the instructions enabled here.
            #[target_feature(enable = $features)]
            pub unsafe fn $name<const MR: usize>(
                ptrs: *const *const u8,
                taps: usize,
                cg: usize,
                w: *const i8,
                acc_out: *mut i32,
            ) {
                unsafe { tile::<$dot, MR, $nv>(ptrs, taps, cg, w, $woff, acc_out) }
            }
        };
    }

    instantiate!(
        /// AVX-512 VNNI on ymm for at most 8 output channels: `MR` rows x 8 columns, the first
        /// half of each packed 16-column group.
        avx512_n8, "avx512f,avx512bw,avx512vl,avx512vnni", Vnni512Ymm, 1, [0]
    );
    instantiate!(
        /// AVX-VNNI: `MR` rows x 16 channels (two ymm per row).
        avxvnni, "avx2,avxvnni", AvxVnni, 2, [0, 32]
    );
    instantiate!(
        /// AVX2, the sign form ([`Avx2Sign`]; no weight may be -128): `MR` rows x 16 channels.
        avx2_sign, "avx2", Avx2Sign, 2, [0, 32]
    );
    instantiate!(
        /// [`avx2_sign`] for at most 8 output channels: `MR` rows x 8 columns (one ymm per row,
        /// the first half of each packed 16-column group), half the work of the 16-column tile
        /// there.
        avx2_sign_n8, "avx2", Avx2Sign, 1, [0]
    );
    instantiate!(
        /// AVX2, the split form ([`Avx2Split`]): `MR` rows x 16 channels.
        avx2, "avx2", Avx2Split, 2, [0, 32]
    );
}
