//! The batch norm by each frame's own statistics inside the int8 convolution
//! ([`crate::net::NormStats::Batch`], [`BatchStatsNorm`]): the statistics need the whole output
//! before any value can be normalised, so the convolution writes its f32 values (no bias, no
//! activation) to a scratch kept between calls; then the statistics; then one pass that
//! normalises, applies the activation, adds the residual, applies the post activation and
//! writes the layer's output (u8 channels-last for the next int8 layer, or f32 channels-first).
//!
//! The scratch is **channels-last**, `[position][cl_stride(c)]`, the order of the kernels' own
//! lanes and of the u8 output: the row kernels store each vector contiguously (channels-first
//! took a scatter per vector, slow on AMD's AVX-512 and scalar on AVX2), the statistics sum
//! whole vectors of channels, and the pass writes the u8 output with no transposition. The sums
//! run over fixed chunks of positions in a fixed order, so the result does not depend on the
//! kernel path or the number of threads (the pinned outputs check that).

use super::kernel::{SyncPtr, cl_stride, round_up4};
use super::ops::{BatchStatsNorm, Dest, OutKind, QParams, ResView, out_ptr};
use candle_core::{CpuStorage, Shape};
use rayon::prelude::*;

fn err(msg: impl Into<String>) -> candle_core::Error {
    candle_core::Error::Msg(msg.into())
}

/// Positions whose sums are taken together (in f32 lanes, 256 values a lane at most before
/// they go into f64), and the unit of the statistics' parallel split.
const STAT_CHUNK: usize = 8192;
/// Values per block of the normalisation pass (its stack scratch and affine pattern).
const PASS_VALUES: usize = 4096;

thread_local! {
    /// The f32 output of the last normalised convolution on this thread, kept for the next.
    static NORM_SCRATCH: std::cell::RefCell<Vec<f32>> = const { std::cell::RefCell::new(Vec::new()) };
}

/// The output of a convolution followed by `norm`: `conv` writes the `b x spatial` positions'
/// f32 values channels-last with stride [`cl_stride`]`(c)` at the pointer it is given (the
/// padding channels as 0); then the statistics, then the pass that writes `out`: into `dest`
/// when it is a buffer (then no storage is returned), else into a fresh one.
#[allow(clippy::too_many_arguments)]
pub(super) fn normalised(
    norm: &BatchStatsNorm,
    b: usize,
    c: usize,
    spatial: &[usize],
    residual: ResView,
    out: OutKind,
    dest: Dest,
    conv: impl FnOnce(*mut f32) -> candle_core::Result<()>,
) -> candle_core::Result<(Option<CpuStorage>, Shape)> {
    if norm.gamma.len() != c || norm.beta.len() != c {
        return Err(err(format!(
            "qconv batch norm: {c} channels, gamma has {}, beta {}",
            norm.gamma.len(),
            norm.beta.len()
        )));
    }
    let s: usize = spatial.iter().product();
    let ld = cl_stride(c);
    if ld > MAX_LANES {
        return Err(err(format!(
            "qconv batch norm: {c} channels, at most {MAX_LANES} supported"
        )));
    }
    let n = b * s * ld;
    NORM_SCRATCH.with(|scratch| {
        let mut y = scratch.borrow_mut();
        y.clear();
        y.reserve(n);
        conv(y.as_mut_ptr())?;
        // SAFETY: the convolution wrote all n values (padding channels included).
        unsafe { y.set_len(n) };
        let affine = cl_affine(&y, c, ld, &norm.gamma, &norm.beta, norm.eps);
        let pass = NormPass::new(norm, &affine, residual, c, s, ld);
        Ok(match out {
            OutKind::F32 => {
                let mut dims = vec![b, c];
                dims.extend_from_slice(spatial);
                let st = pass.to_f32_cf(&y, dest.f32()?)?.map(CpuStorage::F32);
                (st, Shape::from(dims))
            }
            OutKind::U8(q) => {
                let mut dims = vec![b];
                dims.extend_from_slice(spatial);
                dims.push(round_up4(c));
                let st = pass.to_u8(&y, q, dest.u8()?)?.map(CpuStorage::U8);
                (st, Shape::from(dims))
            }
            // No network asks for it: the convex upsampling's conv has no batch norm.
            OutKind::F32Cl => {
                return Err(err(
                    "qconv batch norm: no channels-last f32 output (ask for channels-first f32)",
                ));
            }
        })
    })
}

