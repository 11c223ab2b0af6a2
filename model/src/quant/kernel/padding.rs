//! The zero-point-padded channels-last input of the row kernels: every tap of every output
//! pixel in bounds, built on the worker threads (copied, quantised from f32, or assembled from
//! several inputs), its buffer kept per thread between calls.

#[cfg(target_arch = "x86_64")]
use super::rows::x86rows;
use super::*;

/// Zero-point-padded channels-last copy of the input (`(D + 2pd) (H + 2ph) (W + 2pw)`), with
/// slack at the end for the over-reads of the last tile.
pub(super) struct Padded {
    pub(super) data: Vec<u8>,
}

/// Bytes a tile may read past the last row (128 pixels of the widest step, plus a vector).
pub(super) fn pad_slack(shape: &ConvShape) -> usize {
    128 * shape.stride[2] * shape.cin_pad() + 256
}

thread_local! {
    /// The buffer of the last [`Padded`] dropped on this thread.
    static PAD_CACHE: std::cell::RefCell<Vec<u8>> = const { std::cell::RefCell::new(Vec::new()) };
}

impl Drop for Padded {
    fn drop(&mut self) {
        let data = std::mem::take(&mut self.data);
        PAD_CACHE.with(|c| {
            let mut c = c.borrow_mut();
            if data.capacity() > c.capacity() {
                *c = data;
            }
        });
    }
}

/// Where the padded input lives, for the second phase of [`padded_rows`].
#[derive(Clone, Copy)]
pub(super) struct PadGeom {
    pub(super) base: SyncPtr<u8>,
    pub(super) hp: usize,
    pub(super) wp: usize,
    pub(super) dp: usize,
}

/// A second parallel phase after the padded fill: (rows, `f(geom, begin, end)`).
pub(super) type Then<'a> = Option<(usize, &'a (dyn Fn(PadGeom, usize, usize) + Sync))>;

/// Fills one input row: `(b, z, y, row)`.
pub(super) type RowFill<'a> = dyn Fn(usize, usize, usize, &mut [u8]) + Sync + 'a;

/// The f32 channels of one input row and their quantisation into its channels-last padded row
/// of `cp` bytes a pixel: channel `ci < c` is `src(ci)` (a value a pixel), quantised as
/// `clamp(v * inv + zpf)` truncated; channels `c..cp` hold 0.
#[derive(Clone, Copy)]
pub(super) struct F32Row<'a, 's> {
    pub(super) cp: usize,
    pub(super) c: usize,
    pub(super) src: &'a dyn Fn(usize) -> &'s [f32],
    pub(super) inv: f32,
    pub(super) zpf: f32,
}

/// Channel `k` of u8 pixels of `cp` bytes, as the values `data[px * cp + k] - z0`.
#[derive(Clone, Copy)]
pub(super) struct U8Channel<'a> {
    pub(super) data: &'a [u8],
    pub(super) cp: usize,
    pub(super) k: usize,
    pub(super) z0: f32,
}

