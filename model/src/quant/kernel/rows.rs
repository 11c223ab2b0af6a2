//! The row kernels ([`Path::Avx512Rows`], [`Path::Avx2Rows`]): the zero-point-padded input
//! (built, quantised or assembled from parts on the worker threads), the rayon threading by
//! chunks of output rows, the AVX-512 VNNI micro-kernels, and the fused epilogue of both paths
//! (AVX-512, and the 16-lane AVX2 form [`x86rows::Epi::lanes16`]); the AVX2 micro-kernels are in
//! `rows_avx2`.

use super::*;

// ---------------------------------------------------------------------------------------------
// Row kernels ([`Path::Avx512Rows`]): AVX-512 VNNI over a zero-point-padded copy of the input,
// output pixels packed into the 16 lanes when there are fewer than 16 output channels, and a
// vectorised epilogue fused into the kernel.

/// Output lanes per pixel of the row kernels: one 16-lane vector holds `16 / cb` pixels.
pub fn row_cb(cout: usize) -> usize {
    match cout {
        1 => 1,
        2..=4 => 4,
        5..=8 => 8,
        _ => 16,
    }
}

/// Whether `path` runs `shape` with weights `w` by the row kernels (else by its tile
/// fallback): a row path, a shape they cover, and for [`Path::Avx2Rows`] no -128 weight.
pub fn uses_rows(path: Path, shape: &ConvShape, w: &PackedWeights) -> bool {
    match path {
        Path::Avx512Rows => rows_supported(shape),
        Path::Avx2Rows => rows_supported(shape) && !w.has_min,
        _ => false,
    }
}

/// Whether the row kernels cover `shape` (else a row path runs it on its tiles).
pub fn rows_supported(shape: &ConvShape) -> bool {
    if shape.validate().is_err() {
        return false;
    }
    let cp = shape.cin_pad();
    let cb = row_cb(shape.cout);
    let step = shape.stride[2] * cp;
    match cb {
        // The P pixels' bytes of one tap must lie in one 64-byte load.
        4 | 8 => (16 / cb - 1) * step + cp <= 64,
        _ => true,
    }
}

/// Residual operand of the fused epilogue.
#[derive(Clone, Copy)]
pub(crate) enum RowRes<'a> {
    None,
    /// u8 channels-last `[m][round_up4(cout)]`, real = scale * (q - zp).
    U8 {
        data: &'a [u8],
        scale: f32,
        zp: u8,
    },
    /// f32 channels-first `[b][cout][s]`.
    F32(&'a [f32]),
}

/// Destination of the fused epilogue.
#[derive(Clone, Copy)]
pub(crate) enum RowOut {
    /// The corrected i32 accumulators, dense `[m][cout]` (tests, benches; no epilogue).
    I32(SyncPtr<i32>),
    /// u8 channels-last `[m][round_up4(cout)]`, q = clamp(v / scale + zp + 0.5) truncated.
    U8 {
        ptr: SyncPtr<u8>,
        scale: f32,
        zp: u8,
    },
    /// f32 channels-first `[b][cout][s]`.
    F32(SyncPtr<f32>),
    /// f32 channels-last `[m][cl_stride(cout)]`: the lanes' own order, so every store is one
    /// contiguous (masked) vector, where channels-first scatters (slow on AMD's AVX-512 and
    /// scalar on AVX2). The batch-statistics norm reads it (`crate::quant::ops`).
    F32Cl(SyncPtr<f32>),
}

/// Stride in f32 values between the positions of [`RowOut::F32Cl`]: the stored channels of the
/// u8 output (`round_up4(cout)`), or 1 for a single channel (16 pixels a vector).
pub(crate) fn cl_stride(cout: usize) -> usize {
    if cout == 1 { 1 } else { round_up4(cout) }
}

/// The epilogue of the row kernels: `post(act(acc * mult[n] + bias[n]) + residual)`, where an
/// activation is the slope applied to negative values (`Some(0.0)` = ReLU, `None` = identity).
pub(crate) struct RowEpi<'a> {
    pub mult: &'a [f32],
    pub bias: &'a [f32],
    pub act: Option<f32>,
    pub post: Option<f32>,
    pub residual: RowRes<'a>,
    pub out: RowOut,
    /// Output positions per batch item (`od * oh * ow`).
    pub spatial: usize,
}

/// Input of [`conv_rows`].
#[derive(Clone, Copy)]
pub(crate) enum RowInput<'a> {
    /// u8 channels-last `N D H W cin_pad`.
    U8(&'a [u8]),
    /// f32 channels-first `N C D H W`, quantised (scale, the call's zero point) while padding.
    F32 { data: &'a [f32], scale: f32 },
    /// Assembled from parts (batch items / channel ranges) while quantising and padding: no
    /// concatenated tensor is made. Every (batch item, channel) must be covered once.
    Parts(&'a [Src<'a>]),
}

/// Values of one [`Src`].
#[derive(Clone, Copy)]
pub(crate) enum SrcData<'a> {
    /// f32 channels-first `(c, D, H, W)` of one batch item.
    F32(&'a [f32]),
    /// u8 channels-last `(D, H, W, cp)` of one batch item, value = q - zp.
    U8 { data: &'a [u8], cp: usize, zp: u8 },
    /// The group-wise correlation volume of left / right f32 features `(C, H, W)` of one batch
    /// item, computed here (as `crate::ops::gwc_volume`): channel `g`, depth `d`:
    /// `mean over the channels c of group g of left[c, y, x] * right[c, y, x - d]`, 0 for
    /// `x < d`. The conv's depth is the number of levels.
    Gwc {
        left: &'a [f32],
        right: &'a [f32],
        channels: usize,
    },
}

/// Channels `c0..c0 + c` of batch item `b` of a conv input: `q = clamp(x * mul + add)`
/// truncated, `x` the f32 value (or u8 minus its zero point); `mul`, `add` include the target
/// quantisation (`add` its zero point + 0.5).
#[derive(Clone, Copy)]
pub(crate) struct Src<'a> {
    pub b: usize,
    pub c0: usize,
    pub c: usize,
    pub data: SrcData<'a>,
    pub mul: f32,
    pub add: f32,
}

/// Whether a one-channel layer runs with its input channels in the lanes (`tile_lanes` of the
/// AVX-512 rows, `CHANNEL_LANES` of the AVX2 rows): stride 1 along the row, and pixels of 16 or
/// more channel bytes that tile a load of `vector_bytes` (64 for AVX-512, 32 for AVX2), so that
/// one plain load holds whole consecutive pixels. Otherwise such a layer gathers one dword of
/// every pixel per channel group, which on the 16-channel 3-D output layer cost more than its
/// f32 form.
pub(super) fn channels_in_lanes(shape: &ConvShape, vector_bytes: usize) -> bool {
    let cp = shape.cin_pad();
    shape.cout == 1
        && shape.stride[2] == 1
        && (16..=vector_bytes).contains(&cp)
        && vector_bytes.is_multiple_of(cp)
}

