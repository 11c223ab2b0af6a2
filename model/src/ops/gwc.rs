//! Group-wise correlation cost volume (GwcNet, Guo et al. 2019), as the paper's Sec 4.2 uses.
//!
//! `cost[b, g, d, y, x] = mean over the channels c of group g of left[b, c, y, x] * right[b, c, y, x - d]`
//! for `x >= d`, and 0 where `x - d` falls outside the right image. Channels are split into `groups`
//! consecutive blocks. Custom op with an exact backward.

use super::float::{Dims4, Float, Grads2, Op2, Pair, PairOp, SendPtr, grads_like, to_vec};
use candle_core::{Result, Shape, Tensor};
use rayon::prelude::*;

#[derive(Clone, Copy)]
struct Gwc {
    groups: usize,
    levels: usize,
}

impl PairOp for Gwc {
    const NAME: &'static str = "gousm-gwc-volume";
    const SHORT: &'static str = "gwc";

    fn out_shape(&self, (b, _, h, w): Dims4) -> Result<Shape> {
        Ok(Shape::from((b, self.groups, self.levels, h, w)))
    }

    fn fwd<T: Float>(&self, l: &[T], r: &[T], (b, c, h, w): Dims4) -> Vec<T> {
        let (g, dl) = (self.groups, self.levels);
        let cg = c / g;
        let inv = T::of(1.0 / cg as f64);
        let hw = h * w;
        let mut out = vec![T::ZERO; b * g * dl * hw];
        out.par_chunks_mut(hw).enumerate().for_each(|(i, o)| {
            let d = i % dl;
            let gi = (i / dl) % g;
            let bi = i / (dl * g);
            for cc in gi * cg..(gi + 1) * cg {
                let lp = &l[(bi * c + cc) * hw..(bi * c + cc + 1) * hw];
                let rp = &r[(bi * c + cc) * hw..(bi * c + cc + 1) * hw];
                for y in 0..h {
                    if d >= w {
                        break;
                    }
                    let orow = &mut o[y * w + d..(y + 1) * w];
                    let lrow = &lp[y * w + d..(y + 1) * w];
                    let rrow = &rp[y * w..(y + 1) * w - d];
                    for ((ov, lv), rv) in orow.iter_mut().zip(lrow).zip(rrow) {
                        *ov += *lv * *rv;
                    }
                }
            }
            for v in o.iter_mut() {
                *v *= inv;
            }
        });
        out
    }

    fn bwd_t<T: Float>(&self, l: &Tensor, r: &Tensor, gy: &Tensor) -> Grads2 {
        let (b, c, h, w) = l.dims4()?;
        let (g, dl) = (self.groups, self.levels);
        let cg = c / g;
        let inv = T::of(1.0 / cg as f64);
        let hw = h * w;
        let (lv, rv, gv) = (to_vec::<T>(l)?, to_vec::<T>(r)?, to_vec::<T>(gy)?);
        let mut dlv = vec![T::ZERO; b * c * hw];
        let mut drv = vec![T::ZERO; b * c * hw];
        let (pl, pr) = (SendPtr(dlv.as_mut_ptr()), SendPtr(drv.as_mut_ptr()));
        (0..b * c).into_par_iter().for_each(|bc| {
            let (bi, cc) = (bc / c, bc % c);
            let gi = cc / cg;
            // SAFETY: each (b, c) writes only its own plane of dl and dr.
            let dlp = unsafe { std::slice::from_raw_parts_mut(pl.add(bc * hw), hw) };
            let drp = unsafe { std::slice::from_raw_parts_mut(pr.add(bc * hw), hw) };
            let lp = &lv[bc * hw..(bc + 1) * hw];
            let rp = &rv[bc * hw..(bc + 1) * hw];
            for d in 0..dl.min(w) {
                let gp = &gv[((bi * g + gi) * dl + d) * hw..((bi * g + gi) * dl + d + 1) * hw];
                for y in 0..h {
                    for x in d..w {
                        let gg = gp[y * w + x] * inv;
                        dlp[y * w + x] += gg * rp[y * w + x - d];
                        drp[y * w + x - d] += gg * lp[y * w + x];
                    }
                }
            }
        });
        grads_like((l, r), dlv, drv)
    }
}

/// Group-wise correlation volume (B, groups, levels, H, W) of left/right features (B, C, H, W);
/// `C` must be a multiple of `groups`. Level `d` compares left pixel x with right pixel x - d.
pub fn gwc_volume(left: &Tensor, right: &Tensor, groups: usize, levels: usize) -> Result<Tensor> {
    let (_, c, _, _) = left.dims4()?;
    if groups == 0 || c % groups != 0 || levels == 0 {
        candle_core::bail!("gwc: {c} channels cannot form {groups} groups (levels {levels})");
    }
    left.contiguous()?
        .apply_op2(&right.contiguous()?, Op2(Pair(Gwc { groups, levels })))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ops::testutil::{assert_close, fd_check, rand_tensor, values_f64};
    use candle_core::DType;

    #[test]
    fn gwc_matches_naive() {
        let (b, c, h, w, g, dl) = (2, 6, 3, 7, 3, 9);
        let l = rand_tensor(&[b, c, h, w], 1, DType::F64);
        let r = rand_tensor(&[b, c, h, w], 2, DType::F64);
        let got = values_f64(&gwc_volume(&l, &r, g, dl).unwrap());
        let (lv, rv) = (values_f64(&l), values_f64(&r));
        let mut want = vec![0.0; b * g * dl * h * w];
        for bi in 0..b {
            for gi in 0..g {
                for d in 0..dl {
                    for y in 0..h {
                        for x in 0..w {
                            if x < d {
                                continue;
                            }
                            let mut s = 0.0;
                            for cc in gi * 2..gi * 2 + 2 {
                                s += lv[((bi * c + cc) * h + y) * w + x]
                                    * rv[((bi * c + cc) * h + y) * w + x - d];
                            }
                            want[(((bi * g + gi) * dl + d) * h + y) * w + x] = s / 2.0;
                        }
                    }
                }
            }
        }
        assert_close(&got, &want, 1e-12, "gwc");
    }

    #[test]
    fn gwc_gradient_matches_finite_differences() {
        let l = rand_tensor(&[1, 4, 2, 6], 3, DType::F64);
        let r = rand_tensor(&[1, 4, 2, 6], 4, DType::F64);
        fd_check(&[l, r], |t| gwc_volume(&t[0], &t[1], 2, 4), 1e-7, "gwc");
    }
}