/// Per channel, the `(scale, shift)` of batch norm by the statistics of `y` (positions x `ld`
/// values, channels `0..c` real): `gamma / sqrt(var + eps)` and `beta - mean * scale`, the mean
/// and the biased variance over every position. Sums of `x - x0` (the channel's first value),
/// so that the variance suffers no cancellation, as [`crate::ops::norm::channel_affine`] does
/// for the f32 forward. Padding channels get `(0, 0)`.
fn cl_affine(
    y: &[f32],
    c: usize,
    ld: usize,
    gamma: &[f64],
    beta: &[f64],
    eps: f64,
) -> Vec<(f32, f32)> {
    let positions = y.len() / ld;
    if positions == 0 {
        return vec![(0.0, 0.0); ld];
    }
    // Lanes: a multiple of ld (64 when ld divides it), lane k holding channel k % ld.
    let lanes = if 64 % ld == 0 { 64 } else { ld };
    let shift: Vec<f32> = (0..lanes).map(|k| y[k % ld]).collect();
    // Each chunk's lane sums and squares side by side in one buffer (no allocation per chunk),
    // added up in chunk order.
    let mut partial = vec![0f64; y.len().div_ceil(STAT_CHUNK * ld) * 2 * lanes];
    y.par_chunks(STAT_CHUNK * ld)
        .zip(partial.par_chunks_mut(2 * lanes))
        .for_each(|(chunk, out)| sums_dispatch(chunk, &shift, out));
    let (mut s, mut q) = (vec![0f64; ld], vec![0f64; ld]);
    for out in partial.chunks_exact(2 * lanes) {
        let (ps, pq) = out.split_at(lanes);
        for k in 0..lanes {
            s[k % ld] += ps[k];
            q[k % ld] += pq[k];
        }
    }
    let count = positions as f64;
    (0..ld)
        .map(|ch| {
            if ch >= c {
                return (0.0, 0.0);
            }
            let m = s[ch] / count;
            let var = (q[ch] / count - m * m).max(0.0);
            let mean = m + shift[ch] as f64;
            let scale = gamma[ch] / (var + eps).sqrt();
            (scale as f32, (beta[ch] - mean * scale) as f32)
        })
        .collect()
}

fn sums_dispatch(chunk: &[f32], shift: &[f32], out: &mut [f64]) {
    #[cfg(target_arch = "x86_64")]
    if crate::ops::norm::avx2_fma_available() {
        // SAFETY: AVX2 and FMA detected.
        return unsafe { sums_avx2(chunk, shift, out) };
    }
    sums(chunk, shift, out)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn sums_avx2(chunk: &[f32], shift: &[f32], out: &mut [f64]) {
    sums(chunk, shift, out)
}

/// The most lanes of [`sums`]: `cl_stride` of up to 256 channels.
const MAX_LANES: usize = 256;

/// Per lane (`shift.len()` lanes, lane `k` the values at flat indices `k mod lanes`), the sum
/// of `x - shift[k]` into `out[k]` and of its square into `out[lanes + k]`: f32 lanes over rows
/// of the chunk (on the stack), added into f64 every 256 rows. The loop over the lanes of a
/// row is a plain zip (vectorised).
#[inline(always)]
fn sums(chunk: &[f32], shift: &[f32], out: &mut [f64]) {
    let lanes = shift.len();
    let (s, q) = out.split_at_mut(lanes);
    let (mut ls, mut lq) = ([0f32; MAX_LANES], [0f32; MAX_LANES]);
    let (ls, lq) = (&mut ls[..lanes], &mut lq[..lanes]);
    for rows in chunk.chunks(256 * lanes) {
        let mut it = rows.chunks_exact(lanes);
        for row in &mut it {
            add_row(ls, lq, row, shift);
        }
        // The tail starts at a row boundary: its index k is lane k.
        add_row(ls, lq, it.remainder(), shift);
        for k in 0..lanes {
            s[k] += ls[k] as f64;
            q[k] += lq[k] as f64;
            (ls[k], lq[k]) = (0.0, 0.0);
        }
    }
}

/// One row of [`sums`] (or the chunk's shorter tail) into the lanes.
#[inline(always)]
fn add_row(ls: &mut [f32], lq: &mut [f32], row: &[f32], shift: &[f32]) {
    for (((a, b), &x), &h) in ls.iter_mut().zip(lq.iter_mut()).zip(row).zip(shift) {
        let d = x - h;
        *a += d;
        *b += d * d;
    }
}

/// The pass after the statistics: per value `post(act(a * y + t) + residual)`.
struct NormPass<'a> {
    /// `(a, t)` of value `i` of a block at `i mod ld` (blocks start at a position), the
    /// padding channels `(0, 0)`: the block's values are then one flat vectorised loop.
    pattern_a: Vec<f32>,
    pattern_t: Vec<f32>,
    /// The activations as `max(v, slope * v)` (branchless; see [`crate::ops::Act::lower_slope`]).
    slope: f32,
    post_slope: f32,
    res: ResView<'a>,
    c: usize,
    s: usize,
    ld: usize,
}