/// Weights of the row kernels: for `cout <= 8`, `[taps][cin_pad/4][16 lanes][4]` with lane
/// `p * cb + j` holding output channel `j` (replicated over the packed pixels `p`); with
/// `lanes` ([`channels_in_lanes`]) `[taps][64]`, byte `b` the weight of input channel
/// `b % cin_pad` (the tap's weights repeated for every pixel of a 64-byte load); for 16+
/// channels the tile packing itself.
fn row_weights(w: &PackedWeights, lanes: bool) -> Vec<i8> {
    let cb = row_cb(w.cout);
    if cb == 16 {
        return Vec::new();
    }
    let (taps, cg) = (w.taps(), w.groups());
    if lanes {
        let cp = cg * 4;
        let mut r = vec![0i8; taps * 64];
        for t in 0..taps {
            for b in 0..64 {
                let ch = b % cp;
                // Channel 0's weights sit in lane 0 of the tile packing.
                r[t * 64 + b] = w.data[(t * cg + ch / 4) * 64 + ch % 4];
            }
        }
        return r;
    }
    let mut r = vec![0i8; taps * cg * 64];
    for tg in 0..taps * cg {
        for lane in 0..16 {
            let j = lane % cb;
            r[tg * 64 + lane * 4..tg * 64 + lane * 4 + 4]
                .copy_from_slice(&w.data[tg * 64 + j * 4..tg * 64 + j * 4 + 4]);
        }
    }
    r
}

/// What the row kernels of one call read, on every thread: the shape, the padded input and its
/// zero point, the weights (tile packing `w`, row packing `rw` of [`row_weights`]) and the
/// epilogue.
pub(super) struct RowCall<'a> {
    pub(super) shape: &'a ConvShape,
    pub(super) p: PadGeom,
    pub(super) zp: u8,
    pub(super) w: &'a PackedWeights,
    pub(super) rw: &'a [i8],
    pub(super) epi: &'a RowEpi<'a>,
}

/// The row-kernel convolution of a u8 channels-last input (unpadded; `N D H W cin_pad`):
/// runs the fused epilogue `epi` on every output vector. Needs `path` available and
/// [`uses_rows`].
pub(crate) fn conv_rows(
    path: Path,
    shape: &ConvShape,
    input: RowInput,
    zp: u8,
    w: &PackedWeights,
    threads: usize,
    epi: &RowEpi,
) -> Result<(), String> {
    shape.validate()?;
    path.check_available()?;
    if !uses_rows(path, shape, w) {
        return Err(format!(
            "row kernels of path {} do not support {shape:?}",
            path.name()
        ));
    }
    w.check_fits(shape)?;
    let m = shape.m();
    let cout = shape.cout;
    let cp_out = round_up4(cout);
    match epi.residual {
        RowRes::U8 { data, .. } if data.len() != m * cp_out => {
            return Err("residual size differs from output".into());
        }
        RowRes::F32(d) if d.len() != m * cout => {
            return Err("residual size differs from output".into());
        }
        _ => {}
    }
    if !matches!(epi.out, RowOut::I32(_)) && (epi.mult.len() != cout || epi.bias.len() != cout) {
        return Err("epilogue: mult/bias length differs from cout".into());
    }
    if epi.spatial * shape.batch != m {
        return Err("epilogue: spatial size differs from the output".into());
    }
    // The padded fill's AVX-512 helpers follow the path, so that a forced AVX2 path measures
    // AVX2 code only.
    let avx512 = path == Path::Avx512Rows;
    let rw = row_weights(w, channels_in_lanes(shape, if avx512 { 64 } else { 32 }));
    let o = shape.output();
    let rows = shape.batch * o[0] * o[1];
    #[cfg(target_arch = "x86_64")]
    let conv = |g: PadGeom, r0: usize, r1: usize| {
        let call = RowCall {
            shape,
            p: g,
            zp,
            w,
            rw: &rw,
            epi,
        };
        // SAFETY: the path is available (checked above); the padded buffer is filled (first
        // phase) and has the slack the tiles over-read; outputs are written at disjoint
        // positions per row; the AVX2 rows only run without -128 weights (uses_rows).
        unsafe {
            if path == Path::Avx512Rows {
                x86rows::run_rows(&call, r0, r1)
            } else {
                super::rows_avx2::run_rows(&call, r0, r1)
            }
        }
    };
    #[cfg(not(target_arch = "x86_64"))]
    let conv = |_: PadGeom, _: usize, _: usize| {};
    let then: Then = Some((rows, &conv));
    let _padded = match input {
        RowInput::U8(input) => {
            if input.len() != shape.input_len() {
                return Err(format!(
                    "input has {} bytes, {shape:?} needs {}",
                    input.len(),
                    shape.input_len()
                ));
            }
            pad_input(shape, input, zp, threads, then)
        }
        RowInput::F32 { data, scale } => {
            if data.len() * shape.cin_pad() != shape.input_len() * shape.cin {
                return Err(format!(
                    "input has {} values, {shape:?} needs {}",
                    data.len(),
                    shape.input_len() / shape.cin_pad() * shape.cin
                ));
            }
            quantize_padded(shape, data, scale, zp, threads, then, avx512)
        }
        RowInput::Parts(srcs) => fill_padded(shape, srcs, zp, threads, then, avx512)?,
    };
    #[cfg(target_arch = "x86_64")]
    {
        Ok(())
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        let _ = (padded, rw, threads, epi);
        Err("row kernels need x86-64".into())
    }
}

#[cfg(target_arch = "x86_64")]
pub(super) mod x86rows {
    use super::*;
    use std::arch::x86_64::*;

    /// The mask of the first `n` of 16 lanes (all 16 for `n >= 16`): the tail of a row.
    #[inline(always)]
    const fn first_lanes(n: usize) -> u16 {
        if n >= 16 {
            0xffff
        } else {
            ((1u32 << n) - 1) as u16
        }
    }

    /// `d` with the bytes of `v` (one per dword lane, each 0..=255) at byte `q` of each dword:
    /// four channels packed into one dword a pixel.
    ///
    /// # Safety
    /// AVX-512 F available.
    #[inline]
    #[target_feature(enable = "avx512f,avx512bw,avx512vl")]
    unsafe fn with_byte(d: __m512i, v: __m512i, q: usize) -> __m512i {
        _mm512_or_si512(d, _mm512_sll_epi32(v, _mm_cvtsi32_si128(q as i32 * 8)))
    }

    /// The pixel dwords `d` (lanes `k`) stored `cp` bytes apart from `base`: one masked store
    /// where the pixels are contiguous (`cp == 4`), a scatter by `idx` (lane l -> l * cp / 4
    /// dwords) otherwise.
    ///
    /// # Safety
    /// AVX-512 F available; every lane of `k` lies inside the buffer at `base`.
    #[inline]
    #[target_feature(enable = "avx512f,avx512bw,avx512vl")]
    unsafe fn store_pixel_dwords(base: *mut u8, cp: usize, k: u16, idx: __m512i, d: __m512i) {
        unsafe {
            if cp == 4 {
                _mm512_mask_storeu_epi32(base as *mut i32, k, d);
            } else {
                _mm512_mask_i32scatter_epi32::<4>(base as *mut i32, k, idx, d);
            }
        }
    }