/// A padded buffer filled with the zero point, and `f(b, z, y, row)` run for every input row
/// (its `W x cin_pad` bytes inside the padding), the rows split over `threads`.
pub(super) fn padded_rows(
    shape: &ConvShape,
    zp: u8,
    threads: usize,
    f: &RowFill,
    then: Then,
) -> Padded {
    let [id, ih, iw] = shape.input;
    let [pd, ph, pw] = shape.pad;
    let cp = shape.cin_pad();
    let (dp, hp, wp) = (id + 2 * pd, ih + 2 * ph, iw + 2 * pw);
    let len = shape.batch * dp * hp * wp * cp;
    // Reuse the last padded buffer of this thread (fresh large allocations cost page faults).
    let mut data = PAD_CACHE.with(|c| std::mem::take(&mut *c.borrow_mut()));
    // Only the padding is set here (the rows are all written by `f`): no memset of the whole
    // buffer when it is reused.
    let total = len + pad_slack(shape);
    if data.len() < total {
        data.resize(total, zp);
    } else {
        data.truncate(total);
    }
    data[len..].fill(zp);
    let (plane, prow) = (hp * wp * cp, wp * cp);
    for b in 0..shape.batch {
        for z in 0..dp {
            let p0 = (b * dp + z) * plane;
            if z < pd || z >= pd + id {
                data[p0..p0 + plane].fill(zp);
                continue;
            }
            for y in (0..ph).chain(ph + ih..hp) {
                data[p0 + y * prow..p0 + (y + 1) * prow].fill(zp);
            }
        }
    }
    let n = shape.batch * id * ih;
    let ptr = SyncPtr(data.as_mut_ptr());
    let geom = PadGeom {
        base: SyncPtr(data.as_mut_ptr()),
        hp,
        wp,
        dp,
    };
    let run = move |r0: usize, r1: usize| {
        let ptr = ptr;
        for r in r0..r1 {
            let (y, z, b) = (r % ih, (r / ih) % id, r / (ih * id));
            let start = ((b * dp + z + pd) * hp + y + ph) * wp * cp;
            // SAFETY: each padded row is a disjoint range inside `data`, which outlives the
            // threads.
            let full = unsafe { std::slice::from_raw_parts_mut(ptr.0.add(start), wp * cp) };
            let (left, rest) = full.split_at_mut(pw * cp);
            let (row, right) = rest.split_at_mut(iw * cp);
            left.fill(zp);
            right.fill(zp);
            f(b, z, y, row);
        }
    };
    match then {
        None => par_chunks(n, threads, &run),
        Some((nb, conv)) => {
            let conv = move |b: usize, e: usize| conv(geom, b, e);
            par_two(n, &run, nb, &conv, threads);
        }
    }
    Padded { data }
}

/// The padded u8 input of [`conv_rows`] from parts (see [`RowInput::Parts`]).
pub(super) fn fill_padded(
    shape: &ConvShape,
    srcs: &[Src],
    zp: u8,
    threads: usize,
    then: Then,
    avx512: bool,
) -> Result<Padded, String> {
    let [id, ih, iw] = shape.input;
    let cp = shape.cin_pad();
    let plane = id * ih * iw;
    let mut covered = vec![0u8; shape.batch * shape.cin];
    for s in srcs {
        let len_ok = match s.data {
            SrcData::F32(d) => d.len() == s.c * plane,
            SrcData::U8 { data, cp: scp, .. } => scp >= s.c && data.len() == plane * scp,
            SrcData::Gwc {
                left,
                right,
                channels,
            } => {
                let hw = ih * iw;
                s.c > 0
                    && channels % s.c == 0
                    && left.len() == channels * hw
                    && right.len() == channels * hw
            }
        };
        if s.b >= shape.batch || s.c0 + s.c > shape.cin || !len_ok {
            return Err("conv input part does not fit the convolution".into());
        }
        for ci in s.c0..s.c0 + s.c {
            covered[s.b * shape.cin + ci] += 1;
        }
    }
    if covered.iter().any(|&n| n != 1) {
        return Err("conv input parts do not cover every channel once".into());
    }
    let parts = PartsRow {
        srcs,
        ih,
        iw,
        plane,
        cp,
    };
    let isa = Isa::detect(avx512);
    let fill = |b: usize, z: usize, y: usize, row: &mut [u8]| isa.fill_parts(&parts, b, z, y, row);
    Ok(padded_rows(shape, zp, threads, &fill, then))
}

/// Quantises f32 channels-first `N C D H W` into the padded u8 channels-last layout of
/// [`pad_input`] in one pass: `q = clamp(v / scale + zp + 0.5)` truncated, as
/// `QParams::quantize`; the padding channels hold 0.
pub(super) fn quantize_padded(
    shape: &ConvShape,
    x: &[f32],
    scale: f32,
    zp: u8,
    threads: usize,
    then: Then,
    avx512: bool,
) -> Padded {
    let [id, ih, iw] = shape.input;
    let (c, cp) = (shape.cin, shape.cin_pad());
    let inv = 1.0 / scale;
    let zpf = zp as f32 + 0.5;
    let plane = id * ih * iw;
    let isa = Isa::detect(avx512);
    let fill = |b: usize, z: usize, y: usize, row: &mut [u8]| {
        let src = |ci: usize| &x[(b * c + ci) * plane + (z * ih + y) * iw..][..iw];
        let r = F32Row {
            cp,
            c,
            src: &src,
            inv,
            zpf,
        };
        isa.quantize_row(row, &r);
    };
    padded_rows(shape, zp, threads, &fill, then)
}

