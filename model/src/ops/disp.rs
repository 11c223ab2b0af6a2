//! Soft-argmin / soft-argmax over the disparity axis (GC-Net, Kendall et al. 2017; used by GwcNet):
//! the expected disparity under a softmax, differentiable through `candle_nn::ops::softmax`
//! (not `softmax_last_dim`, which drops gradients).

//!
//! [`soft_argmax_confidence`] is the inference-only twin: the same expectation in one fused pass
//! over a raw `f32` volume (no softmax tensor), plus a per-pixel confidence in [0, 1] from the
//! sharpness of the same distribution ([`ConfidenceKind`]).
//!
//! Not in the paper: a **window** ([`soft_argmax_window`], [`window_expectation_raw`]): the
//! expectation over the levels within `radius` of each pixel's best level only (the top-k
//! regression of later stereo networks). Why: at a 1/8-resolution cell that straddles a depth
//! edge the distribution has two modes, and the full expectation lands between them, on
//! neither surface; the window keeps the stronger mode. With `wide-flip3`'s weights, radius 1
//! took held-out synthetic D1-all from 21.62 to 20.76 % without retraining (stage 0: 24.07 to
//! 22.55 %), and left the held-out real pairs as they were (`model/weights/README.md`). The
//! gradient flows through the window's levels; the choice of window is piecewise constant. The
//! confidence stays that of the whole distribution: a two-mode cell is still unsure.

use candle_core::{Result, Tensor};

use super::float::exp_neg;

/// How sharp the soft-argmax distribution `p` over the `D` disparity levels is, as a confidence
/// in [0, 1] (0: uniform, 1: all mass on one level).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum ConfidenceKind {
    /// The largest probability, rescaled: `(max p - 1/D) / (1 - 1/D)`.
    Peak,
    /// One minus the normalised entropy: `1 - H(p) / ln D` (the default: the lowest AUSE of the
    /// three on held-out synthetic scenes with the default weights).
    #[default]
    Entropy,
    /// The probability mass on the three levels nearest the expectation: `sum p_k` over
    /// `|k - round(E[k])| <= 1` (a unimodal, sharp distribution puts it all there).
    Mass,
}

gousm_geom::from_str_by_name!(
    ConfidenceKind,
    |s| format!("confidence '{s}': expected peak, entropy or mass"),
    {
        "peak" => ConfidenceKind::Peak,
        "entropy" => ConfidenceKind::Entropy,
        "mass" => ConfidenceKind::Mass,
    }
);