    /// `dst[i] = clamp(v[i] * mul + add, 0, 255)` truncated, 16 values at a time: `value(i, k)`
    /// gives the values `v[i..]` in lanes `k` (the lanes inside `dst`).
    ///
    /// # Safety
    /// AVX-512 F/BW/VL available.
    #[inline(always)]
    unsafe fn quantize_lanes(
        dst: &mut [u8],
        mul: f32,
        add: f32,
        mut value: impl FnMut(usize, u16) -> __m512,
    ) {
        unsafe {
            let (vm, va) = (_mm512_set1_ps(mul), _mm512_set1_ps(add));
            let (zero, top) = (_mm512_setzero_ps(), _mm512_set1_ps(255.0));
            let n = dst.len();
            let mut i = 0;
            while i < n {
                let c = (n - i).min(16);
                let k = first_lanes(c);
                let v = value(i, k);
                let t = _mm512_add_ps(_mm512_mul_ps(v, vm), va);
                let t = _mm512_min_ps(_mm512_max_ps(t, zero), top);
                let q = _mm512_cvtepi32_epi8(_mm512_cvttps_epi32(t));
                _mm_mask_storeu_epi8(dst.as_mut_ptr().add(i) as *mut i8, k, q);
                i += 16;
            }
        }
    }

    /// A channels-last row of `w` pixels of `cp` bytes, 16 pixels at a time: `group(x0, k, g)`
    /// gives the pixel dwords (channels `4g..4g + 4`) of the pixels `x0..` in lanes `k`, stored
    /// by [`store_pixel_dwords`].
    ///
    /// # Safety
    /// AVX-512 F available; `row.len() == w * cp`, `cp % 4 == 0`.
    #[inline(always)]
    unsafe fn pixel_dword_row(
        row: &mut [u8],
        cp: usize,
        w: usize,
        mut group: impl FnMut(usize, u16, usize) -> __m512i,
    ) {
        unsafe {
            let idx: [i32; 16] = std::array::from_fn(|l| (l * cp / 4) as i32);
            let idx = _mm512_loadu_si512(idx.as_ptr() as *const __m512i);
            let mut x0 = 0;
            while x0 < w {
                let n = (w - x0).min(16);
                let k = first_lanes(n);
                for g in 0..cp / 4 {
                    let d = group(x0, k, g);
                    store_pixel_dwords(row.as_mut_ptr().add(x0 * cp + g * 4), cp, k, idx, d);
                }
                x0 += 16;
            }
        }
    }

    /// Lane-replicated per-block epilogue constants.
    pub(in crate::quant::kernel) struct Lanes {
        zpw: Vec<[i32; 16]>,
        mult: Vec<[f32; 16]>,
        bias: Vec<[f32; 16]>,
        /// Lanes whose channel is < cout (per block).
        chmask: Vec<u16>,
        /// Lanes whose channel is < round_up4(cout) (per block).
        cpmask: Vec<u16>,
        /// Lane (p, j) -> (n0 + j) * S + p (channels-first f32 operands), per block.
        cf_idx: Vec<[i32; 16]>,
        /// Lane (p, j) -> p * cout + j (dense i32 output).
        i32_idx: [i32; 16],
        /// Lane p -> p * round_up4(cout) (one-channel u8 operands).
        u8_idx: [i32; 16],
        /// u8 output: 1 / scale and zp + 0.5.
        inv_out: f32,
        zpf_out: f32,
    }

    /// The epilogue constants; `zp_corr` is the zero point the accumulators are corrected with
    /// (`zp`, or `zp - 128` for the AVX2 sign kernel, which sums `(a - 128) * w`).
    pub(in crate::quant::kernel) fn lanes(w: &PackedWeights, zp_corr: i32, epi: &RowEpi) -> Lanes {
        let cb = row_cb(w.cout);
        let nblk = w.cout.div_ceil(16);
        let cp = round_up4(w.cout);
        let mut l = Lanes {
            zpw: vec![[0; 16]; nblk],
            mult: vec![[0.0; 16]; nblk],
            bias: vec![[0.0; 16]; nblk],
            chmask: vec![0; nblk],
            cpmask: vec![0; nblk],
            cf_idx: (0..nblk)
                .map(|b| {
                    std::array::from_fn(|lane| {
                        ((b * 16 + lane % cb) * epi.spatial + lane / cb) as i32
                    })
                })
                .collect(),
            i32_idx: std::array::from_fn(|lane| ((lane / cb) * w.cout + lane % cb) as i32),
            u8_idx: std::array::from_fn(|lane| (lane * cp) as i32),
            inv_out: 1.0,
            zpf_out: 0.5,
        };
        if let RowOut::U8 { scale, zp, .. } = epi.out {
            l.inv_out = 1.0 / scale;
            l.zpf_out = zp as f32 + 0.5;
        }
        let has_epi = !matches!(epi.out, RowOut::I32(_));
        for b in 0..nblk {
            for lane in 0..16 {
                let n = b * 16 + lane % cb;
                if n < w.cout {
                    l.zpw[b][lane] = zp_corr * w.wsum[n];
                    if has_epi {
                        l.mult[b][lane] = epi.mult[n];
                        l.bias[b][lane] = epi.bias[n];
                    }
                    l.chmask[b] |= 1 << lane;
                }
                if n < cp {
                    l.cpmask[b] |= 1 << lane;
                }
            }
        }
        l
    }

    /// One row of [`super::quantize_padded`]: 16 pixels at a time, 4 channels packed into
    /// each dword, stored with a dword scatter (`cp` bytes per pixel).
    ///
    /// # Safety
    /// AVX-512 F/BW available; `row.len() == (r.src)(0).len() * r.cp`.
    #[target_feature(enable = "avx512f,avx512bw,avx512vl")]
    pub(crate) unsafe fn quantize_row(row: &mut [u8], r: &F32Row) {
        let (cp, c, inv, zpf) = (r.cp, r.c, r.inv, r.zpf);
        let w = row.len() / cp;
        let srcs: Vec<&[f32]> = (0..c).map(r.src).collect();
        unsafe {
            let vinv = _mm512_set1_ps(inv);
            let vzp = _mm512_set1_ps(zpf);
            let zero = _mm512_setzero_ps();
            let top = _mm512_set1_ps(255.0);
            pixel_dword_row(row, cp, w, |x0, k, g| {
                let mut d = _mm512_setzero_si512();
                for q in 0..4 {
                    let ci = g * 4 + q;
                    if ci >= c {
                        break;
                    }
                    let v = _mm512_maskz_loadu_ps(k, srcs[ci].as_ptr().add(x0));
                    let t = _mm512_add_ps(_mm512_mul_ps(v, vinv), vzp);
                    let t = _mm512_min_ps(_mm512_max_ps(t, zero), top);
                    // 0..=255: the four bytes do not overlap.
                    d = with_byte(d, _mm512_cvttps_epi32(t), q);
                }
                d
            });
        }
    }

    /// `dst[i] = clamp(src[i] * mul + add, 0, 255)` truncated.
    ///
    /// # Safety
    /// AVX-512 F/BW available; `dst.len() == src.len()`.
    #[target_feature(enable = "avx512f,avx512bw,avx512vl")]
    pub(crate) unsafe fn quantize_plain(dst: &mut [u8], src: &[f32], mul: f32, add: f32) {
        let n = dst.len().min(src.len());
        unsafe {
            quantize_lanes(&mut dst[..n], mul, add, |i, k| {
                _mm512_maskz_loadu_ps(k, src.as_ptr().add(i))
            });
        }
    }