pub(super) fn pad_input(
    shape: &ConvShape,
    input: &[u8],
    zp: u8,
    threads: usize,
    then: Then,
) -> Padded {
    let [id, ih, iw] = shape.input;
    let row = iw * shape.cin_pad();
    let fill = |b: usize, z: usize, y: usize, dst: &mut [u8]| {
        let src = ((b * id + z) * ih + y) * row;
        dst.copy_from_slice(&input[src..src + row]);
    };
    padded_rows(shape, zp, threads, &fill, then)
}

/// The instruction set the padded fill's per-row work is compiled for: the AVX-512 intrinsics
/// (row path [`Path::Avx512Rows`]), or the portable loops of [`Portable`] compiled for AVX2 + FMA
/// (so that LLVM vectorises them 8 lanes wide) or for the baseline. Every instance computes the
/// same bytes (the operations and their order are the same; tested through the row kernels).
#[derive(Clone, Copy)]
enum Isa {
    #[cfg(target_arch = "x86_64")]
    Avx512,
    #[cfg(target_arch = "x86_64")]
    Avx2,
    Base,
}

impl Isa {
    /// AVX-512 if the row path is the AVX-512 one (and the CPU has it), else AVX2 if present.
    fn detect(avx512: bool) -> Isa {
        #[cfg(target_arch = "x86_64")]
        {
            if avx512 && Path::Avx512Rows.is_available() {
                return Isa::Avx512;
            }
            if std::arch::is_x86_feature_detected!("avx2")
                && std::arch::is_x86_feature_detected!("fma")
            {
                return Isa::Avx2;
            }
        }
        let _ = avx512;
        Isa::Base
    }

    fn fill_parts(self, p: &PartsRow, b: usize, z: usize, y: usize, row: &mut [u8]) {
        match self {
            // SAFETY: the instruction sets were detected in `detect`.
            #[cfg(target_arch = "x86_64")]
            Isa::Avx512 => unsafe { fill_parts_avx512(p, b, z, y, row) },
            #[cfg(target_arch = "x86_64")]
            Isa::Avx2 => unsafe { fill_parts_avx2(p, b, z, y, row) },
            // SAFETY: the portable operations need nothing.
            Isa::Base => unsafe { p.fill::<Portable>(b, z, y, row) },
        }
    }

