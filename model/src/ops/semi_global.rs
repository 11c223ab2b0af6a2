//! Semi-global aggregation of a score volume: the path recursion of semi-global matching
//! (Hirschmüller, "Stereo Processing by Semiglobal Matching and Mutual Information", PAMI 2008)
//! run on the network's scores (higher is better) instead of a matching cost, along four paths
//! (left to right, right to left, top to bottom, bottom to top).
//!
//! For a path direction `r` and a pixel `p` with predecessor `p - r` on the path:
//! ```text
//! L_r(p, d) = s(p, d) + max(L_r(p-r, d), L_r(p-r, d±1) - P1, M_r(p-r) - P2) - M_r(p-r)
//! M_r(q)    = max_k L_r(q, k)
//! A(p, d)   = mean over r of (L_r(p, d) - s(p, d))          (in [-P2, 0])
//! ```
//! with `L_r = s` at a path's first pixel. `A` is what the whole path says about level `d` at
//! `p`, relative to the best level there: 0 where the path supports `d`, down to `-P2` where it
//! contradicts it. SGM's sum over paths is `4 s + 4 A`; the network adds `gain * A` to its
//! scores (`crate::net`), which with `gain = 0` leaves them unchanged.
//!
//! [`semi_global`] is a custom op with an exact backward for the scores and the two penalties
//! (the max routes each gradient to the branch that won, ties to the first of same level,
//! level - 1, level + 1, jump); [`semi_global_raw`] is the same forward pass on a raw `f32`
//! volume for the int8 network. Each line of each direction is one task; the recursion over
//! levels vectorises.

use super::float::{Float, FloatOp2, Grads2, Op2, SendPtr, to_vec};
use candle_core::{Layout, Result, Shape, Tensor};
use rayon::prelude::*;

/// The four path directions of one image: horizontal (both ways), vertical (both ways).
const PATHS: usize = 4;

/// (batch, levels, height, width) of a score volume.
type VolDims = (usize, usize, usize, usize);

/// One path line through an image of a volume: `n` pixels from `start`, `step` elements apart
/// (negative: against the memory order); a pixel's levels `plane` elements apart.
#[derive(Clone, Copy)]
struct Line {
    start: usize,
    step: isize,
    n: usize,
    plane: usize,
}

impl Line {
    fn at(&self, i: usize, k: usize) -> usize {
        (self.start as isize + i as isize * self.step) as usize + k * self.plane
    }
}

/// Memory order of a volume: level planes (B, D, H, W), as candle holds it, or pixel-major
/// (B, H, W, D), where a pixel's levels are contiguous.
#[derive(Clone, Copy, PartialEq, Eq)]
enum Order {
    Planes,
    Pixels,
}

/// How many lines direction `dir` (0..PATHS) has through a volume: one per row of every image
/// for directions 0 and 1, one per column for 2 and 3.
fn line_count((b, _, h, w): VolDims, dir: usize) -> usize {
    if dir < 2 { b * h } else { b * w }
}

/// Line `j` of direction `dir` through a volume in `order`.
fn line_at((_, d, h, w): VolDims, dir: usize, order: Order, j: usize) -> Line {
    // Elements from a pixel to the next one along the row, and between level planes.
    let (px, plane) = match order {
        Order::Planes => (1, h * w),
        Order::Pixels => (d, 1),
    };
    let at = |img: usize, y: usize, x: usize| img * d * h * w + (y * w + x) * px;
    let along_rows = dir < 2;
    let img = j / if along_rows { h } else { w };
    let (along, n) = if along_rows {
        (px as isize, w)
    } else {
        ((w * px) as isize, h)
    };
    let (start, step) = match dir {
        0 => (at(img, j % h, 0), along),
        1 => (at(img, j % h, w - 1), -along),
        2 => (at(img, 0, j % w), along),
        _ => (at(img, h - 1, j % w), -along),
    };
    Line {
        start,
        step,
        n,
        plane,
    }
}

/// The lines of direction `dir` through every image of a volume in `order`, on rayon's pool.
fn lines(dims: VolDims, dir: usize, order: Order) -> impl IndexedParallelIterator<Item = Line> {
    (0..line_count(dims, dir))
        .into_par_iter()
        .map(move |j| line_at(dims, dir, order, j))
        .with_min_len(4)
}

