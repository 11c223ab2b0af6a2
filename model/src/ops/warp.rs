//! Local correlation around a disparity: the left features against the right features warped
//! by the current estimate, for a few offsets (the matching evidence a refinement stage gets
//! when the configuration asks for it, see `RefineCfg::corr_radius`).
//!
//! `corr[b, k, y, x] = mean over c of left[b, c, y, x] * R(b, c, y, x - disp[b, 0, y, x] + k - r)`
//! for `k = 0..2r+1`, where `R` interpolates the right features linearly along the row and holds
//! the border value outside it (positions clamped to `[0, w - 1]`). `disp` is in pixels of the
//! features' own resolution. Custom op with an exact backward for the features; the disparity
//! is a constant of the op (no gradient through the sampling positions: the estimate gets its
//! gradient through the residual it is added to, as RAFT's iterations detach theirs).

use super::float::{Dims4, Float, Grads2, Op2, Pair, PairOp, SendPtr, grads_like, to_vec};
use candle_core::{Result, Shape, Tensor};
use rayon::prelude::*;

/// The sampling of one row: pixel `x` of offset `k` interpolates the right row between
/// `base[x] + k` and `base[x] + k + 1` with weights `1 - frac[x]`, `frac[x]` (indices clamped to
/// the row: beyond an end both taps are the end pixel, which is the clamped position's value).
/// One table serves every offset: the offsets shift the position by whole pixels.
struct RowTaps<T> {
    base: Vec<isize>,
    w0: Vec<T>,
    w1: Vec<T>,
}

impl<T: Float> RowTaps<T> {
    fn new(w: usize) -> Self {
        Self {
            base: vec![0; w],
            w0: vec![T::ZERO; w],
            w1: vec![T::ZERO; w],
        }
    }

    /// The table for positions `x - disp[x] - radius` (offset 0).
    fn fill(&mut self, disp: &[f64], radius: usize) {
        for (x, &d) in disp.iter().enumerate() {
            let p = x as f64 - d - radius as f64;
            // floor without a libm call (far beyond the row every tap is clamped anyway)
            let p = p.clamp(-1e9, 1e9);
            let t = p as isize;
            let fl = if (t as f64) > p { t - 1 } else { t };
            let f = p - fl as f64;
            self.base[x] = fl;
            (self.w0[x], self.w1[x]) = (T::of(1.0 - f), T::of(f));
        }
    }

    /// The two taps of pixel `x`, offset `k`, in a row of width `w`.
    #[inline(always)]
    fn taps(&self, x: usize, k: usize, w: usize) -> (usize, usize) {
        let last = w as isize - 1;
        let i = self.base[x] + k as isize;
        (i.clamp(0, last) as usize, (i + 1).clamp(0, last) as usize)
    }

    /// Whether every tap of pixel `x` for `n` offsets lies inside the row (no clamping).
    #[inline(always)]
    fn inside(&self, x: usize, n: usize, w: usize) -> bool {
        self.base[x] >= 0 && self.base[x] + (n as isize) < w as isize
    }
}

struct WarpCorr {
    /// The disparity (B, 1, H, W) as f64, row-major.
    disp: Vec<f64>,
    radius: usize,
}

impl WarpCorr {
    fn offsets(&self) -> usize {
        2 * self.radius + 1
    }
}

impl PairOp for WarpCorr {
    const NAME: &'static str = "gousm-warp-correlation";
    const SHORT: &'static str = "warp correlation";

    fn out_shape(&self, (b, _, h, w): Dims4) -> Result<Shape> {
        if self.disp.len() != b * h * w {
            candle_core::bail!(
                "warp correlation: disparity has {} values, features {b}x{h}x{w}",
                self.disp.len()
            );
        }
        Ok(Shape::from((b, self.offsets(), h, w)))
    }