/// The fused soft-argmax over one image's raw volume `s` (`d` levels of `hw` pixels each, level
/// major): writes `disp[i] = scale * E[k]` under `softmax(s[.., i])` and, when `conf` is given,
/// the confidence of `kind` into it. `mx` and `sum` are scratch of `hw` values, `acc` too when
/// `kind` is [`ConfidenceKind::Entropy`] and `conf` is given (else it may be empty). Allocates
/// nothing. `exp` is [`exp_neg`] (relative error below 1e-5).
#[allow(clippy::too_many_arguments)]
pub fn soft_argmax_raw(
    s: &[f32],
    d: usize,
    hw: usize,
    scale: f32,
    disp: &mut [f32],
    mut conf: Option<(&mut [f32], ConfidenceKind)>,
    mx: &mut [f32],
    sum: &mut [f32],
    acc: &mut [f32],
) {
    assert!(d >= 1 && s.len() == d * hw && disp.len() == hw && mx.len() == hw && sum.len() == hw);
    mx.copy_from_slice(&s[..hw]);
    for k in 1..d {
        for (m, &x) in mx.iter_mut().zip(&s[k * hw..(k + 1) * hw]) {
            *m = m.max(x);
        }
    }
    sum.fill(0.0);
    disp.fill(0.0);
    let entropy = matches!(conf, Some((_, ConfidenceKind::Entropy)));
    if entropy {
        assert_eq!(acc.len(), hw);
        acc.fill(0.0);
    }
    for k in 0..d {
        let dk = k as f32 * scale;
        let sk = &s[k * hw..(k + 1) * hw];
        if entropy {
            // acc = sum_k e_k (x_k - m): H = ln S - acc / S.
            for (((sm, oo), a), (&x, &m)) in sum
                .iter_mut()
                .zip(disp.iter_mut())
                .zip(acc.iter_mut())
                .zip(sk.iter().zip(mx.iter()))
            {
                let e = exp_neg(m - x);
                *sm += e;
                *oo += e * dk;
                *a += e * (x - m);
            }
        } else {
            for ((sm, oo), (&x, &m)) in sum
                .iter_mut()
                .zip(disp.iter_mut())
                .zip(sk.iter().zip(mx.iter()))
            {
                let e = exp_neg(m - x);
                *sm += e;
                *oo += e * dk;
            }
        }
    }
    for (oo, sm) in disp.iter_mut().zip(sum.iter()) {
        *oo /= sm;
    }
    let Some((c, kind)) = conf.as_mut() else {
        return;
    };
    assert_eq!(c.len(), hw);
    if d == 1 {
        c.fill(1.0);
        return;
    }
    let df = d as f32;
    match kind {
        ConfidenceKind::Peak => {
            // max p = e^0 / S.
            let lo = 1.0 / df;
            for (cc, sm) in c.iter_mut().zip(sum.iter()) {
                *cc = ((1.0 / sm - lo) / (1.0 - lo)).clamp(0.0, 1.0);
            }
        }
        ConfidenceKind::Entropy => {
            let inv_ln_d = 1.0 / df.ln();
            for ((cc, sm), a) in c.iter_mut().zip(sum.iter()).zip(acc.iter()) {
                let h = sm.ln() - a / sm;
                *cc = (1.0 - h * inv_ln_d).clamp(0.0, 1.0);
            }
        }
        ConfidenceKind::Mass => {
            let inv_scale = if scale != 0.0 { 1.0 / scale } else { 0.0 };
            for i in 0..hw {
                let centre = (disp[i] * inv_scale).round().clamp(0.0, df - 1.0) as usize;
                let (a, b) = (centre.saturating_sub(1), (centre + 1).min(d - 1));
                let mut m = 0.0;
                for k in a..=b {
                    m += exp_neg(mx[i] - s[k * hw + i]);
                }
                c[i] = (m / sum[i]).clamp(0.0, 1.0);
            }
        }
    }
}

/// The lowest level of pixel `i` of a level-major volume `s` whose score is `m` (its maximum).
fn first_max_level(s: &[f32], hw: usize, i: usize, m: f32) -> usize {
    s[i..].iter().step_by(hw).position(|&x| x == m).unwrap_or(0)
}

/// Overwrites `disp` (`hw` values) with `scale * E[k]` under the softmax of each pixel's scores
/// restricted to the levels within `radius` of its best level (the lowest of equal maxima), the
/// window of the module doc. `s` is one image's level-major volume of `d` levels, `mx` its
/// per-pixel maxima (as [`soft_argmax_raw`] leaves them). Allocates nothing.
pub fn window_expectation_raw(
    s: &[f32],
    d: usize,
    hw: usize,
    scale: f32,
    radius: usize,
    mx: &[f32],
    disp: &mut [f32],
) {
    assert!(d >= 1 && s.len() == d * hw && disp.len() == hw && mx.len() == hw);
    for (i, (o, &m)) in disp.iter_mut().zip(mx).enumerate() {
        let best = first_max_level(s, hw, i, m);
        let (lo, hi) = (best.saturating_sub(radius), (best + radius).min(d - 1));
        let (mut num, mut den) = (0.0f32, 0.0f32);
        for k in lo..=hi {
            let e = exp_neg(m - s[k * hw + i]);
            num += e * k as f32;
            den += e;
        }
        *o = scale * num / den;
    }
}