/// The larger of two values (either when equal: the value is the same).
#[inline(always)]
fn fmax<T: Float>(a: T, b: T) -> T {
    if a > b { a } else { b }
}

/// The recursion's step at one pixel: `cur = s + max(prev, prev±1 - P1, M - P2) - M` over the
/// levels, without branches (so the level loop vectorises). The same values as
/// [`forward_line`]'s step bit for bit: a max is exact, and `max(a, b) - p = max(a - p, b - p)`
/// because rounding is monotonic.
#[inline(always)]
fn step<T: Float>(prev: &[T], s: &[T], p1: T, p2: T, cur: &mut [T]) {
    let d = prev.len();
    let m = prev.iter().copied().fold(prev[0], fmax);
    let jump = m - p2;
    if d == 1 {
        cur[0] = s[0] + fmax(prev[0], jump) - m;
        return;
    }
    cur[0] = s[0] + fmax(fmax(prev[0], prev[1] - p1), jump) - m;
    for k in 1..d - 1 {
        let near = fmax(prev[k - 1], prev[k + 1]) - p1;
        cur[k] = s[k] + fmax(fmax(prev[k], near), jump) - m;
    }
    cur[d - 1] = s[d - 1] + fmax(fmax(prev[d - 1], prev[d - 2] - p1), jump) - m;
}

/// The larger value and its first index.
fn argmax<T: Float>(v: &[T]) -> (T, usize) {
    let mut best = (v[0], 0);
    for (k, &x) in v.iter().enumerate().skip(1) {
        if x > best.0 {
            best = (x, k);
        }
    }
    best
}

/// Which predecessor level level `k` takes: 0 same, 1 level - 1, 2 level + 1, 3 the jump from
/// the best level; and the value `max(...)` of the recursion.
#[inline(always)]
fn branch<T: Float>(prev: &[T], k: usize, m: T, p1: T, p2: T) -> (T, u8) {
    let mut best = (prev[k], 0);
    if k > 0 && prev[k - 1] - p1 > best.0 {
        best = (prev[k - 1] - p1, 1);
    }
    if k + 1 < prev.len() && prev[k + 1] - p1 > best.0 {
        best = (prev[k + 1] - p1, 2);
    }
    if m - p2 > best.0 {
        best = (m - p2, 3);
    }
    best
}

/// The recursion along one line: `s` the line's scores, pixel-major (`n` x `d`); writes `L`
/// into `l` (same layout).
fn forward_line<T: Float>(s: &[T], d: usize, p1: T, p2: T, l: &mut [T]) {
    l[..d].copy_from_slice(&s[..d]);
    for i in 1..s.len() / d {
        let (done, rest) = l.split_at_mut(i * d);
        let prev = &done[(i - 1) * d..];
        let m = argmax(prev).0;
        for (k, out) in rest[..d].iter_mut().enumerate() {
            *out = s[i * d + k] + branch(prev, k, m, p1, p2).0 - m;
        }
    }
}

/// The reverse pass along one line: `gl` holds the gradient of the output with respect to each
/// `L` (pixel-major) on entry and the gradient with respect to the scores on return (each `L`
/// depends on its own score with weight 1); `gp` accumulates the penalties' gradients.
fn backward_line<T: Float>(l: &[T], d: usize, p1: T, p2: T, gl: &mut [T], gp: &mut [T; 2]) {
    for i in (1..l.len() / d).rev() {
        let prev = &l[(i - 1) * d..i * d];
        let (m, kmax) = argmax(prev);
        let (gprev, gcur) = gl.split_at_mut(i * d);
        let gprev = &mut gprev[(i - 1) * d..];
        for (k, &g) in gcur[..d].iter().enumerate() {
            let from = match branch(prev, k, m, p1, p2).1 {
                0 => k,
                1 => {
                    gp[0] -= g;
                    k - 1
                }
                2 => {
                    gp[0] -= g;
                    k + 1
                }
                _ => {
                    gp[1] -= g;
                    kmax
                }
            };
            gprev[from] += g;
            gprev[kmax] -= g;
        }
    }
}