    /// One task per row (b, y): the row's taps once, then per channel one pass along the row
    /// that reads `n + 1` consecutive right pixels per left pixel and adds its `n` products.
    fn fwd<T: Float>(&self, l: &[T], r: &[T], (b, c, h, w): Dims4) -> Vec<T> {
        let n = self.offsets();
        let hw = h * w;
        let inv = T::of(1.0 / c as f64);
        let mut out = vec![T::ZERO; b * n * hw];
        let po = SendPtr(out.as_mut_ptr());
        (0..b * h).into_par_iter().for_each_init(
            || (RowTaps::<T>::new(w), vec![T::ZERO; n * w]),
            |(taps, acc), by| {
                let (bi, y) = (by / h, by % h);
                taps.fill(
                    &self.disp[bi * hw + y * w..bi * hw + (y + 1) * w],
                    self.radius,
                );
                acc.fill(T::ZERO);
                for cc in 0..c {
                    let row = (bi * c + cc) * hw + y * w;
                    let (lr, rr) = (&l[row..row + w], &r[row..row + w]);
                    // `acc` is pixel-major (`n` sums per pixel, side by side): the sums of one
                    // pixel share a cache line and no two updates in a row hit the same one.
                    for (x, a) in acc.chunks_exact_mut(n).enumerate() {
                        let (lv, w0, w1) = (lr[x], taps.w0[x], taps.w1[x]);
                        if taps.inside(x, n, w) {
                            let win = &rr[taps.base[x] as usize..taps.base[x] as usize + n + 1];
                            for (k, a) in a.iter_mut().enumerate() {
                                *a += lv * (win[k] * w0 + win[k + 1] * w1);
                            }
                        } else {
                            for (k, a) in a.iter_mut().enumerate() {
                                let (i0, i1) = taps.taps(x, k, w);
                                *a += lv * (rr[i0] * w0 + rr[i1] * w1);
                            }
                        }
                    }
                }
                for k in 0..n {
                    // SAFETY: each (b, y) writes only its own row of every offset plane.
                    let o = unsafe {
                        std::slice::from_raw_parts_mut(po.add((bi * n + k) * hw + y * w), w)
                    };
                    for (x, o) in o.iter_mut().enumerate() {
                        *o = acc[x * n + k] * inv;
                    }
                }
            },
        );
        out
    }

    fn bwd_t<T: Float>(&self, l: &Tensor, r: &Tensor, gy: &Tensor) -> Grads2 {
        let (b, c, h, w) = l.dims4()?;
        let n = self.offsets();
        let hw = h * w;
        let inv = T::of(1.0 / c as f64);
        let (lv, rv, gv) = (to_vec::<T>(l)?, to_vec::<T>(r)?, to_vec::<T>(gy)?);
        let mut dl = vec![T::ZERO; b * c * hw];
        let mut dr = vec![T::ZERO; b * c * hw];
        let (pl, pr) = (SendPtr(dl.as_mut_ptr()), SendPtr(dr.as_mut_ptr()));
        // A right pixel receives from pixels of its own row only: one task per (b, y) row.
        (0..b * h).into_par_iter().for_each_init(
            || RowTaps::<T>::new(w),
            |taps, by| {
                let (bi, y) = (by / h, by % h);
                taps.fill(
                    &self.disp[bi * hw + y * w..bi * hw + (y + 1) * w],
                    self.radius,
                );
                for cc in 0..c {
                    let row = (bi * c + cc) * hw + y * w;
                    let (lr, rr) = (&lv[row..row + w], &rv[row..row + w]);
                    // SAFETY: row `row` of plane (b, c) belongs to this task alone.
                    let (dlr, drr) = unsafe {
                        (
                            std::slice::from_raw_parts_mut(pl.add(row), w),
                            std::slice::from_raw_parts_mut(pr.add(row), w),
                        )
                    };
                    for k in 0..n {
                        let g = &gv[(bi * n + k) * hw + y * w..(bi * n + k) * hw + (y + 1) * w];
                        for x in 0..w {
                            let gg = g[x] * inv;
                            let (i0, i1) = taps.taps(x, k, w);
                            let (w0, w1) = (taps.w0[x], taps.w1[x]);
                            dlr[x] += gg * (rr[i0] * w0 + rr[i1] * w1);
                            drr[i0] += gg * lr[x] * w0;
                            drr[i1] += gg * lr[x] * w1;
                        }
                    }
                }
            },
        );
        grads_like((l, r), dl, dr)
    }
}

