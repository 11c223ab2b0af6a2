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
    if !path.is_available() {
        return Err(format!(
            "kernel path {} not available on this CPU",
            path.name()
        ));
    }
    if w.cout != shape.cout || w.cin != shape.cin || w.kernel != shape.kernel {
        return Err(format!(
            "packed weights ({} -> {}, {:?}) do not fit {shape:?}",
            w.cin, w.cout, w.kernel
        ));
    }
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
                // SAFETY: every pointer in `ptrs` addresses `cin_pad` readable bytes (input or zrow),
                // `wp` holds `nbs` panels, `acc` holds mr x 32 values; the path is available.
                unsafe {
                    micro(
                        self.path, &ptrs, mr, taps, cg, wp, panel, nbs, narrow, sign, &mut acc,
                    );
                }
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

/// Dispatches one tile to the path's micro-kernel. `sign`: on [`Path::Avx2`], the sign kernel
/// (weights without -128; it sums `(a - 128) * w`), else the split kernel.
///
/// # Safety
/// Pointers in `ptrs` (`mr * taps`, row-major) must each address `4 * cg` readable bytes; `w` must hold
/// `nbs` panels of `panel` bytes; `path` must be available on this CPU.
#[allow(clippy::too_many_arguments)]
unsafe fn micro(
    path: Path,
    ptrs: &[*const u8],
    mr: usize,
    taps: usize,
    cg: usize,
    w: &[i8],
    panel: usize,
    nbs: usize,
    narrow: bool,
    sign: bool,
    acc: &mut [i32; ACC_TILE],
) {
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
        _ => scalar_micro(ptrs, mr, taps, cg, w, panel, nbs, acc),
    }
}