/// [`soft_argmax_raw`] over a `(B, D, H, W)` volume: the disparity `(B, 1, H, W)` (equal, to
/// rounding, to [`soft_argmax_window`]'s with the same `radius`) and, when `kind` is given, the
/// confidence `(B, 1, H, W)` of the whole distribution. Inference only (no gradient). Allocates
/// the two outputs and `2-3` scratch rows of `H*W`.
pub fn soft_argmax_confidence(
    score: &Tensor,
    scale: f32,
    kind: Option<ConfidenceKind>,
    radius: Option<usize>,
) -> Result<(Tensor, Option<Tensor>)> {
    let (b, d, h, w) = score.dims4()?;
    if d == 0 {
        candle_core::bail!("soft-argmax over zero disparity levels");
    }
    let hw = h * w;
    let v: Vec<f32> = score
        .to_dtype(candle_core::DType::F32)?
        .contiguous()?
        .flatten_all()?
        .to_vec1()?;
    let mut out = vec![0f32; b * hw];
    let mut conf = vec![0f32; if kind.is_some() { b * hw } else { 0 }];
    let mut mx = vec![0f32; hw];
    let mut sum = vec![0f32; hw];
    let mut acc = vec![
        0f32;
        if kind == Some(ConfidenceKind::Entropy) {
            hw
        } else {
            0
        }
    ];
    for bi in 0..b {
        let c = kind.map(|k| (&mut conf[bi * hw..(bi + 1) * hw], k));
        let (vol, disp) = (
            &v[bi * d * hw..(bi + 1) * d * hw],
            &mut out[bi * hw..(bi + 1) * hw],
        );
        soft_argmax_raw(vol, d, hw, scale, disp, c, &mut mx, &mut sum, &mut acc);
        if let Some(r) = radius {
            window_expectation_raw(vol, d, hw, scale, r, &mx, disp);
        }
    }
    let dev = score.device();
    let disp = Tensor::from_vec(out, (b, 1, h, w), dev)?;
    let conf = match kind {
        Some(_) => Some(Tensor::from_vec(conf, (b, 1, h, w), dev)?),
        None => None,
    };
    Ok((disp, conf))
}

/// `sum_d d * scale * softmax(score)_d` over dim 1 of `score` (B, Dl, H, W) -> (B, 1, H, W).
/// Use for a *similarity* volume (higher = better match).
pub fn soft_argmax(score: &Tensor, scale: f64) -> Result<Tensor> {
    let (_, dl, _, _) = score.dims4()?;
    let p = candle_nn::ops::softmax(score, 1)?;
    let d = (Tensor::arange(0u32, dl as u32, score.device())?.to_dtype(score.dtype())? * scale)?
        .reshape((1, dl, 1, 1))?;
    p.broadcast_mul(&d)?.sum_keepdim(1)
}

/// Added to the scores outside the window: `exp` of it is 0 in f32 and f64.
const OUTSIDE_WINDOW: f64 = -1e9;

/// [`soft_argmax`] over the levels within `radius` of each pixel's best level (the lowest of
/// equal maxima; `None`: all levels), the window of the module doc. Differentiable in the
/// scores of the window's levels (the others get no gradient).
pub fn soft_argmax_window(score: &Tensor, scale: f64, radius: Option<usize>) -> Result<Tensor> {
    let Some(r) = radius else {
        return soft_argmax(score, scale);
    };
    let (b, d, h, w) = score.dims4()?;
    let hw = h * w;
    let v: Vec<f32> = score
        .detach()
        .to_dtype(candle_core::DType::F32)?
        .contiguous()?
        .flatten_all()?
        .to_vec1()?;
    let mut bias = vec![0f32; v.len()];
    for bi in 0..b {
        let vol = &v[bi * d * hw..(bi + 1) * d * hw];
        let out = &mut bias[bi * d * hw..(bi + 1) * d * hw];
        for i in 0..hw {
            let m = vol[i..]
                .iter()
                .step_by(hw)
                .fold(f32::NEG_INFINITY, |a, &x| a.max(x));
            let best = first_max_level(vol, hw, i, m);
            for k in (0..d).filter(|k| k.abs_diff(best) > r) {
                out[k * hw + i] = OUTSIDE_WINDOW as f32;
            }
        }
    }
    let bias = Tensor::from_vec(bias, (b, d, h, w), score.device())?.to_dtype(score.dtype())?;
    soft_argmax(&(score + bias)?, scale)
}