    /// `dst[px] = clamp((src.data[px * src.cp + src.k] - src.z0) * mul + add)` truncated, 16
    /// pixels at a time (a dword gather, the byte shifted out).
    ///
    /// # Safety
    /// AVX-512 F/BW available; `src.data.len() == dst.len() * src.cp`, `src.k < src.cp`,
    /// `src.cp % 4 == 0`.
    #[target_feature(enable = "avx512f,avx512bw,avx512vl")]
    pub(crate) unsafe fn requantize_channel(dst: &mut [u8], src: U8Channel, mul: f32, add: f32) {
        let (scp, k, z0) = (src.cp, src.k, src.z0);
        let src = src.data;
        unsafe {
            let idx: [i32; 16] = std::array::from_fn(|l| (l * scp + (k & !3)) as i32);
            let idx = _mm512_loadu_si512(idx.as_ptr() as *const __m512i);
            let sh = _mm_cvtsi32_si128(8 * (k & 3) as i32);
            let ff = _mm512_set1_epi32(0xff);
            let vz = _mm512_set1_ps(z0);
            quantize_lanes(dst, mul, add, |i, km| {
                let g = _mm512_mask_i32gather_epi32::<1>(
                    _mm512_setzero_si512(),
                    km,
                    idx,
                    src.as_ptr().add(i * scp) as *const i32,
                );
                let b = _mm512_and_si512(_mm512_srl_epi32(g, sh), ff);
                _mm512_sub_ps(_mm512_cvtepi32_ps(b), vz)
            });
        }
    }

    /// `row[px * cp + ci] = tmp[ci * w + px]`, 16 pixels and 4 channels (a dword) at a time.
    ///
    /// # Safety
    /// AVX-512 F/BW available; `row.len() == tmp.len() == cp * w`, `cp % 4 == 0`.
    #[target_feature(enable = "avx512f,avx512bw,avx512vl")]
    pub(crate) unsafe fn interleave(row: &mut [u8], tmp: &[u8], cp: usize, w: usize) {
        debug_assert!(row.len() == cp * w && tmp.len() == cp * w);
        unsafe {
            pixel_dword_row(row, cp, w, |x0, k, g| {
                let mut d = _mm512_setzero_si512();
                for q in 0..4 {
                    let p = tmp.as_ptr().add((g * 4 + q) * w + x0);
                    let b = _mm_maskz_loadu_epi8(k, p as *const i8);
                    d = with_byte(d, _mm512_cvtepu8_epi32(b), q);
                }
                d
            });
        }
    }

    /// Byte offset in the padded input of output row `r` (row = (b, z, y)) at its first pixel's
    /// tap (0, 0, 0).
    #[inline(always)]
    pub(in crate::quant::kernel) fn row_offset(shape: &ConvShape, p: &PadGeom, r: usize) -> usize {
        let [od, oh, _] = shape.output();
        let (y, z, b) = (r % oh, (r / oh) % od, r / (oh * od));
        (((b * p.dp + z * shape.stride[0]) * p.hp + y * shape.stride[1]) * p.wp) * shape.cin_pad()
    }

    /// Byte offset of every tap (kernel order) from tap (0, 0, 0) in the padded input.
    pub(in crate::quant::kernel) fn tap_offsets(shape: &ConvShape, p: &PadGeom) -> Vec<isize> {
        let cp = shape.cin_pad();
        let [kd, kh, kw] = shape.kernel;
        let mut tap_off = Vec::with_capacity(kd * kh * kw);
        for td in 0..kd {
            for ty in 0..kh {
                for tx in 0..kw {
                    let o = ((td * shape.dilation[0] * p.hp + ty * shape.dilation[1]) * p.wp
                        + tx * shape.dilation[2])
                        * cp;
                    tap_off.push(o as isize);
                }
            }
        }
        tap_off
    }

    /// # Safety
    /// AVX-512 F/BW/VL/VNNI available; `c.p` made by the padded fill for `c.shape`; rows
    /// `r0..r1` of the output (row = (b, z, y)).
    #[target_feature(enable = "avx512f,avx512bw,avx512vl,avx512vnni")]
    pub(super) unsafe fn run_rows(c: &RowCall, r0: usize, r1: usize) {
        let (shape, p, w, rw, epi) = (c.shape, c.p, c.w, c.rw, c.epi);
        let [_, _, ow] = shape.output();
        let cp = shape.cin_pad();
        let cb = row_cb(shape.cout);
        let np = 16 / cb;
        let step = shape.stride[2] * cp;
        let cg = cp / 4;
        let tap_off = tap_offsets(shape, &p);
        let lanes = lanes(w, c.zp as i32, epi);
        let e = Epi::new(epi, &lanes, shape.cout, cb);
        let nblk = shape.cout.div_ceil(16);
        let panel = w.panel();
        let base = p.base.0 as *const u8;
        // Gather / permute indices.
        let lane_px: [i32; 16] = std::array::from_fn(|l| ((l / cb) * step / 4) as i32);
        let idx = unsafe { _mm512_loadu_si512(lane_px.as_ptr() as *const __m512i) };
        let gidx: [i32; 16] = std::array::from_fn(|l| (l * step) as i32);
        let gidx = unsafe { _mm512_loadu_si512(gidx.as_ptr() as *const __m512i) };
        // Bytes of one tap that the P pixels of a vector read (pixel-packed kernels).
        let span = (np - 1) * step + cp;
        let mode1 = if cg == 1 && step == 4 {
            0
        } else if step == 8 && cg <= 2 {
            1
        } else {
            2
        };
        const T: usize = 8;
        let lanes_mode = channels_in_lanes(shape, 64);
        // Pixels of a full tile: `T` vectors, or for the channel lanes 16 loads per tap.
        let big_px = if lanes_mode { 1024 / cp } else { T * np };
        for r in r0..r1 {
            let row_off = row_offset(shape, &p, r);
            let m_row = r * ow;
            let mut x0 = 0;
            while x0 < ow {
                let big = x0 + big_px <= ow;
                // SAFETY (all tiles): reads stay inside the padded buffer thanks to the slack.
                let a = unsafe { base.add(row_off + x0 * step) };
                unsafe {
                    match cb {
                        16 => {
                            let mut nb0 = 0;
                            while nb0 < nblk {
                                let wp = w.data.as_ptr().add(nb0 * panel);
                                // `$t` pixels of `$nb` blocks, `$nv` pixels of them stored.
                                macro_rules! blocks {
                                    ($t:expr, $nb:expr, $nv:expr) => {{
                                        let acc =
                                            tile16::<$t, $nb>(a, &tap_off, cg, step, wp, panel);
                                        e.store16::<$t, $nb>(&acc, m_row + x0, nb0, $nv);
                                        nb0 += $nb;
                                    }};
                                }
                                match (nblk - nb0 >= 2, big) {
                                    (true, true) => blocks!(T, 2, ow - x0),
                                    (true, false) => blocks!(1, 2, 1),
                                    (false, true) => blocks!(T, 1, ow - x0),
                                    (false, false) => blocks!(1, 1, 1),
                                }
                            }
                        }
                        1 if lanes_mode => {
                            let wv = rw.as_ptr();
                            macro_rules! lanes {
                                ($t:expr, $nv:expr) => {{
                                    let acc = tile_lanes::<$t, $nv>(a, &tap_off, wv);
                                    e.store_packed::<$t>(&acc, m_row + x0, ow - x0);
                                }};
                            }
                            // (cin_pad, full tile): `$t` vectors of 16 pixels from `$nv`
                            // loads per tap of 64 / cin_pad pixels each.
                            match (cp, big) {
                                (16, true) => lanes!(4, 16),
                                (16, false) => lanes!(1, 4),
                                (32, true) => lanes!(2, 16),
                                (32, false) => lanes!(1, 8),
                                _ => lanes!(1, 16),
                            }
                        }
                        _ => {
                            let wv = rw.as_ptr();
                            let vs = step * np;
                            macro_rules! one {
                                ($t:expr, $m:expr) => {
                                    tile1::<$t, $m>(a, &tap_off, cg, step, wv, gidx)
                                };
                            }
                            macro_rules! perm {
                                ($t:expr, $w:expr) => {
                                    tile_perm::<$t, $w>(a, &tap_off, cg, vs, wv, idx)
                                };
                            }
                            // `$t` vectors of pixel-packed lanes: one channel (`tile1` by its
                            // load form), or 4 / 8 channels (`tile_perm` by its load width).
                            macro_rules! packed {
                                ($t:expr) => {{
                                    let acc = match (cb, mode1, span) {
                                        (1, 0, _) => one!($t, 0),
                                        (1, 1, _) => one!($t, 1),
                                        (1, _, _) => one!($t, 2),
                                        (_, _, 0..=16) => perm!($t, 16),
                                        (_, _, 17..=32) => perm!($t, 32),
                                        _ => perm!($t, 64),
                                    };
                                    e.store_packed::<$t>(&acc, m_row + x0, ow - x0);
                                }};
                            }
                            if big { packed!(T) } else { packed!(1) }
                        }
                    }
                }
                x0 += if big { big_px } else { np };
            }
        }
    }