#[allow(clippy::too_many_arguments)]
fn scalar_micro(
    ptrs: &[*const u8],
    mr: usize,
    taps: usize,
    cg: usize,
    w: &[i8],
    panel: usize,
    nbs: usize,
    acc: &mut [i32; ACC_TILE],
) {
    for r in 0..mr {
        for nb in 0..nbs {
            let mut a32 = [0i32; 16];
            for t in 0..taps {
                // SAFETY: the caller guarantees each pointer addresses 4 * cg bytes.
                let a = unsafe { std::slice::from_raw_parts(ptrs[r * taps + t], 4 * cg) };
                let wt = &w[nb * panel + t * cg * 64..][..cg * 64];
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
    use std::arch::x86_64::*;

    /// AVX-512 VNNI: `MR` rows x `NB` blocks of 16 channels, accumulators in zmm registers.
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
        unsafe {
            let mut acc = [[_mm512_setzero_si512(); NB]; MR];
            for t in 0..taps {
                let mut p = [std::ptr::null::<u8>(); MR];
                for (r, pr) in p.iter_mut().enumerate() {
                    *pr = *ptrs.add(r * taps + t);
                }
                let wt = w.add(t * cg * 64);
                for g in 0..cg {
                    let w0 = _mm512_loadu_si512(wt.add(g * 64) as *const __m512i);
                    let w1 = if NB == 2 {
                        _mm512_loadu_si512(wt.add(panel + g * 64) as *const __m512i)
                    } else {
                        w0
                    };
                    for r in 0..MR {
                        let a = _mm512_set1_epi32((p[r].add(g * 4) as *const i32).read_unaligned());
                        acc[r][0] = _mm512_dpbusd_epi32(acc[r][0], a, w0);
                        if NB == 2 {
                            acc[r][1] = _mm512_dpbusd_epi32(acc[r][1], a, w1);
                        }
                    }
                }
            }
            for (r, row) in acc.iter().enumerate() {
                for (j, v) in row.iter().enumerate() {
                    _mm512_storeu_si512(acc_out.add(r * 32 + j * 16) as *mut __m512i, *v);
                }
            }
        }
    }

    /// AVX-512 VNNI on ymm (AVX-512VL) for at most 8 output channels: `MR` rows x 8 columns, the
    /// first half of each packed 16-column group.
    ///
    /// # Safety
    /// See [`super::micro`]; needs avx512f, avx512vl, avx512vnni.
    #[target_feature(enable = "avx512f,avx512bw,avx512vl,avx512vnni")]
    pub unsafe fn avx512_n8<const MR: usize>(
        ptrs: *const *const u8,
        taps: usize,
        cg: usize,
        w: *const i8,
        acc_out: *mut i32,
    ) {
        unsafe {
            let mut acc = [_mm256_setzero_si256(); MR];
            for t in 0..taps {
                let mut p = [std::ptr::null::<u8>(); MR];
                for (r, pr) in p.iter_mut().enumerate() {
                    *pr = *ptrs.add(r * taps + t);
                }
                let wt = w.add(t * cg * 64);
                for g in 0..cg {
                    let w0 = _mm256_loadu_si256(wt.add(g * 64) as *const __m256i);
                    for r in 0..MR {
                        let a = _mm256_set1_epi32((p[r].add(g * 4) as *const i32).read_unaligned());
                        acc[r] = _mm256_dpbusd_epi32(acc[r], a, w0);
                    }
                }
            }
            for (r, v) in acc.iter().enumerate() {
                _mm256_storeu_si256(acc_out.add(r * 32) as *mut __m256i, *v);
            }
        }
    }

    /// AVX-VNNI (VEX, 256-bit): `MR` rows x 16 channels (two ymm per row).
    ///
    /// # Safety
    /// See [`super::micro`]; needs avx2, avxvnni.
    #[target_feature(enable = "avx2,avxvnni")]
    pub unsafe fn avxvnni<const MR: usize>(
        ptrs: *const *const u8,
        taps: usize,
        cg: usize,
        w: *const i8,
        acc_out: *mut i32,
    ) {
        unsafe {
            let mut acc = [[_mm256_setzero_si256(); 2]; MR];
            for t in 0..taps {
                let mut p = [std::ptr::null::<u8>(); MR];
                for (r, pr) in p.iter_mut().enumerate() {
                    *pr = *ptrs.add(r * taps + t);
                }
                let wt = w.add(t * cg * 64);
                for g in 0..cg {
                    let w0 = _mm256_loadu_si256(wt.add(g * 64) as *const __m256i);
                    let w1 = _mm256_loadu_si256(wt.add(g * 64 + 32) as *const __m256i);
                    for r in 0..MR {
                        let a = _mm256_set1_epi32((p[r].add(g * 4) as *const i32).read_unaligned());
                        acc[r][0] = _mm256_dpbusd_avx_epi32(acc[r][0], a, w0);
                        acc[r][1] = _mm256_dpbusd_avx_epi32(acc[r][1], a, w1);
                    }
                }
            }
            for (r, row) in acc.iter().enumerate() {
                for (j, v) in row.iter().enumerate() {
                    _mm256_storeu_si256(acc_out.add(r * 32 + j * 8) as *mut __m256i, *v);
                }
            }
        }
    }

    /// AVX2 with `vpmaddubsw` made exact by moving the activation to the signed range and the
    /// sign onto the weights (see the module doc): `vpmaddubsw(|a - 128|, sign(w, a - 128))`,
    /// pairs at most 2 x 128 x 127 = 32512, widened by `vpmaddwd` by 1. Sums `(a - 128) * w`.
    /// `MR` rows x 16 channels.
    ///
    /// # Safety
    /// See [`super::micro`]; needs avx2; no weight may be -128.
    #[target_feature(enable = "avx2")]
    pub unsafe fn avx2_sign<const MR: usize>(
        ptrs: *const *const u8,
        taps: usize,
        cg: usize,
        w: *const i8,
        acc_out: *mut i32,
    ) {
        unsafe {
            let flip = _mm256_set1_epi8(0x80u8 as i8);
            let ones = _mm256_set1_epi16(1);
            let mut acc = [[_mm256_setzero_si256(); 2]; MR];
            for t in 0..taps {
                let mut p = [std::ptr::null::<u8>(); MR];
                for (r, pr) in p.iter_mut().enumerate() {
                    *pr = *ptrs.add(r * taps + t);
                }
                let wt = w.add(t * cg * 64);
                for g in 0..cg {
                    let w0 = _mm256_loadu_si256(wt.add(g * 64) as *const __m256i);
                    let w1 = _mm256_loadu_si256(wt.add(g * 64 + 32) as *const __m256i);
                    for r in 0..MR {
                        let a = _mm256_set1_epi32((p[r].add(g * 4) as *const i32).read_unaligned());
                        // a - 128 as i8 (the top bit flipped), and its magnitude 0..=128 as u8.
                        let s = _mm256_xor_si256(a, flip);
                        let u = _mm256_abs_epi8(s);
                        for (h, wv) in [w0, w1].into_iter().enumerate() {
                            let pr = _mm256_maddubs_epi16(u, _mm256_sign_epi8(wv, s));
                            acc[r][h] = _mm256_add_epi32(acc[r][h], _mm256_madd_epi16(pr, ones));
                        }
                    }
                }
            }
            for (r, row) in acc.iter().enumerate() {
                for (j, v) in row.iter().enumerate() {
                    _mm256_storeu_si256(acc_out.add(r * 32 + j * 8) as *mut __m256i, *v);
                }
            }
        }
    }

    /// [`avx2_sign`] for at most 8 output channels: `MR` rows x 8 columns (one ymm per row, the
    /// first half of each packed 16-column group), half the work of the 16-column tile there.
    ///
    /// # Safety
    /// See [`super::micro`]; needs avx2; no weight may be -128.
    #[target_feature(enable = "avx2")]
    pub unsafe fn avx2_sign_n8<const MR: usize>(
        ptrs: *const *const u8,
        taps: usize,
        cg: usize,
        w: *const i8,
        acc_out: *mut i32,
    ) {
        unsafe {
            let flip = _mm256_set1_epi8(0x80u8 as i8);
            let ones = _mm256_set1_epi16(1);
            let mut acc = [_mm256_setzero_si256(); MR];
            for t in 0..taps {
                let mut p = [std::ptr::null::<u8>(); MR];
                for (r, pr) in p.iter_mut().enumerate() {
                    *pr = *ptrs.add(r * taps + t);
                }
                let wt = w.add(t * cg * 64);
                for g in 0..cg {
                    let w0 = _mm256_loadu_si256(wt.add(g * 64) as *const __m256i);
                    for r in 0..MR {
                        let a = _mm256_set1_epi32((p[r].add(g * 4) as *const i32).read_unaligned());
                        let s = _mm256_xor_si256(a, flip);
                        let pr = _mm256_maddubs_epi16(_mm256_abs_epi8(s), _mm256_sign_epi8(w0, s));
                        acc[r] = _mm256_add_epi32(acc[r], _mm256_madd_epi16(pr, ones));
                    }
                }
            }
            for (r, v) in acc.iter().enumerate() {
                _mm256_storeu_si256(acc_out.add(r * 32) as *mut __m256i, *v);
            }
        }
    }

    /// AVX2 with `vpmaddubsw` made exact by splitting each activation byte into its low 7 bits
    /// and its top bit (see the module doc): `MR` rows x 16 channels.
    ///
    /// # Safety
    /// See [`super::micro`]; needs avx2.
    #[target_feature(enable = "avx2")]
    pub unsafe fn avx2<const MR: usize>(
        ptrs: *const *const u8,
        taps: usize,
        cg: usize,
        w: *const i8,
        acc_out: *mut i32,
    ) {
        unsafe {
            let lo_mask = _mm256_set1_epi8(0x7f);
            let hi_mask = _mm256_set1_epi8(0x80u8 as i8);
            let ones = _mm256_set1_epi16(1);
            let mut acc = [[_mm256_setzero_si256(); 2]; MR];
            for t in 0..taps {
                let mut p = [std::ptr::null::<u8>(); MR];
                for (r, pr) in p.iter_mut().enumerate() {
                    *pr = *ptrs.add(r * taps + t);
                }
                let wt = w.add(t * cg * 64);
                for g in 0..cg {
                    let w0 = _mm256_loadu_si256(wt.add(g * 64) as *const __m256i);
                    let w1 = _mm256_loadu_si256(wt.add(g * 64 + 32) as *const __m256i);
                    for r in 0..MR {
                        let a = _mm256_set1_epi32((p[r].add(g * 4) as *const i32).read_unaligned());
                        let lo = _mm256_and_si256(a, lo_mask);
                        let hi = _mm256_and_si256(a, hi_mask);
                        for (h, wv) in [w0, w1].into_iter().enumerate() {
                            let pl = _mm256_maddubs_epi16(lo, wv);
                            let ph = _mm256_maddubs_epi16(hi, wv);
                            let s = _mm256_add_epi32(
                                _mm256_madd_epi16(pl, ones),
                                _mm256_madd_epi16(ph, ones),
                            );
                            acc[r][h] = _mm256_add_epi32(acc[r][h], s);
                        }
                    }
                }
            }
            for (r, row) in acc.iter().enumerate() {
                for (j, v) in row.iter().enumerate() {
                    _mm256_storeu_si256(acc_out.add(r * 32 + j * 8) as *mut __m256i, *v);
                }
            }
        }
    }
}
