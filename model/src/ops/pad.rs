//! Replicate padding of (B, C, H, W) tensors on the bottom and the right, to the size the
//! network's strides divide (Sec 4.2: three stride-2 convolutions, so H and W multiples of 8).
//!
//! candle's `pad_with_same` concatenates one narrowed row or column per padded line, a copy of
//! the tensor per padded line in the worst case: at 450x375 its two calls on the two input
//! images took 2.0-3.4 ms of a 15-20 ms int8 forward, this op 0.5-1.8 ms (`--bench quant --
//! forward profile`, three alternated runs, AMD EPYC Zen 5). Here one pass writes each output
//! row once. The backward is the adjoint: the gradient of every replicated cell folded back
//! onto the border cell it copies.
//!
//! The result is a new tensor on every call: at a frame size that is no multiple of 8 (KITTI's
//! 1242x375, say) the int8 forward allocates its two padded input images per frame (about 11 MB
//! at 1248x376), outside the activations it keeps between frames; the runtime's 1248x384 and
//! 640x192 rigs need no padding.

use super::float::{Float, Linear, PlaneMap, map_planes};
use candle_core::{Result, Tensor};

/// Replicate padding from `small` (H, W) to `large`.
#[derive(Clone, Copy)]
struct PadReplicate {
    small: (usize, usize),
    large: (usize, usize),
}

impl PlaneMap for PadReplicate {
    const NAME: &'static str = "gousm-pad-replicate";
    const SHORT: &'static str = "pad";

    fn sizes(&self) -> ((usize, usize), (usize, usize)) {
        (self.small, self.large)
    }

    fn forward<T: Float>(&self, x: &[T], planes: usize) -> Vec<T> {
        let ((h, w), (hp, wp)) = (self.small, self.large);
        map_planes(x, planes, (h * w, hp * wp), |o, xp| {
            for (y, row) in o.chunks_exact_mut(wp).enumerate() {
                let src = &xp[y.min(h - 1) * w..][..w];
                row[..w].copy_from_slice(src);
                row[w..].fill(src[w - 1]);
            }
        })
    }

    /// Every replicated cell's gradient folded back onto the border cell it copies.
    fn adjoint<T: Float>(&self, g: &[T], planes: usize) -> Vec<T> {
        let ((h, w), (hp, wp)) = (self.small, self.large);
        map_planes(g, planes, (hp * wp, h * w), |o, gp| {
            for (y, grow) in gp.chunks_exact(wp).enumerate() {
                let orow = &mut o[y.min(h - 1) * w..][..w];
                for (v, &gv) in orow.iter_mut().zip(&grow[..w]) {
                    *v += gv;
                }
                let tail = grow[w..].iter().fold(T::ZERO, |a, &b| a + b);
                orow[w - 1] += tail;
            }
        })
    }
}

/// `x` (B, C, H, W) padded to (B, C, hp, wp) by replicating its last row and last column, as
/// `x.pad_with_same(2, 0, hp - h)?.pad_with_same(3, 0, wp - w)` (the same values) in one pass.
/// Differentiable; `x` itself when nothing is padded.
pub fn pad_replicate(x: &Tensor, hp: usize, wp: usize) -> Result<Tensor> {
    let (_, _, h, w) = x.dims4()?;
    if h == 0 || w == 0 || hp < h || wp < w {
        candle_core::bail!("pad: {h}x{w} cannot be padded to {hp}x{wp}");
    }
    Linear::apply(
        x,
        PadReplicate {
            small: (h, w),
            large: (hp, wp),
        },
    )
}

/// [`pad_replicate`] to the next multiple of `m` in both axes.
pub fn pad_to_multiple(x: &Tensor, m: usize) -> Result<Tensor> {
    let (_, _, h, w) = x.dims4()?;
    pad_replicate(x, h.div_ceil(m) * m, w.div_ceil(m) * m)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::Rng;
    use candle_core::{DType, Device, Var};

    fn random(shape: (usize, usize, usize, usize), seed: u64) -> Tensor {
        let mut rng = Rng::new(seed);
        let n = shape.0 * shape.1 * shape.2 * shape.3;
        let v: Vec<f64> = (0..n).map(|_| rng.range(-1.0, 1.0) as f64).collect();
        Tensor::from_vec(v, shape, &Device::Cpu).unwrap()
    }

    fn candle_pad(x: &Tensor, hp: usize, wp: usize) -> Tensor {
        let (_, _, h, w) = x.dims4().unwrap();
        x.pad_with_same(2, 0, hp - h)
            .unwrap()
            .pad_with_same(3, 0, wp - w)
            .unwrap()
    }

    #[test]
    fn gives_the_values_of_candles_pad_with_same() {
        for &(h, w, hp, wp) in &[(5, 7, 8, 8), (1, 1, 3, 2), (8, 3, 8, 8), (4, 9, 6, 9)] {
            let x = random((2, 3, h, w), 11 + h as u64);
            let got = pad_replicate(&x, hp, wp).unwrap();
            let want = candle_pad(&x, hp, wp);
            assert_eq!(got.dims(), want.dims());
            let d = (got - want).unwrap().abs().unwrap().max_all().unwrap();
            assert_eq!(d.to_scalar::<f64>().unwrap(), 0.0, "{h}x{w} -> {hp}x{wp}");
        }
        let x = random((1, 1, 5, 5), 3).to_dtype(DType::F32).unwrap();
        let got = pad_to_multiple(&x, 8).unwrap();
        assert_eq!(got.dims(), &[1, 1, 8, 8]);
        assert_eq!(got.dtype(), DType::F32);
    }

    #[test]
    fn gradient_matches_candles_autograd_of_pad_with_same() {
        let (h, w, hp, wp) = (5, 6, 8, 9);
        let x0 = random((2, 2, h, w), 5);
        // A random weighting of the output, so every replicated cell's gradient differs.
        let k = random((2, 2, hp, wp), 6);
        let grad = |f: &dyn Fn(&Tensor) -> Tensor| {
            let x = Var::from_tensor(&x0).unwrap();
            let loss = (f(x.as_tensor()) * &k).unwrap().sum_all().unwrap();
            loss.backward().unwrap().get(&x).unwrap().clone()
        };
        let got = grad(&|x| pad_replicate(x, hp, wp).unwrap());
        let want = grad(&|x| candle_pad(x, hp, wp));
        let d = (got - want).unwrap().abs().unwrap().max_all().unwrap();
        assert!(d.to_scalar::<f64>().unwrap() < 1e-12);
    }

    #[test]
    fn rejects_a_smaller_target() {
        let x = random((1, 1, 4, 4), 1);
        assert!(pad_replicate(&x, 3, 4).is_err());
        assert!(pad_replicate(&x, 4, 4).unwrap().dims() == [1, 1, 4, 4]);
    }
}