/// Copies line `ln` of `v` into `buf` (pixel-major).
fn gather<T: Float>(v: &[T], ln: Line, d: usize, buf: &mut [T]) {
    for i in 0..ln.n {
        for k in 0..d {
            buf[i * d + k] = v[ln.at(i, k)];
        }
    }
}

/// `v` (B, D, H, W) in pixel-major order (B, H, W, D), or back with `back`; one image per
/// task on rayon's pool when `pool`, else on the calling thread.
fn transpose<T: Float>(v: &[T], dims: VolDims, back: bool, pool: bool) -> Vec<T> {
    let mut out = vec![T::ZERO; v.len()];
    transpose_into(v, dims, back, pool, &mut out);
    out
}

/// [`transpose`] into `out` (as long as `v`).
fn transpose_into<T: Float>(v: &[T], (_, d, h, w): VolDims, back: bool, pool: bool, out: &mut [T]) {
    let hw = h * w;
    let image = |(bi, o): (usize, &mut [T])| {
        let v = &v[bi * d * hw..(bi + 1) * d * hw];
        for p in 0..hw {
            for k in 0..d {
                let (pixels, planes) = (p * d + k, k * hw + p);
                if back {
                    o[planes] = v[pixels];
                } else {
                    o[pixels] = v[planes];
                }
            }
        }
    };
    if pool {
        out.par_chunks_mut(d * hw).enumerate().for_each(image);
    } else {
        out.chunks_mut(d * hw).enumerate().for_each(image);
    }
}

/// The mean path evidence `A` of every pixel and level (see the module doc), pixel-major
/// (B, H, W, D), from the pixel-major volume `t`: every direction's recursion reads and writes
/// contiguous levels, and each line keeps only its previous pixel's `L`. The lines of a
/// direction run on rayon's pool when `pool`, else on the calling thread (the runtime's int8
/// forward: its own threads are busy with the convolutions, and rayon's workers, woken for
/// 1.5 ms of work, spin for a while after it, on the cores the convolutions need next).
fn accumulate<T: Float>(t: &[T], dims: VolDims, p1: T, p2: T, pool: bool) -> Vec<T> {
    let mut acc = vec![T::ZERO; t.len()];
    accumulate_into(t, dims, p1, p2, pool, &mut acc);
    acc
}

/// [`accumulate`] into `acc` (as long as `t`, zero on entry).
fn accumulate_into<T: Float>(t: &[T], dims: VolDims, p1: T, p2: T, pool: bool, acc: &mut [T]) {
    let d = dims.1;
    let pa = SendPtr(acc.as_mut_ptr());
    let inv = T::of(1.0 / PATHS as f64);
    let run = |(prev, cur): &mut (Vec<T>, Vec<T>), ln: Line| {
        // The first pixel's L is its score: it adds nothing.
        let first = ln.at(0, 0);
        prev.copy_from_slice(&t[first..first + d]);
        for i in 1..ln.n {
            let o = ln.at(i, 0);
            let si = &t[o..o + d];
            step(prev, si, p1, p2, cur);
            // SAFETY: the lines of one direction cover disjoint pixels, and a pixel's levels
            // are `d` contiguous elements from `o`.
            let a = unsafe { std::slice::from_raw_parts_mut(pa.add(o), d) };
            for ((a, &l), &x) in a.iter_mut().zip(cur.iter()).zip(si) {
                *a += (l - x) * inv;
            }
            std::mem::swap(prev, cur);
        }
    };
    let scratch = || (vec![T::ZERO; d], vec![T::ZERO; d]);
    for dir in 0..PATHS {
        if pool {
            lines(dims, dir, Order::Pixels).for_each_init(scratch, run);
        } else {
            let mut buf = scratch();
            for j in 0..line_count(dims, dir) {
                run(&mut buf, line_at(dims, dir, Order::Pixels, j));
            }
        }
    }
}

struct SemiGlobal;

impl FloatOp2 for SemiGlobal {
    const NAME: &'static str = "gousm-semi-global";
    const SHORT: &'static str = "semi_global";
    type Dims = VolDims;