    /// 16 output channels per vector (`NB` blocks), one pixel per accumulator row: `T`
    /// consecutive pixels `step` bytes apart, activations broadcast 4 bytes at a time.
    #[inline]
    #[target_feature(enable = "avx512f,avx512bw,avx512vnni")]
    unsafe fn tile16<const T: usize, const NB: usize>(
        a: *const u8,
        tap_off: &[isize],
        cg: usize,
        step: usize,
        w: *const i8,
        panel: usize,
    ) -> [[__m512i; NB]; T] {
        unsafe {
            let mut acc = [[_mm512_setzero_si512(); NB]; T];
            for (t, &off) in tap_off.iter().enumerate() {
                let at = a.offset(off);
                let wt = w.add(t * cg * 64);
                for g in 0..cg {
                    let w0 = _mm512_loadu_si512(wt.add(g * 64) as *const __m512i);
                    let w1 = if NB == 2 {
                        _mm512_loadu_si512(wt.add(panel + g * 64) as *const __m512i)
                    } else {
                        w0
                    };
                    for (i, acc_i) in acc.iter_mut().enumerate() {
                        let v = (at.add(i * step + g * 4) as *const i32).read_unaligned();
                        let av = _mm512_set1_epi32(v);
                        acc_i[0] = _mm512_dpbusd_epi32(acc_i[0], av, w0);
                        if NB == 2 {
                            acc_i[1] = _mm512_dpbusd_epi32(acc_i[1], av, w1);
                        }
                    }
                }
            }
            acc
        }
    }

    /// The accumulation of the pixel-packed kernels ([`tile_perm`], [`tile1`]): over every tap
    /// and 4-channel group `g`, `acc[i] += dpbusd(act(i, at, g, ig), weights of (tap, g))`, `at`
    /// the tap's input, `ig` the index vector `ig0` plus `g` in every lane.
    ///
    /// # Safety
    /// AVX-512 F/BW/VNNI available; as the kernels that call it.
    #[inline(always)]
    unsafe fn packed_taps<const T: usize>(
        a: *const u8,
        tap_off: &[isize],
        cg: usize,
        w: *const i8,
        ig0: __m512i,
        act: impl Fn(usize, *const u8, usize, __m512i) -> __m512i,
    ) -> [__m512i; T] {
        unsafe {
            let mut acc = [_mm512_setzero_si512(); T];
            let one = _mm512_set1_epi32(1);
            for (t, &off) in tap_off.iter().enumerate() {
                let at = a.offset(off);
                let wt = w.add(t * cg * 64);
                let mut ig = ig0;
                for g in 0..cg {
                    let wv = _mm512_loadu_si512(wt.add(g * 64) as *const __m512i);
                    for (i, acc_i) in acc.iter_mut().enumerate() {
                        *acc_i = _mm512_dpbusd_epi32(*acc_i, act(i, at, g, ig), wv);
                    }
                    ig = _mm512_add_epi32(ig, one);
                }
            }
            acc
        }
    }

    /// 4 or 8 output channels: `16 / cb` pixels per vector, their bytes loaded at once and
    /// spread over the lanes by `vpermd` (`idx`: lane -> dword of its pixel's group 0).
    #[inline]
    #[target_feature(enable = "avx512f,avx512bw,avx512vnni")]
    unsafe fn tile_perm<const T: usize, const W: usize>(
        a: *const u8,
        tap_off: &[isize],
        cg: usize,
        vstep: usize,
        w: *const i8,
        idx: __m512i,
    ) -> [__m512i; T] {
        unsafe {
            packed_taps::<T>(a, tap_off, cg, w, idx, |i, at, _, ig| {
                // Only the first W bytes are indexed: a narrower load splits fewer lines.
                let p = at.add(i * vstep);
                let v = match W {
                    16 => _mm512_zextsi128_si512(_mm_loadu_si128(p as *const __m128i)),
                    32 => _mm512_zextsi256_si512(_mm256_loadu_si256(p as *const __m256i)),
                    _ => _mm512_loadu_si512(p as *const __m512i),
                };
                _mm512_permutexvar_epi32(ig, v)
            })
        }
    }

    /// One output channel: 16 pixels per vector, lane = pixel. MODE 0: 4-byte pixels (one
    /// load); 1: 8-byte steps (two loads and `vpermt2d`); 2: gather.
    #[inline]
    #[target_feature(enable = "avx512f,avx512bw,avx512vnni")]
    unsafe fn tile1<const T: usize, const MODE: usize>(
        a: *const u8,
        tap_off: &[isize],
        cg: usize,
        step: usize,
        w: *const i8,
        gidx: __m512i,
    ) -> [__m512i; T] {
        unsafe {
            let even: [i32; 16] = std::array::from_fn(|l| 2 * l as i32);
            let even = _mm512_loadu_si512(even.as_ptr() as *const __m512i);
            packed_taps::<T>(a, tap_off, cg, w, even, |i, at, g, ig| {
                let ai = at.add(i * 16 * step);
                match MODE {
                    0 => _mm512_loadu_si512(ai as *const __m512i),
                    1 => {
                        let lo = _mm512_loadu_si512(ai as *const __m512i);
                        let hi = _mm512_loadu_si512(ai.add(64) as *const __m512i);
                        _mm512_permutex2var_epi32(lo, ig, hi)
                    }
                    _ => _mm512_i32gather_epi32::<1>(gidx, ai.add(g * 4) as *const i32),
                }
            })
        }
    }