/// Correlation `(B, 2 radius + 1, H, W)` of left features `(B, C, H, W)` with the right ones
/// sampled at `x - disp + offset` for offsets `-radius..=radius`; `disp` `(B, 1, H, W)` in pixels
/// of this resolution (see the module doc). Gradients flow to both features, not to `disp`.
pub fn warp_correlation(
    left: &Tensor,
    right: &Tensor,
    disp: &Tensor,
    radius: usize,
) -> Result<Tensor> {
    let (b, c, h, w) = left.dims4()?;
    if c == 0 || w == 0 {
        candle_core::bail!("warp correlation: empty features {:?}", left.dims());
    }
    if disp.dims() != [b, 1, h, w] {
        candle_core::bail!(
            "warp correlation: disparity {:?} for features {:?}",
            disp.dims(),
            left.dims()
        );
    }
    let disp: Vec<f64> = disp
        .detach()
        .to_dtype(candle_core::DType::F64)?
        .flatten_all()?
        .to_vec1()?;
    left.contiguous()?
        .apply_op2(&right.contiguous()?, Op2(Pair(WarpCorr { disp, radius })))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ops::testutil::{assert_close, fd_check, rand_tensor, values_f64};
    use candle_core::{DType, Device};

    /// Disparities in 0..span, fractional, with some beyond the borders.
    fn disp(b: usize, h: usize, w: usize, span: f64, dtype: DType) -> Tensor {
        let t = rand_tensor(&[b, 1, h, w], 7, DType::F64);
        ((t + 1.0).unwrap() * (span / 2.0))
            .unwrap()
            .to_dtype(dtype)
            .unwrap()
    }

    #[test]
    fn warp_correlation_matches_naive() {
        let (b, c, h, w, r) = (2, 3, 4, 9, 2);
        let l = rand_tensor(&[b, c, h, w], 1, DType::F64);
        let rt = rand_tensor(&[b, c, h, w], 2, DType::F64);
        let d = disp(b, h, w, 12.0, DType::F64);
        let got = values_f64(&warp_correlation(&l, &rt, &d, r).unwrap());
        let (lv, rv, dv) = (values_f64(&l), values_f64(&rt), values_f64(&d));
        // The right row as a function: linear between pixels, constant beyond the ends.
        let sample = |bi: usize, cc: usize, y: usize, p: f64| -> f64 {
            let at = |i: usize| rv[((bi * c + cc) * h + y) * w + i];
            if p <= 0.0 {
                return at(0);
            }
            if p >= (w - 1) as f64 {
                return at(w - 1);
            }
            let i = p.floor() as usize;
            at(i) + (at(i + 1) - at(i)) * (p - i as f64)
        };
        let mut want = vec![0.0; b * (2 * r + 1) * h * w];
        for bi in 0..b {
            for y in 0..h {
                for x in 0..w {
                    let dd = dv[(bi * h + y) * w + x];
                    for k in 0..2 * r + 1 {
                        let p = x as f64 - dd + k as f64 - r as f64;
                        let s: f64 = (0..c)
                            .map(|cc| lv[((bi * c + cc) * h + y) * w + x] * sample(bi, cc, y, p))
                            .sum();
                        want[((bi * (2 * r + 1) + k) * h + y) * w + x] = s / c as f64;
                    }
                }
            }
        }
        assert_close(&got, &want, 1e-12, "warp correlation");
    }

    #[test]
    fn warp_correlation_at_true_disparity_peaks_at_offset_zero() {
        // Right features are the left ones shifted by an integer disparity 3: correlation at
        // offset 0 is the mean square, larger than at the neighbouring offsets.
        let (c, h, w, shift) = (4, 2, 16, 3usize);
        let lv: Vec<f32> = (0..c * h * w)
            .map(|i| ((i * 7919) % 13) as f32 / 6.0 - 1.0)
            .collect();
        let mut rv = vec![0f32; c * h * w];
        for cc in 0..c {
            for y in 0..h {
                for x in 0..w {
                    let xs = (x + shift).min(w - 1);
                    rv[(cc * h + y) * w + x] = lv[(cc * h + y) * w + xs];
                }
            }
        }
        let dev = Device::Cpu;
        let l = Tensor::from_vec(lv.clone(), (1, c, h, w), &dev).unwrap();
        let r = Tensor::from_vec(rv, (1, c, h, w), &dev).unwrap();
        let d = Tensor::full(shift as f32, (1, 1, h, w), &dev).unwrap();
        let corr: Vec<f32> = warp_correlation(&l, &r, &d, 1)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        for y in 0..h {
            for x in shift..w {
                let mean_sq: f32 = (0..c)
                    .map(|cc| lv[(cc * h + y) * w + x].powi(2))
                    .sum::<f32>()
                    / c as f32;
                let at = |k: usize| corr[(k * h + y) * w + x];
                assert!((at(1) - mean_sq).abs() < 1e-5, "({y}, {x})");
            }
        }
    }

    #[test]
    fn warp_correlation_gradient_matches_finite_differences() {
        let (b, c, h, w) = (1, 3, 2, 7);
        let l = rand_tensor(&[b, c, h, w], 3, DType::F64);
        let r = rand_tensor(&[b, c, h, w], 4, DType::F64);
        // The op is bilinear in the features (the disparity is a constant of it).
        let d = (disp(b, h, w, 8.0, DType::F64) + 0.01).unwrap();
        fd_check(
            &[l, r],
            |t| warp_correlation(&t[0], &t[1], &d, 2),
            1e-7,
            "warp corr",
        );
    }

    #[test]
    fn warp_correlation_rejects_mismatched_shapes() {
        let l = rand_tensor(&[1, 2, 3, 4], 1, DType::F32);
        let d = rand_tensor(&[1, 1, 3, 5], 2, DType::F32);
        assert!(warp_correlation(&l, &l, &d, 1).is_err());
        let r = rand_tensor(&[1, 2, 3, 5], 3, DType::F32);
        let d = rand_tensor(&[1, 1, 3, 4], 2, DType::F32);
        assert!(warp_correlation(&l, &r, &d, 1).is_err());
    }
}