    fn shape(&self, l1: &Layout, l2: &Layout) -> Result<(Self::Dims, Shape)> {
        let dims = l1.shape().dims4()?;
        if l2.shape().dims() != [2] {
            candle_core::bail!("semi_global: penalties {:?}, expected [2]", l2.shape());
        }
        if dims.1 == 0 || dims.2 == 0 || dims.3 == 0 {
            candle_core::bail!("semi_global: empty volume {:?}", l1.shape());
        }
        Ok((dims, l1.shape().clone()))
    }

    fn forward<T: Float>(&self, s: &[T], p: &[T], dims: Self::Dims) -> Vec<T> {
        let a = accumulate(&transpose(s, dims, false, true), dims, p[0], p[1], true);
        transpose(&a, dims, true, true)
    }

    fn backward<T: Float>(&self, (s, p): (&Tensor, &Tensor), _y: &Tensor, g: &Tensor) -> Grads2 {
        let dims = s.dims4()?;
        let d = dims.1;
        let (sv, pv, gv) = (to_vec::<T>(s)?, to_vec::<T>(p)?, to_vec::<T>(g)?);
        let (p1, p2) = (pv[0], pv[1]);
        let inv = T::of(1.0 / PATHS as f64);
        let mut gs = vec![T::ZERO; sv.len()];
        let pg = SendPtr(gs.as_mut_ptr());
        let n = dims.2.max(dims.3) * d;
        let mut gp = [T::ZERO; 2];
        for dir in 0..PATHS {
            let part = lines(dims, dir, Order::Planes)
                .map_init(
                    || (vec![T::ZERO; n], vec![T::ZERO; n], vec![T::ZERO; n]),
                    |(sl, l, gl), ln| {
                        let len = ln.n * d;
                        gather(&sv, ln, d, &mut sl[..len]);
                        forward_line(&sl[..len], d, p1, p2, &mut l[..len]);
                        gather(&gv, ln, d, &mut gl[..len]);
                        for x in &mut gl[..len] {
                            *x *= inv;
                        }
                        let mut gpl = [T::ZERO; 2];
                        backward_line(&l[..len], d, p1, p2, &mut gl[..len], &mut gpl);
                        for i in 0..ln.n {
                            for k in 0..d {
                                // d/ds of (L - s) / PATHS: gl, less the direct term.
                                let v = gl[i * d + k] - gv[ln.at(i, k)] * inv;
                                // SAFETY: the lines of one direction cover disjoint pixels.
                                unsafe { *pg.add(ln.at(i, k)) += v };
                            }
                        }
                        gpl
                    },
                )
                .reduce(|| [T::ZERO; 2], |a, b| [a[0] + b[0], a[1] + b[1]]);
            gp = [gp[0] + part[0], gp[1] + part[1]];
        }
        let dev = s.device();
        Ok((
            Some(Tensor::from_vec(gs, s.shape(), dev)?),
            Some(Tensor::from_vec(gp.to_vec(), 2, dev)?),
        ))
    }
}

/// The mean path evidence `A` (see the module doc) of a score volume `score` (B, D, H, W) with
/// `penalties` = [P1, P2] (shape (2,), both >= 0), same shape as `score`. Differentiable in
/// both.
pub fn semi_global(score: &Tensor, penalties: &Tensor) -> Result<Tensor> {
    if score.dtype() != penalties.dtype() {
        candle_core::bail!(
            "semi_global: score {:?} and penalties {:?} differ in dtype",
            score.dtype(),
            penalties.dtype()
        );
    }
    score
        .contiguous()?
        .apply_op2(&penalties.contiguous()?, Op2(SemiGlobal))
}

/// `out = s + gain * A(s)` for a raw `f32` volume `s` of `dims` (B, D, H, W) (the int8
/// network's scores), on the calling thread; `out` must have the volume's length.
pub fn semi_global_raw(s: &[f32], dims: VolDims, p1: f32, p2: f32, gain: f32, out: &mut [f32]) {
    let mut scratch = SemiGlobalScratch::default();
    semi_global_raw_with(s, dims, [p1, p2, gain], out, &mut scratch);
}