impl<'a> NormPass<'a> {
    fn new(
        norm: &BatchStatsNorm,
        affine: &[(f32, f32)],
        res: ResView<'a>,
        c: usize,
        s: usize,
        ld: usize,
    ) -> Self {
        let len = PASS_VALUES / ld * ld;
        Self {
            pattern_a: (0..len).map(|i| affine[i % ld].0).collect(),
            pattern_t: (0..len).map(|i| affine[i % ld].1).collect(),
            slope: norm.act.lower_slope(),
            post_slope: norm.post.lower_slope(),
            res,
            c,
            s,
            ld,
        }
    }

    /// Positions per block.
    fn positions_per_block(&self) -> usize {
        PASS_VALUES / self.ld
    }

    /// u8 channels-last, `round_up4(c)` stored channels (padding channels at the zero point).
    /// u8 channels-last into `dest` when given (`None` returned), else into a fresh buffer.
    fn to_u8(
        &self,
        y: &[f32],
        q: QParams,
        dest: Option<&mut [u8]>,
    ) -> candle_core::Result<Option<Vec<u8>>> {
        let cp = round_up4(self.c);
        let m = y.len() / self.ld;
        self.write_blocks(m, m * cp, dest, |p0, p1, dst| {
            // SAFETY: positions p0..p1 are this block's alone, inside the m x cp output;
            // `block_u8` writes every byte of them.
            let d =
                unsafe { std::slice::from_raw_parts_mut(dst.get().add(p0 * cp), (p1 - p0) * cp) };
            self.block_dispatch(y, p0, p1, Out::U8(d, q));
        })
    }

    /// f32 channels-first `(b, c, spatial)` into `dest` when given (`None` returned), else
    /// into a fresh buffer.
    fn to_f32_cf(
        &self,
        y: &[f32],
        dest: Option<&mut [f32]>,
    ) -> candle_core::Result<Option<Vec<f32>>> {
        let m = y.len() / self.ld;
        let n = m * self.c;
        self.write_blocks(m, n, dest, |p0, p1, dst| {
            self.block_dispatch(y, p0, p1, Out::F32Cf(dst, n));
        })
    }

    /// The output pass over `m` positions in parallel blocks: `fill(p0, p1, dst)` writes every
    /// value of positions `p0..p1` of the `n` values at `dst`, which are `dest` when given
    /// (`None` returned), else a fresh buffer.
    fn write_blocks<T: Copy>(
        &self,
        m: usize,
        n: usize,
        dest: Option<&mut [T]>,
        fill: impl Fn(usize, usize, SyncPtr<T>) + Sync,
    ) -> candle_core::Result<Option<Vec<T>>> {
        let mut out: Vec<T> = Vec::new();
        let fresh = dest.is_none();
        let dst = SyncPtr(out_ptr(dest, n, &mut out)?);
        let blk = self.positions_per_block();
        (0..m.div_ceil(blk)).into_par_iter().for_each(|k| {
            fill(k * blk, ((k + 1) * blk).min(m), dst);
        });
        if !fresh {
            return Ok(None);
        }
        // SAFETY: the blocks cover every position, each writing all its values.
        unsafe { out.set_len(n) };
        Ok(Some(out))
    }