/// `sum_d d * scale * softmax(-cost)_d` over dim 1 of `cost` (B, Dl, H, W) -> (B, 1, H, W).
/// Use for a *cost* volume (lower = better match).
pub fn soft_argmin(cost: &Tensor, scale: f64) -> Result<Tensor> {
    soft_argmax(&cost.neg()?, scale)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ops::testutil::{assert_close, fd_check, rand_tensor};
    use candle_core::DType;

    /// The soft-argmin of a (1, D, 1, 1) cost volume: its one value.
    fn soft_argmin_at_one_pixel(c: &Tensor, scale: f64) -> f64 {
        let v = || soft_argmin(c, scale)?.flatten_all()?.to_vec1::<f64>();
        v().unwrap()[0]
    }

    #[test]
    fn soft_argmin_hand_values_and_peaks() {
        let dev = candle_core::Device::Cpu;
        // Uniform cost: expectation is the mean level, (0+1+2+3)/4 * scale.
        let c = Tensor::zeros((1, 4, 1, 1), DType::F64, &dev).unwrap();
        let v = soft_argmin_at_one_pixel(&c, 8.0);
        assert!((v - 12.0).abs() < 1e-12);
        // A sharp minimum at level 2 gives 2 * scale.
        let c = Tensor::from_vec(vec![50.0f64, 50.0, 0.0, 50.0], (1, 4, 1, 1), &dev).unwrap();
        let v = soft_argmin_at_one_pixel(&c, 8.0);
        assert!((v - 16.0).abs() < 1e-9);
        // Two levels, costs 0 and ln 3 -> p = (3/4, 1/4) -> 0.25.
        let c = Tensor::from_vec(vec![0.0f64, 3f64.ln()], (1, 2, 1, 1), &dev).unwrap();
        let v = soft_argmin_at_one_pixel(&c, 1.0);
        assert_close(&[v], &[0.25], 1e-12, "soft-argmin two levels");
    }

    /// Brute force in f64 from the softmax: (disparity, peak, entropy, mass) of one pixel.
    fn brute(x: &[f64], scale: f64) -> (f64, f64, f64, f64) {
        let d = x.len() as f64;
        let m = x.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
        let e: Vec<f64> = x.iter().map(|v| (v - m).exp()).collect();
        let s: f64 = e.iter().sum();
        let p: Vec<f64> = e.iter().map(|v| v / s).collect();
        let ek: f64 = p.iter().enumerate().map(|(k, v)| k as f64 * v).sum();
        let peak = (p.iter().cloned().fold(0.0, f64::max) - 1.0 / d) / (1.0 - 1.0 / d);
        let h: f64 = -p
            .iter()
            .filter(|v| **v > 0.0)
            .map(|v| v * v.ln())
            .sum::<f64>();
        let c = ek.round() as i64;
        let mass: f64 = (0..x.len())
            .filter(|k| (*k as i64 - c).abs() <= 1)
            .map(|k| p[k])
            .sum();
        (ek * scale, peak, 1.0 - h / d.ln(), mass)
    }

    #[test]
    fn confidence_kinds_match_brute_force() {
        let dev = candle_core::Device::Cpu;
        let (b, d, h, w) = (2, 7, 3, 5);
        let t = (rand_tensor(&[b, d, h, w], 3, DType::F32) * 4.0).unwrap();
        // one pixel sharp at level 2, one uniform
        let mut v: Vec<f32> = t.flatten_all().unwrap().to_vec1().unwrap();
        for k in 0..d {
            v[k * h * w] = if k == 2 { 60.0 } else { 0.0 };
            v[k * h * w + 1] = 1.5;
        }
        let t = Tensor::from_vec(v.clone(), (b, d, h, w), &dev).unwrap();
        let reference = soft_argmax(&t, 8.0)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        for (ki, kind) in [
            ConfidenceKind::Peak,
            ConfidenceKind::Entropy,
            ConfidenceKind::Mass,
        ]
        .into_iter()
        .enumerate()
        {
            let (disp, conf) = soft_argmax_confidence(&t, 8.0, Some(kind), None).unwrap();
            let disp: Vec<f32> = disp.flatten_all().unwrap().to_vec1().unwrap();
            let conf: Vec<f32> = conf.unwrap().flatten_all().unwrap().to_vec1().unwrap();
            for bi in 0..b {
                for i in 0..h * w {
                    let x: Vec<f64> = (0..d).map(|k| v[(bi * d + k) * h * w + i] as f64).collect();
                    let (bd, peak, ent, mass) = brute(&x, 8.0);
                    let want = [peak, ent, mass][ki];
                    let j = bi * h * w + i;
                    assert!((disp[j] as f64 - bd).abs() < 1e-3, "disparity {j}");
                    assert!((disp[j] - reference[j]).abs() < 1e-3, "vs soft_argmax {j}");
                    assert!(
                        (conf[j] as f64 - want).abs() < 1e-4,
                        "{kind:?} {j}: {} vs {want}",
                        conf[j]
                    );
                }
            }
            // the sharp pixel is fully confident, the uniform one not at all (mass: 3 of 7 levels)
            assert!(conf[0] > 0.999, "{kind:?} sharp {}", conf[0]);
            let uniform = [0.0, 0.0, 3.0 / 7.0][ki];
            assert!(
                (conf[1] - uniform).abs() < 1e-5,
                "{kind:?} uniform {}",
                conf[1]
            );
        }
        let (_, none) = soft_argmax_confidence(&t, 8.0, None, None).unwrap();
        assert!(none.is_none());
        assert_eq!(
            "entropy".parse::<ConfidenceKind>(),
            Ok(ConfidenceKind::Entropy)
        );
        assert!("sharp".parse::<ConfidenceKind>().is_err());
    }

    /// Brute force in f64: the expectation over the levels within `r` of the first maximum.
    fn brute_window(x: &[f64], scale: f64, r: usize) -> f64 {
        let m = x.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
        let best = x.iter().position(|&v| v == m).unwrap();
        let ks: Vec<usize> = (0..x.len()).filter(|k| k.abs_diff(best) <= r).collect();
        let e: Vec<f64> = ks.iter().map(|&k| (x[k] - m).exp()).collect();
        let s: f64 = e.iter().sum();
        scale * ks.iter().zip(&e).map(|(&k, e)| k as f64 * e).sum::<f64>() / s
    }

    #[test]
    fn window_keeps_the_stronger_mode() {
        let dev = candle_core::Device::Cpu;
        // Two modes: level 1 (score 5) and level 6 (score 4.5) of 8. The full expectation lies
        // between them, the window of radius 1 on the stronger one.
        let mut x = vec![0.0f32; 8];
        x[1] = 5.0;
        x[6] = 4.5;
        let t = Tensor::from_vec(x.clone(), (1, 8, 1, 1), &dev).unwrap();
        let full = soft_argmax(&t, 8.0)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        let win = soft_argmax_window(&t, 8.0, Some(1))
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        let x64: Vec<f64> = x.iter().map(|&v| v as f64).collect();
        assert!(full[0] > 20.0 && full[0] < 40.0, "full {}", full[0]);
        assert!((win[0] as f64 - brute_window(&x64, 8.0, 1)).abs() < 1e-4);
        assert!((win[0] - 8.0).abs() < 0.2, "window {}", win[0]);
        // Ties: the lowest level wins.
        let t =
            Tensor::from_vec(vec![0.0f32, 3.0, 0.0, 0.0, 3.0, 0.0], (1, 6, 1, 1), &dev).unwrap();
        let (d, _) = soft_argmax_confidence(&t, 1.0, None, Some(0)).unwrap();
        assert_eq!(
            d.flatten_all().unwrap().to_vec1::<f32>().unwrap(),
            vec![1.0]
        );
        let d = soft_argmax_window(&t, 1.0, Some(0)).unwrap();
        assert_eq!(
            d.flatten_all().unwrap().to_vec1::<f32>().unwrap(),
            vec![1.0]
        );
    }

    #[test]
    fn window_paths_match_brute_force_and_each_other() {
        let (b, d, h, w) = (2, 9, 3, 4);
        let t = (rand_tensor(&[b, d, h, w], 5, DType::F32) * 3.0).unwrap();
        let v: Vec<f32> = t.flatten_all().unwrap().to_vec1().unwrap();
        for r in [0usize, 1, 2, 8] {
            let fused =
                soft_argmax_confidence(&t, 8.0, Some(ConfidenceKind::Entropy), Some(r)).unwrap();
            let (fd, fc) = (fused.0.flatten_all().unwrap(), fused.1.unwrap());
            let fd: Vec<f32> = fd.to_vec1().unwrap();
            let tensor: Vec<f32> = soft_argmax_window(&t, 8.0, Some(r))
                .unwrap()
                .flatten_all()
                .unwrap()
                .to_vec1()
                .unwrap();
            // The confidence is the whole distribution's, whatever the window.
            let (_, whole) =
                soft_argmax_confidence(&t, 8.0, Some(ConfidenceKind::Entropy), None).unwrap();
            let same: Vec<f32> = fc.flatten_all().unwrap().to_vec1().unwrap();
            assert_eq!(
                same,
                whole
                    .unwrap()
                    .flatten_all()
                    .unwrap()
                    .to_vec1::<f32>()
                    .unwrap()
            );
            for bi in 0..b {
                for i in 0..h * w {
                    let x: Vec<f64> = (0..d).map(|k| v[(bi * d + k) * h * w + i] as f64).collect();
                    let want = brute_window(&x, 8.0, r);
                    let j = bi * h * w + i;
                    assert!((fd[j] as f64 - want).abs() < 1e-3, "fused r {r} px {j}");
                    assert!(
                        (tensor[j] as f64 - want).abs() < 1e-3,
                        "tensor r {r} px {j}"
                    );
                }
            }
        }
        // A window that covers every level is the plain soft-argmax.
        let plain: Vec<f32> = soft_argmax(&t, 8.0)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        let wide: Vec<f32> = soft_argmax_window(&t, 8.0, Some(d))
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        assert_close(
            &plain.iter().map(|&x| x as f64).collect::<Vec<_>>(),
            &wide.iter().map(|&x| x as f64).collect::<Vec<_>>(),
            1e-5,
            "window over all levels",
        );
    }

    #[test]
    fn window_gradient_matches_finite_differences() {
        let c = (rand_tensor(&[2, 6, 2, 3], 9, DType::F64) * 3.0).unwrap();
        fd_check(
            &[c],
            |t| soft_argmax_window(&t[0], 2.0, Some(1)),
            1e-7,
            "window",
        );
    }

    #[test]
    fn soft_argmin_gradient_matches_finite_differences() {
        let c = rand_tensor(&[2, 5, 2, 3], 8, DType::F64);
        fd_check(&[c], |t| soft_argmin(&t[0], 2.0), 1e-7, "soft-argmin");
    }
}