    /// One output channel of 16, 32 or 64 input channels at stride 1 ([`channels_in_lanes`]):
    /// the input channels in the lanes. At every tap, `NV` plain 64-byte loads hold `NV * 64 /
    /// cp` consecutive pixels whole; `vpdpbusd` with the tap's weights repeated per pixel
    /// (`w`: `[taps][64]`) leaves each pixel's sum spread over its `cp / 4` lanes. After the
    /// taps, pairwise sums of neighbouring lanes (`vpermt2d` of even and odd lanes of two
    /// vectors) halve the lanes per pixel until each of the `T` vectors holds 16 pixels, one
    /// lane each, in order. Exact: the same i32 sums in another order (wrapping addition is
    /// associative). `NV = T * cp / 4`.
    #[inline]
    #[target_feature(enable = "avx512f,avx512bw,avx512vnni")]
    unsafe fn tile_lanes<const T: usize, const NV: usize>(
        a: *const u8,
        tap_off: &[isize],
        w: *const i8,
    ) -> [__m512i; T] {
        unsafe {
            let mut acc = [_mm512_setzero_si512(); NV];
            for (t, &off) in tap_off.iter().enumerate() {
                let at = a.offset(off);
                let wv = _mm512_loadu_si512(w.add(t * 64) as *const __m512i);
                for (i, acc_i) in acc.iter_mut().enumerate() {
                    let v = _mm512_loadu_si512(at.add(i * 64) as *const __m512i);
                    *acc_i = _mm512_dpbusd_epi32(*acc_i, v, wv);
                }
            }
            let even: [i32; 16] = std::array::from_fn(|l| 2 * l as i32);
            let even = _mm512_loadu_si512(even.as_ptr() as *const __m512i);
            let odd = _mm512_add_epi32(even, _mm512_set1_epi32(1));
            let mut n = NV;
            while n > T {
                for i in 0..n / 2 {
                    let (x, y) = (acc[2 * i], acc[2 * i + 1]);
                    acc[i] = _mm512_add_epi32(
                        _mm512_permutex2var_epi32(x, even, y),
                        _mm512_permutex2var_epi32(x, odd, y),
                    );
                }
                n /= 2;
            }
            std::array::from_fn(|i| acc[i])
        }
    }