/// The two volume-sized buffers of [`semi_global_raw_with`], kept by a caller that runs it
/// every frame (no allocation once they have the volume's size).
#[derive(Clone, Debug, Default)]
pub struct SemiGlobalScratch {
    pixels: Vec<f32>,
    acc: Vec<f32>,
}

/// [`semi_global_raw`] (`[p1, p2, gain]`) with its buffers in `scratch`: the same values.
pub fn semi_global_raw_with(
    s: &[f32],
    dims: VolDims,
    [p1, p2, gain]: [f32; 3],
    out: &mut [f32],
    scratch: &mut SemiGlobalScratch,
) {
    assert_eq!(s.len(), dims.0 * dims.1 * dims.2 * dims.3);
    assert_eq!(out.len(), s.len());
    let (_, d, h, w) = dims;
    let hw = h * w;
    let SemiGlobalScratch { pixels, acc } = scratch;
    pixels.resize(s.len(), 0.0);
    transpose_into(s, dims, false, false, pixels);
    acc.clear();
    acc.resize(s.len(), 0.0);
    accumulate_into(pixels, dims, p1, p2, false, acc);
    let a = &acc[..];
    // Back to level planes in the same pass that adds the scores.
    for ((o, s), a) in out
        .chunks_mut(d * hw)
        .zip(s.chunks(d * hw))
        .zip(a.chunks(d * hw))
    {
        for p in 0..hw {
            for k in 0..d {
                o[k * hw + p] = s[k * hw + p] + gain * a[p * d + k];
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ops::testutil::{assert_close, fd_check, rand_tensor};
    use candle_core::{DType, Device};

    #[test]
    fn raw_with_kept_scratch_equals_raw() {
        // The scratch kept from a larger volume, then a smaller one, then the first again.
        let vol = |b: usize, d: usize, h: usize, w: usize, seed: u64| -> (Vec<f32>, VolDims) {
            let t = rand_tensor(&[b, d, h, w], seed, DType::F32);
            (
                t.flatten_all().unwrap().to_vec1::<f32>().unwrap(),
                (b, d, h, w),
            )
        };
        let mut scratch = SemiGlobalScratch::default();
        for (s, dims) in [vol(1, 6, 5, 7, 1), vol(2, 4, 3, 5, 2), vol(1, 6, 5, 7, 3)] {
            let mut want = vec![0f32; s.len()];
            semi_global_raw(&s, dims, 0.5, 2.0, 0.7, &mut want);
            let mut got = vec![f32::NAN; s.len()];
            semi_global_raw_with(&s, dims, [0.5, 2.0, 0.7], &mut got, &mut scratch);
            let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
            assert_eq!(bits(&got), bits(&want), "{dims:?}");
        }
    }

    /// The recursion written out over the whole volume, per direction, with explicit
    /// coordinates: the reference for the line-based version.
    fn naive(s: &[f64], (b, d, h, w): VolDims, p1: f64, p2: f64) -> Vec<f64> {
        let at = |bi: usize, k: usize, y: usize, x: usize| ((bi * d + k) * h + y) * w + x;
        let mut out = vec![0.0; s.len()];
        // (dy, dx) of each direction's step, and its traversal order.
        for (dy, dx) in [(0isize, 1isize), (0, -1), (1, 0), (-1, 0)] {
            let mut l = vec![0.0; s.len()];
            let ys: Vec<usize> = if dy < 0 {
                (0..h).rev().collect()
            } else {
                (0..h).collect()
            };
            let xs: Vec<usize> = if dx < 0 {
                (0..w).rev().collect()
            } else {
                (0..w).collect()
            };
            for bi in 0..b {
                for &y in &ys {
                    for &x in &xs {
                        let (py, px) = (y as isize - dy, x as isize - dx);
                        let first = py < 0 || px < 0 || py >= h as isize || px >= w as isize;
                        for k in 0..d {
                            l[at(bi, k, y, x)] = if first {
                                s[at(bi, k, y, x)]
                            } else {
                                let q = |k: usize| l[at(bi, k, py as usize, px as usize)];
                                let m = (0..d).map(q).fold(f64::MIN, f64::max);
                                let mut best = q(k).max(m - p2);
                                if k > 0 {
                                    best = best.max(q(k - 1) - p1);
                                }
                                if k + 1 < d {
                                    best = best.max(q(k + 1) - p1);
                                }
                                s[at(bi, k, y, x)] + best - m
                            };
                        }
                    }
                }
            }
            for (o, (li, si)) in out.iter_mut().zip(l.iter().zip(s)) {
                *o += (li - si) / 4.0;
            }
        }
        out
    }

    fn volume(dims: VolDims, seed: u64, dtype: DType) -> Tensor {
        (rand_tensor(&[dims.0, dims.1, dims.2, dims.3], seed, dtype) * 3.0).unwrap()
    }

    fn penalties(p1: f64, p2: f64, dtype: DType) -> Tensor {
        Tensor::new(&[p1, p2], &Device::Cpu)
            .unwrap()
            .to_dtype(dtype)
            .unwrap()
    }

    #[test]
    fn semi_global_matches_naive() {
        for (dims, p1, p2) in [((2, 5, 4, 7), 0.3, 1.5), ((1, 3, 6, 1), 1.0, 0.5)] {
            let s = volume(dims, 11, DType::F64);
            let got = semi_global(&s, &penalties(p1, p2, DType::F64)).unwrap();
            let got: Vec<f64> = got.flatten_all().unwrap().to_vec1().unwrap();
            let want = naive(&to_vec::<f64>(&s).unwrap(), dims, p1, p2);
            assert_close(&got, &want, 1e-12, "semi_global vs naive");
            // f32 and the raw twin agree with it too.
            let s32: Vec<f32> = to_vec::<f64>(&s)
                .unwrap()
                .iter()
                .map(|&v| v as f32)
                .collect();
            let mut raw = vec![0f32; s32.len()];
            semi_global_raw(&s32, dims, p1 as f32, p2 as f32, 0.5, &mut raw);
            let want_raw: Vec<f64> = want
                .iter()
                .zip(&s32)
                .map(|(a, &x)| x as f64 + 0.5 * a)
                .collect();
            let raw: Vec<f64> = raw.iter().map(|&v| v as f64).collect();
            assert_close(&raw, &want_raw, 1e-5, "semi_global_raw vs naive");
        }
    }

    #[test]
    fn semi_global_is_zero_where_every_path_agrees() {
        // Every pixel prefers level 2 by a margin larger than the penalties: no path
        // contradicts it, so A is 0 there and negative elsewhere.
        let (b, d, h, w) = (1, 4, 3, 5);
        let v: Vec<f32> = (0..b * d * h * w)
            .map(|i| if (i / (h * w)) % d == 2 { 10.0 } else { 0.0 })
            .collect();
        let s = Tensor::from_vec(v, (b, d, h, w), &Device::Cpu).unwrap();
        let a = semi_global(&s, &penalties(1.0, 3.0, DType::F32)).unwrap();
        let a: Vec<f32> = a.flatten_all().unwrap().to_vec1().unwrap();
        for (i, &x) in a.iter().enumerate() {
            let k = i / (h * w);
            if k == 2 {
                assert_eq!(x, 0.0, "element {i}");
            } else {
                assert!((-3.0..0.0).contains(&x), "element {i}: {x}");
            }
        }
    }

    #[test]
    fn semi_global_gradient_matches_finite_differences() {
        let dims = (2, 4, 3, 5);
        let s = volume(dims, 5, DType::F64);
        let p = penalties(0.4, 1.3, DType::F64);
        fd_check(&[s, p], |t| semi_global(&t[0], &t[1]), 1e-6, "semi_global");
    }

    #[test]
    fn semi_global_rejects_bad_inputs() {
        let s = volume((1, 3, 2, 2), 1, DType::F32);
        assert!(semi_global(&s, &Tensor::zeros(3, DType::F32, &Device::Cpu).unwrap()).is_err());
        assert!(semi_global(&s, &penalties(1.0, 2.0, DType::F64)).is_err());
        assert!(semi_global(&s.flatten_all().unwrap(), &penalties(1.0, 2.0, DType::F32)).is_err());
    }
}