    fn quantize_row(self, row: &mut [u8], r: &F32Row) {
        match self {
            // SAFETY: AVX-512 detected; `row` holds `(r.src)(0).len() * r.cp` bytes.
            #[cfg(target_arch = "x86_64")]
            Isa::Avx512 => unsafe { x86rows::quantize_row(row, r) },
            // SAFETY: AVX2 + FMA detected.
            #[cfg(target_arch = "x86_64")]
            Isa::Avx2 => unsafe { quantize_row_avx2(row, r) },
            Isa::Base => Portable::quantize_row(row, r),
        }
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512bw,avx512vl")]
unsafe fn fill_parts_avx512(p: &PartsRow, b: usize, z: usize, y: usize, row: &mut [u8]) {
    // SAFETY: AVX-512 F/BW/VL enabled here.
    unsafe { p.fill::<Avx512Ops>(b, z, y, row) }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn fill_parts_avx2(p: &PartsRow, b: usize, z: usize, y: usize, row: &mut [u8]) {
    // SAFETY: the portable operations need nothing; compiled here for AVX2 + FMA.
    unsafe { p.fill::<Portable>(b, z, y, row) }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn quantize_row_avx2(row: &mut [u8], r: &F32Row) {
    Portable::quantize_row(row, r)
}

/// The per-row operations of the padded fill.
trait RowOps {
    /// `dst[i] = clamp(src[i] * mul + add, 0, 255)` truncated.
    ///
    /// # Safety
    /// The instruction set of the implementation is available.
    unsafe fn quantize_plain(dst: &mut [u8], src: &[f32], mul: f32, add: f32);
    /// `dst[px] = clamp((src.data[px * src.cp + src.k] - src.z0) * mul + add)` truncated.
    ///
    /// # Safety
    /// As [`Self::quantize_plain`]; `src.data.len() == dst.len() * src.cp`, `src.k < src.cp`.
    unsafe fn requantize_channel(dst: &mut [u8], src: U8Channel, mul: f32, add: f32);
    /// `row[px * cp + ci] = tmp[ci * w + px]`.
    ///
    /// # Safety
    /// As [`Self::quantize_plain`]; `row.len() == tmp.len() == cp * w`, `cp % 4 == 0`.
    unsafe fn interleave(row: &mut [u8], tmp: &[u8], cp: usize, w: usize);
}

/// Plain loops: the definition of every operation, vectorised by LLVM where the caller is
/// compiled for AVX2.
struct Portable;

impl Portable {
    #[inline(always)]
    fn quantize_row(row: &mut [u8], r: &F32Row) {
        let (cp, c, src, inv, zpf) = (r.cp, r.c, r.src, r.inv, r.zpf);
        let iw = row.len() / cp;
        for ci in 0..cp {
            if ci >= c {
                for px in 0..iw {
                    row[px * cp + ci] = 0;
                }
                continue;
            }
            for (px, v) in src(ci).iter().enumerate() {
                row[px * cp + ci] = (v * inv + zpf).clamp(0.0, 255.0) as u8;
            }
        }
    }
}

impl RowOps for Portable {
    #[inline(always)]
    unsafe fn quantize_plain(dst: &mut [u8], src: &[f32], mul: f32, add: f32) {
        for (q, v) in dst.iter_mut().zip(src) {
            *q = (v * mul + add).clamp(0.0, 255.0) as u8;
        }
    }

    #[inline(always)]
    unsafe fn requantize_channel(dst: &mut [u8], src: U8Channel, mul: f32, add: f32) {
        for (q, px) in dst.iter_mut().zip(src.data.chunks_exact(src.cp)) {
            let v = px[src.k] as f32 - src.z0;
            *q = (v * mul + add).clamp(0.0, 255.0) as u8;
        }
    }

    #[inline(always)]
    unsafe fn interleave(row: &mut [u8], tmp: &[u8], cp: usize, w: usize) {
        if cp == 4 {
            // One dword per pixel, its four channels from the four planes.
            let (t0, rest) = tmp.split_at(w);
            let (t1, rest) = rest.split_at(w);
            let (t2, t3) = rest.split_at(w);
            for (px, d) in row.chunks_exact_mut(4).enumerate() {
                d.copy_from_slice(&[t0[px], t1[px], t2[px], t3[px]]);
            }
            return;
        }
        for ci in 0..cp {
            for px in 0..w {
                row[px * cp + ci] = tmp[ci * w + px];
            }
        }
    }
}

/// The AVX-512 intrinsics of the row kernels' module.
#[cfg(target_arch = "x86_64")]
struct Avx512Ops;

#[cfg(target_arch = "x86_64")]
impl RowOps for Avx512Ops {
    #[inline(always)]
    unsafe fn quantize_plain(dst: &mut [u8], src: &[f32], mul: f32, add: f32) {
        // SAFETY: AVX-512 available (the caller's contract); equal lengths.
        unsafe { x86rows::quantize_plain(dst, src, mul, add) }
    }

    #[inline(always)]
    unsafe fn requantize_channel(dst: &mut [u8], src: U8Channel, mul: f32, add: f32) {
        // SAFETY: as above; src holds dst.len() pixels of src.cp bytes.
        unsafe { x86rows::requantize_channel(dst, src, mul, add) }
    }

    #[inline(always)]
    unsafe fn interleave(row: &mut [u8], tmp: &[u8], cp: usize, w: usize) {
        // SAFETY: as above; tmp is cp x w, row w x cp.
        unsafe { x86rows::interleave(row, tmp, cp, w) }
    }
}

thread_local! {
    /// The row buffers of [`PartsRow::fill`] on this thread (one u8 row of every channel, one
    /// f32 row of a correlation group), kept between rows and calls: no allocation per row.
    static PARTS_SCRATCH: std::cell::RefCell<(Vec<u8>, Vec<f32>)> =
        const { std::cell::RefCell::new((Vec::new(), Vec::new())) };
}

/// One input row of [`fill_padded`]: every part's channels of row (b, z, y), as u8, then
/// interleaved into the channels-last padded row.
struct PartsRow<'a> {
    srcs: &'a [Src<'a>],
    ih: usize,
    iw: usize,
    plane: usize,
    cp: usize,
}

impl PartsRow<'_> {
    /// # Safety
    /// The instruction set of `O` is available.
    #[inline(always)]
    unsafe fn fill<O: RowOps>(&self, b: usize, z: usize, y: usize, row: &mut [u8]) {
        let (ih, iw, plane, cp) = (self.ih, self.iw, self.plane, self.cp);
        // This thread's row buffers, taken out of the thread-local (not borrowed in a closure,
        // which would not inherit the caller's target features) and put back at the end.
        let (mut tmp, mut acc) = PARTS_SCRATCH.with(|c| std::mem::take(&mut *c.borrow_mut()));
        tmp.clear();
        tmp.resize(cp * iw, 0);
        let off = (z * ih + y) * iw;
        for s in self.srcs.iter().filter(|s| s.b == b) {
            for k in 0..s.c {
                let dst = &mut tmp[(s.c0 + k) * iw..(s.c0 + k + 1) * iw];
                match s.data {
                    SrcData::F32(d) => {
                        let src = &d[k * plane + off..][..iw];
                        // SAFETY: the caller's contract; equal lengths.
                        unsafe { O::quantize_plain(dst, src, s.mul, s.add) };
                    }
                    SrcData::U8 {
                        data: u,
                        cp: scp,
                        zp: szp,
                    } => {
                        let src = U8Channel {
                            data: &u[off * scp..(off + iw) * scp],
                            cp: scp,
                            k,
                            z0: szp as f32,
                        };
                        // SAFETY: the caller's contract; src holds iw pixels of scp bytes.
                        unsafe { O::requantize_channel(dst, src, s.mul, s.add) };
                    }
                    SrcData::Gwc {
                        left,
                        right,
                        channels,
                    } => {
                        // Level d = z, group k; same order of operations as ops::gwc_volume.
                        let cg = channels / s.c;
                        let inv = 1.0 / cg as f32;
                        let (d, hw) = (z, ih * iw);
                        acc.clear();
                        acc.resize(iw, 0.0);
                        if d < iw {
                            for cc in k * cg..(k + 1) * cg {
                                let lr = &left[cc * hw + y * iw + d..cc * hw + (y + 1) * iw];
                                let rr = &right[cc * hw + y * iw..cc * hw + (y + 1) * iw - d];
                                for ((o, l), r) in acc[d..].iter_mut().zip(lr).zip(rr) {
                                    *o += *l * *r;
                                }
                            }
                        }
                        for v in acc.iter_mut() {
                            *v *= inv;
                        }
                        // SAFETY: the caller's contract; equal lengths.
                        unsafe { O::quantize_plain(dst, &acc, s.mul, s.add) };
                    }
                }
            }
        }
        // SAFETY: the caller's contract; tmp is cp x iw, row iw x cp.
        unsafe { O::interleave(row, &tmp, cp, iw) };
        PARTS_SCRATCH.with(|c| *c.borrow_mut() = (tmp, acc));
    }
}