    /// The fused epilogue of one call: what to do with each vector of corrected accumulators.
    pub(in crate::quant::kernel) struct Epi<'a> {
        epi: &'a RowEpi<'a>,
        l: &'a Lanes,
        cout: usize,
        cb: usize,
    }

    impl<'a> Epi<'a> {
        pub(in crate::quant::kernel) fn new(
            epi: &'a RowEpi<'a>,
            l: &'a Lanes,
            cout: usize,
            cb: usize,
        ) -> Self {
            Self { epi, l, cout, cb }
        }

        /// [`Self::vec`] over 16 plain lanes (the AVX2 row kernels): the same operations in
        /// the same order, so bit-identical. Pixels `m..m + nv` (lane `p * cb + j`), block
        /// `blk`.
        ///
        /// # Safety
        /// As [`Self::vec`]: the pixels and channels addressed lie inside the output, the
        /// residual and the row written by this thread.
        #[inline]
        #[target_feature(enable = "avx2,fma")]
        pub(in crate::quant::kernel) unsafe fn lanes16(
            &self,
            acc: &[i32; 16],
            m: usize,
            blk: usize,
            nv: usize,
        ) {
            let (l, cb, e) = (self.l, self.cb, self.epi);
            let used = (nv * cb).min(16);
            // Every lane a real output channel (not 6 of 8, nor the tail of a 16-block).
            let full = used == 16 && l.chmask[blk] == 0xffff;
            if full && !matches!(e.out, RowOut::I32(_)) {
                // SAFETY: a full vector: all 16 lanes are output elements (see the caller).
                unsafe { self.full16(acc, m, blk) };
                return;
            }
            let chan = |lane: usize| l.chmask[blk] >> lane & 1 == 1;
            let n0 = blk * 16;
            let cp = round_up4(self.cout);
            let mut c = [0i32; 16];
            for lane in 0..16 {
                c[lane] = acc[lane].wrapping_sub(l.zpw[blk][lane]);
            }
            if let RowOut::I32(out) = e.out {
                for lane in (0..used).filter(|&k| chan(k)) {
                    // SAFETY: (pixel, channel) of the lane lies in the dense m x cout output.
                    unsafe {
                        *out.0
                            .add(m * self.cout + n0)
                            .offset(l.i32_idx[lane] as isize) = c[lane];
                    }
                }
                return;
            }
            let slope = |v: f32, s: Option<f32>| match s {
                Some(sl) if v < 0.0 => v * sl,
                _ => v,
            };
            let mut v = [0f32; 16];
            for lane in 0..16 {
                v[lane] = slope(
                    c[lane] as f32 * l.mult[blk][lane] + l.bias[blk][lane],
                    e.act,
                );
            }
            match e.residual {
                RowRes::None => {}
                RowRes::U8 { data, scale, zp } => {
                    for lane in 0..used {
                        // One channel: pixel `lane`'s byte 0; else the lane's byte of pixel m
                        // (with 16 channels, the channels below round_up4(cout)).
                        let r = if cb == 1 {
                            data[(m + lane) * cp]
                        } else if cb < 16 || l.cpmask[blk] >> lane & 1 == 1 {
                            data[m * cp + n0 + lane]
                        } else {
                            0
                        };
                        v[lane] += scale * (r as f32 - zp as f32);
                    }
                }
                RowRes::F32(data) => {
                    let (b, s) = (m / e.spatial, m % e.spatial);
                    let base = b * self.cout * e.spatial + s;
                    for lane in 0..used {
                        let r = if cb == 1 {
                            data[base + lane]
                        } else if chan(lane) {
                            data[base + l.cf_idx[blk][lane] as usize]
                        } else {
                            0.0
                        };
                        v[lane] += r;
                    }
                }
            }
            for x in v.iter_mut() {
                *x = slope(*x, e.post);
            }
            match e.out {
                RowOut::U8 { ptr, .. } => {
                    for (lane, x) in v.iter().enumerate().take(used) {
                        let t = x * l.inv_out + l.zpf_out;
                        // max / min as vmaxps / vminps: a NaN becomes 0.
                        let t = if t > 0.0 { t } else { 0.0 };
                        let t = if t < 255.0 { t } else { 255.0 };
                        let q = t as i32 as u8;
                        let at = if cb == 1 {
                            (m + lane) * cp
                        } else if cb < 16 || l.cpmask[blk] >> lane & 1 == 1 {
                            m * cp + n0 + lane
                        } else {
                            continue;
                        };
                        // SAFETY: the byte lies in the m x cp output, in this thread's row.
                        unsafe { *ptr.0.add(at) = q };
                    }
                }
                RowOut::F32(ptr) => {
                    let (b, s) = (m / e.spatial, m % e.spatial);
                    let base = b * self.cout * e.spatial + s;
                    for (lane, x) in v.iter().enumerate().take(used) {
                        let at = if cb == 1 {
                            base + lane
                        } else if chan(lane) {
                            base + l.cf_idx[blk][lane] as usize
                        } else {
                            continue;
                        };
                        // SAFETY: (b, channel, s + pixel) lies in the output.
                        unsafe { *ptr.0.add(at) = *x };
                    }
                }
                RowOut::F32Cl(ptr) => {
                    for (lane, x) in v.iter().enumerate().take(used) {
                        let at = if cb == 1 {
                            m + lane
                        } else if cb < 16 || l.cpmask[blk] >> lane & 1 == 1 {
                            m * cp + n0 + lane
                        } else {
                            continue;
                        };
                        // SAFETY: (pixel, channel) lies in the m x cl_stride output, this
                        // thread's row.
                        unsafe { *ptr.0.add(at) = *x };
                    }
                }
                RowOut::I32(_) => {}
            }
        }

        /// [`Self::lanes16`] for a vector whose 16 lanes are all output elements (16 pixels of
        /// one channel, 4 x 4, 2 x 8, or 16 channels below `cout`), in AVX2 + FMA intrinsics
        /// (no FMA is used: the products and sums round as in [`Self::vec`]).
        ///
        /// # Safety
        /// As [`Self::lanes16`], and all 16 lanes valid.
        #[inline]
        #[target_feature(enable = "avx2,fma")]
        unsafe fn full16(&self, acc: &[i32; 16], m: usize, blk: usize) {
            unsafe {
                let (l, cb, e) = (self.l, self.cb, self.epi);
                let n0 = blk * 16;
                let cp = round_up4(self.cout);
                let ld_i = |p: *const i32| _mm256_loadu_si256(p as *const __m256i);
                let zero = _mm256_setzero_ps();
                let slope = |v: __m256, s: Option<f32>| match s {
                    // v < 0 (ordered, as _CMP_LT_OQ): v * sl.
                    Some(sl) => {
                        let neg = _mm256_cmp_ps::<_CMP_LT_OQ>(v, zero);
                        _mm256_blendv_ps(v, _mm256_mul_ps(v, _mm256_set1_ps(sl)), neg)
                    }
                    None => v,
                };
                let mut v = [zero; 2];
                for (h, vh) in v.iter_mut().enumerate() {
                    let c = _mm256_sub_epi32(
                        ld_i(acc.as_ptr().add(8 * h)),
                        ld_i(l.zpw.get_unchecked(blk).as_ptr().add(8 * h)),
                    );
                    let x = _mm256_mul_ps(
                        _mm256_cvtepi32_ps(c),
                        _mm256_loadu_ps(l.mult.get_unchecked(blk).as_ptr().add(8 * h)),
                    );
                    let x = _mm256_add_ps(
                        x,
                        _mm256_loadu_ps(l.bias.get_unchecked(blk).as_ptr().add(8 * h)),
                    );
                    *vh = slope(x, e.act);
                }
                match e.residual {
                    RowRes::None => {}
                    RowRes::U8 { data, scale, zp } => {
                        let (vs, vz) = (_mm256_set1_ps(scale), _mm256_set1_ps(zp as f32));
                        for (h, vh) in v.iter_mut().enumerate() {
                            let r = if cb == 1 {
                                // Byte 0 of pixels m + 8h.. (4 bytes per pixel).
                                let d = ld_i(data.as_ptr().add((m + 8 * h) * cp) as *const i32);
                                _mm256_and_si256(d, _mm256_set1_epi32(0xff))
                            } else {
                                let p = data.as_ptr().add(m * cp + n0 + 8 * h);
                                _mm256_cvtepu8_epi32(_mm_loadl_epi64(p as *const __m128i))
                            };
                            let rf = _mm256_sub_ps(_mm256_cvtepi32_ps(r), vz);
                            *vh = _mm256_add_ps(*vh, _mm256_mul_ps(vs, rf));
                        }
                    }
                    RowRes::F32(data) => {
                        let (b, s) = (m / e.spatial, m % e.spatial);
                        let ptr = data.as_ptr().add(b * self.cout * e.spatial + s);
                        for (h, vh) in v.iter_mut().enumerate() {
                            let r = if cb == 1 {
                                _mm256_loadu_ps(ptr.add(8 * h))
                            } else {
                                let idx = ld_i(l.cf_idx.get_unchecked(blk).as_ptr().add(8 * h));
                                _mm256_i32gather_ps::<4>(ptr, idx)
                            };
                            *vh = _mm256_add_ps(*vh, r);
                        }
                    }
                }
                for vh in v.iter_mut() {
                    *vh = slope(*vh, e.post);
                }
                match e.out {
                    RowOut::U8 { ptr, .. } => {
                        let (vi, vz) = (_mm256_set1_ps(l.inv_out), _mm256_set1_ps(l.zpf_out));
                        let top = _mm256_set1_ps(255.0);
                        let q = v.map(|vh| {
                            let t = _mm256_add_ps(_mm256_mul_ps(vh, vi), vz);
                            // Operand order as vmaxps / vminps in Self::vec: a NaN becomes 0.
                            _mm256_cvttps_epi32(_mm256_min_ps(_mm256_max_ps(t, zero), top))
                        });
                        if cb == 1 {
                            // Read-modify-write of the dword holding each pixel's byte 0.
                            for (h, qh) in q.iter().enumerate() {
                                let at = ptr.0.add((m + 8 * h) * cp) as *mut __m256i;
                                let old = _mm256_loadu_si256(at);
                                let keep = _mm256_andnot_si256(_mm256_set1_epi32(0xff), old);
                                _mm256_storeu_si256(at, _mm256_or_si256(keep, *qh));
                            }
                        } else {
                            // 0..=255 in every lane: the packs do not saturate.
                            let w16 =
                                _mm256_permute4x64_epi64::<0xD8>(_mm256_packus_epi32(q[0], q[1]));
                            let bytes = _mm_packus_epi16(
                                _mm256_castsi256_si128(w16),
                                _mm256_extracti128_si256::<1>(w16),
                            );
                            _mm_storeu_si128(ptr.0.add(m * cp + n0) as *mut __m128i, bytes);
                        }
                    }
                    RowOut::F32(ptr) => {
                        let (b, s) = (m / e.spatial, m % e.spatial);
                        let base = ptr.0.add(b * self.cout * e.spatial + s);
                        if cb == 1 {
                            _mm256_storeu_ps(base, v[0]);
                            _mm256_storeu_ps(base.add(8), v[1]);
                        } else {
                            let mut x = [0f32; 16];
                            _mm256_storeu_ps(x.as_mut_ptr(), v[0]);
                            _mm256_storeu_ps(x.as_mut_ptr().add(8), v[1]);
                            for (lane, xv) in x.iter().enumerate() {
                                *base.offset(
                                    *l.cf_idx.get_unchecked(blk).get_unchecked(lane) as isize
                                ) = *xv;
                            }
                        }
                    }
                    RowOut::F32Cl(ptr) => {
                        // All 16 lanes are output elements: 16 pixels of one channel, or the
                        // pixels' channels side by side, as in the u8 layout.
                        let at = if cb == 1 {
                            ptr.0.add(m)
                        } else {
                            ptr.0.add(m * cp + n0)
                        };
                        _mm256_storeu_ps(at, v[0]);
                        _mm256_storeu_ps(at.add(8), v[1]);
                    }
                    RowOut::I32(_) => {}
                }
            }
        }

        /// Stores `T` vectors of 16 channels (pixels m0.., blocks nb0..nb0 + NB); `avail`
        /// pixels remain in the row (at least T).
        #[inline]
        #[target_feature(enable = "avx512f,avx512bw,avx512vl")]
        unsafe fn store16<const T: usize, const NB: usize>(
            &self,
            acc: &[[__m512i; NB]; T],
            m0: usize,
            nb0: usize,
            avail: usize,
        ) {
            debug_assert!(avail >= T);
            for (i, row) in acc.iter().enumerate() {
                for (k, v) in row.iter().enumerate() {
                    unsafe { self.vec(*v, m0 + i, nb0 + k, 1) };
                }
            }
        }

        /// Stores `T` vectors of `16 / cb` pixels each (pixels m0..), `avail` pixels left in
        /// the row.
        #[inline]
        #[target_feature(enable = "avx512f,avx512bw,avx512vl")]
        unsafe fn store_packed<const T: usize>(&self, acc: &[__m512i; T], m0: usize, avail: usize) {
            let np = 16 / self.cb;
            for (i, v) in acc.iter().enumerate() {
                let px = i * np;
                if px >= avail {
                    break;
                }
                unsafe { self.vec(*v, m0 + px, 0, np.min(avail - px)) };
            }
        }

        /// The epilogue of one vector: pixels `m..m + nv` (lane `p * cb + j`), block `blk`.
        #[inline]
        #[target_feature(enable = "avx512f,avx512bw,avx512vl")]
        unsafe fn vec(&self, acc: __m512i, m: usize, blk: usize, nv: usize) {
            unsafe {
                let l = self.l;
                let cb = self.cb;
                let pix = first_lanes(nv * cb);
                let zpw = _mm512_loadu_si512(l.zpw.get_unchecked(blk).as_ptr() as *const __m512i);
                let c = _mm512_sub_epi32(acc, zpw);
                let n0 = blk * 16;
                let e = self.epi;
                let cp = round_up4(self.cout);
                if let RowOut::I32(out) = e.out {
                    let k = pix & l.chmask[blk];
                    let dst = out.0.add(m * self.cout + n0);
                    if cb == 16 || cb == self.cout {
                        // Lane = offset: (p, j) -> p * cout + j with cout = cb, or j alone.
                        _mm512_mask_storeu_epi32(dst, k, c);
                    } else {
                        let idx = _mm512_loadu_si512(l.i32_idx.as_ptr() as *const __m512i);
                        _mm512_mask_i32scatter_epi32::<4>(dst as *mut _, k, idx, c);
                    }
                    return;
                }
                let mut v = _mm512_cvtepi32_ps(c);
                v = _mm512_mul_ps(v, _mm512_loadu_ps(l.mult.get_unchecked(blk).as_ptr()));
                v = _mm512_add_ps(v, _mm512_loadu_ps(l.bias.get_unchecked(blk).as_ptr()));
                let zero = _mm512_setzero_ps();
                if let Some(sl) = e.act {
                    let neg = _mm512_cmp_ps_mask::<_CMP_LT_OQ>(v, zero);
                    v = _mm512_mask_mul_ps(v, neg, v, _mm512_set1_ps(sl));
                }
                match e.residual {
                    RowRes::None => {}
                    RowRes::U8 { data, scale, zp } => {
                        let r = if cb == 1 {
                            let idx = _mm512_loadu_si512(l.u8_idx.as_ptr() as *const __m512i);
                            let g = _mm512_mask_i32gather_epi32::<1>(
                                _mm512_setzero_si512(),
                                pix,
                                idx,
                                data.as_ptr().add(m * cp) as *const i32,
                            );
                            _mm512_and_si512(g, _mm512_set1_epi32(0xff))
                        } else {
                            let k = if cb == 16 { l.cpmask[blk] } else { pix };
                            let bytes = _mm_maskz_loadu_epi8(
                                k,
                                data.as_ptr().add(m * cp + n0) as *const i8,
                            );
                            _mm512_cvtepu8_epi32(bytes)
                        };
                        let rf = _mm512_sub_ps(_mm512_cvtepi32_ps(r), _mm512_set1_ps(zp as f32));
                        v = _mm512_add_ps(v, _mm512_mul_ps(_mm512_set1_ps(scale), rf));
                    }
                    RowRes::F32(data) => {
                        let (b, s) = (m / e.spatial, m % e.spatial);
                        let ptr = data.as_ptr().add(b * self.cout * e.spatial + s);
                        let r = if cb == 1 {
                            _mm512_maskz_loadu_ps(pix, ptr)
                        } else {
                            let idx = _mm512_loadu_si512(l.cf_idx[blk].as_ptr() as *const __m512i);
                            // The block offset n0 is in the index.
                            _mm512_mask_i32gather_ps::<4>(zero, pix & l.chmask[blk], idx, ptr)
                        };
                        v = _mm512_add_ps(v, r);
                    }
                }
                if let Some(sl) = e.post {
                    let neg = _mm512_cmp_ps_mask::<_CMP_LT_OQ>(v, zero);
                    v = _mm512_mask_mul_ps(v, neg, v, _mm512_set1_ps(sl));
                }
                match e.out {
                    RowOut::U8 { ptr, .. } => {
                        let t = _mm512_add_ps(
                            _mm512_mul_ps(v, _mm512_set1_ps(l.inv_out)),
                            _mm512_set1_ps(l.zpf_out),
                        );
                        let t = _mm512_min_ps(_mm512_max_ps(t, zero), _mm512_set1_ps(255.0));
                        let q = _mm512_cvttps_epi32(t);
                        if cb == 1 {
                            let idx = _mm512_loadu_si512(l.u8_idx.as_ptr() as *const __m512i);
                            // Read-modify-write of the dword holding each pixel's byte 0.
                            let base = ptr.0.add(m * cp) as *mut i32;
                            let old = _mm512_mask_i32gather_epi32::<1>(
                                _mm512_setzero_si512(),
                                pix,
                                idx,
                                base as *const i32,
                            );
                            let new = _mm512_or_si512(
                                _mm512_andnot_si512(_mm512_set1_epi32(0xff), old),
                                q,
                            );
                            _mm512_mask_i32scatter_epi32::<1>(base, pix, idx, new);
                        } else {
                            let k = if cb == 16 { l.cpmask[blk] } else { pix };
                            let bytes = _mm512_cvtepi32_epi8(q);
                            _mm_mask_storeu_epi8(ptr.0.add(m * cp + n0) as *mut i8, k, bytes);
                        }
                    }
                    RowOut::F32(ptr) => {
                        let (b, s) = (m / e.spatial, m % e.spatial);
                        let base = ptr.0.add(b * self.cout * e.spatial + s);
                        if cb == 1 {
                            _mm512_mask_storeu_ps(base, pix, v);
                        } else {
                            let idx = _mm512_loadu_si512(l.cf_idx[blk].as_ptr() as *const __m512i);
                            _mm512_mask_i32scatter_ps::<4>(
                                base as *mut _,
                                pix & l.chmask[blk],
                                idx,
                                v,
                            );
                        }
                    }
                    RowOut::F32Cl(ptr) => {
                        if cb == 1 {
                            _mm512_mask_storeu_ps(ptr.0.add(m), pix, v);
                        } else {
                            let k = if cb == 16 { l.cpmask[blk] } else { pix };
                            _mm512_mask_storeu_ps(ptr.0.add(m * cp + n0), k, v);
                        }
                    }
                    RowOut::I32(_) => {}
                }
            }
        }
    }
}