    fn block_dispatch(&self, y: &[f32], p0: usize, p1: usize, out: Out) {
        #[cfg(target_arch = "x86_64")]
        if crate::ops::norm::avx2_fma_available() {
            // SAFETY: AVX2 and FMA detected.
            return unsafe { self.block_avx2(y, p0, p1, out) };
        }
        self.block(y, p0, p1, out)
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn block_avx2(&self, y: &[f32], p0: usize, p1: usize, out: Out) {
        self.block(y, p0, p1, out)
    }

    /// Positions `p0..p1` (at most [`Self::positions_per_block`]) into `out`.
    #[inline(always)]
    fn block(&self, y: &[f32], p0: usize, p1: usize, out: Out) {
        let ld = self.ld;
        let len = (p1 - p0) * ld;
        let mut buf = [0f32; PASS_VALUES];
        let v = &mut buf[..len];
        let (slope, post) = (self.slope, self.post_slope);
        let ys = &y[p0 * ld..p1 * ld];
        for (((o, &x), &a), &t) in v
            .iter_mut()
            .zip(ys)
            .zip(&self.pattern_a)
            .zip(&self.pattern_t)
        {
            let z = x * a + t;
            *o = z.max(z * slope);
        }
        match self.res {
            ResView::None => {}
            // Same stored channels as the output (checked by the conv): flat.
            ResView::U8(r, rcp, rq) if rcp == ld => {
                let zp = rq.zp as f32;
                for (o, &x) in v.iter_mut().zip(&r[p0 * ld..p1 * ld]) {
                    *o += rq.scale * (x as f32 - zp);
                }
            }
            ResView::U8(r, rcp, rq) => {
                for (p, vp) in (p0..p1).zip(v.chunks_exact_mut(ld)) {
                    for (ch, o) in vp.iter_mut().enumerate().take(self.c) {
                        *o += rq.dequantize(r[p * rcp + ch]);
                    }
                }
            }
            ResView::F32(r) => self.planes(p0, p1, |at, ch, k, len| {
                for (i, &x) in r[at..at + len].iter().enumerate() {
                    v[(k + i) * ld + ch] += x;
                }
            }),
        }
        if post != 1.0 {
            for o in v.iter_mut() {
                *o = o.max(*o * post);
            }
        }
        match out {
            Out::U8(d, q) => {
                let (inv, zpf) = (1.0 / q.scale, q.zp as f32 + 0.5);
                let quant = |x: f32| {
                    // max / min (not clamp) return the number for a NaN, so the value is in
                    // [0, 255] and the unchecked conversion vectorises (`as u8` does not).
                    #[allow(clippy::manual_clamp)]
                    let t = (x * inv + zpf).max(0.0).min(255.0);
                    // SAFETY: t is finite and in [0, 255].
                    unsafe { t.to_int_unchecked::<i32>() as u8 }
                };
                if ld == round_up4(self.c) {
                    // Padding channels: a = t = 0 and a zero residual give the zero point.
                    for (o, &x) in d.iter_mut().zip(v.iter()) {
                        *o = quant(x);
                    }
                } else {
                    // One channel (ld 1), four stored.
                    for (o, &x) in d.chunks_exact_mut(4).zip(v.iter()) {
                        o.copy_from_slice(&[quant(x), q.zp, q.zp, q.zp]);
                    }
                }
            }
            Out::F32Cf(dst, n) => self.planes(p0, p1, |at, ch, k, len| {
                assert!(at + len <= n);
                // SAFETY: the run lies in the b x c x s output (checked); positions
                // p0..p1 are this block's alone.
                let row = unsafe { std::slice::from_raw_parts_mut(dst.get().add(at), len) };
                for (i, o) in row.iter_mut().enumerate() {
                    *o = v[(k + i) * ld + ch];
                }
            }),
        }
    }
}

impl NormPass<'_> {
    /// The channels-first runs of positions `p0..p1`: `f(at, ch, k, len)` for each image's run
    /// and channel, `at` the run's first index in a `(b, c, s)` tensor, `k` the run's first
    /// position in the block (no division per position).
    #[inline(always)]
    fn planes(&self, p0: usize, p1: usize, mut f: impl FnMut(usize, usize, usize, usize)) {
        let mut p = p0;
        while p < p1 {
            let (bi, si) = (p / self.s, p % self.s);
            let len = (self.s - si).min(p1 - p);
            for ch in 0..self.c {
                f((bi * self.c + ch) * self.s + si, ch, p - p0, len);
            }
            p += len;
        }
    }
}

/// Where a block of [`NormPass`] goes.
enum Out<'a> {
    /// The block's own bytes of the u8 channels-last output.
    U8(&'a mut [u8], QParams),
    /// The whole f32 channels-first output (`n` values).
    F32Cf(SyncPtr<f32>, usize),
}
