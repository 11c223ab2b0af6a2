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
    #[cfg(target_arch = "x86_64")]
    let simd = avx512 && Path::Avx512Rows.is_available();
    #[cfg(not(target_arch = "x86_64"))]
    let _ = avx512;
    let fill = |b: usize, z: usize, y: usize, row: &mut [u8]| {
        // One input row of every channel, as u8, then interleaved into `row`.
        let mut tmp = vec![0u8; cp * iw];
        let off = (z * ih + y) * iw;
        for s in srcs.iter().filter(|s| s.b == b) {
            for k in 0..s.c {
                let dst = &mut tmp[(s.c0 + k) * iw..(s.c0 + k + 1) * iw];
                match s.data {
                    SrcData::F32(d) => {
                        let src = &d[k * plane + off..][..iw];
                        #[cfg(target_arch = "x86_64")]
                        if simd {
                            // SAFETY: AVX-512 available; equal lengths.
                            unsafe { x86rows::quantize_plain(dst, src, s.mul, s.add) };
                            continue;
                        }
                        for (q, v) in dst.iter_mut().zip(src) {
                            *q = (v * s.mul + s.add).clamp(0.0, 255.0) as u8;
                        }
                    }
                    SrcData::U8 {
                        data: u,
                        cp: scp,
                        zp: szp,
                    } => {
                        let src = &u[off * scp..(off + iw) * scp];
                        let z0 = szp as f32;
                        #[cfg(target_arch = "x86_64")]
                        if simd {
                            // SAFETY: AVX-512 available; src holds iw pixels of scp bytes.
                            unsafe {
                                x86rows::requantize_channel(dst, src, scp, k, z0, s.mul, s.add)
                            };
                            continue;
                        }
                        for (q, px) in dst.iter_mut().zip(src.chunks_exact(scp)) {
                            let v = px[k] as f32 - z0;
                            *q = (v * s.mul + s.add).clamp(0.0, 255.0) as u8;
                        }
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
                        let mut acc = vec![0f32; iw];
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
                        #[cfg(target_arch = "x86_64")]
                        if simd {
                            // SAFETY: AVX-512 available; equal lengths.
                            unsafe { x86rows::quantize_plain(dst, &acc, s.mul, s.add) };
                            continue;
                        }
                        for (q, v) in dst.iter_mut().zip(&acc) {
                            *q = (v * s.mul + s.add).clamp(0.0, 255.0) as u8;
                        }
                    }
                }
            }
        }
        #[cfg(target_arch = "x86_64")]
        if simd {
            // SAFETY: AVX-512 available; tmp is cp x iw, row iw x cp.
            unsafe { x86rows::interleave(row, &tmp, cp, iw) };
            return;
        }
        for ci in 0..cp {
            for px in 0..iw {
                row[px * cp + ci] = tmp[ci * iw + px];
            }
        }
    };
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
    #[cfg(target_arch = "x86_64")]
    let avx512 = avx512 && Path::Avx512Rows.is_available();
    #[cfg(not(target_arch = "x86_64"))]
    let _ = avx512;
    let inv = 1.0 / scale;
    let zpf = zp as f32 + 0.5;
    let plane = id * ih * iw;
    let fill = |b: usize, z: usize, y: usize, row: &mut [u8]| {
        let src = |ci: usize| &x[(b * c + ci) * plane + (z * ih + y) * iw..][..iw];
        #[cfg(target_arch = "x86_64")]
        if avx512 {
            // SAFETY: AVX-512 available; `row` holds iw * cp bytes.
            unsafe { x86rows::quantize_row(row, cp, c, &src, inv, zpf) };
            return;
        }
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
