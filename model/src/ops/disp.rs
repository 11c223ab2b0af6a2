//! Soft-argmin / soft-argmax over the disparity axis (GC-Net, Kendall et al. 2017; used by GwcNet):
//! the expected disparity under a softmax, differentiable through `candle_nn::ops::softmax`
//! (not `softmax_last_dim`, which drops gradients).

use candle_core::{Result, Tensor};

/// `sum_d d * scale * softmax(score)_d` over dim 1 of `score` (B, Dl, H, W) -> (B, 1, H, W).
/// Use for a *similarity* volume (higher = better match).
pub fn soft_argmax(score: &Tensor, scale: f64) -> Result<Tensor> {
    let (_, dl, _, _) = score.dims4()?;
    let p = candle_nn::ops::softmax(score, 1)?;
    let d = (Tensor::arange(0u32, dl as u32, score.device())?.to_dtype(score.dtype())? * scale)?
        .reshape((1, dl, 1, 1))?;
    p.broadcast_mul(&d)?.sum_keepdim(1)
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

    #[test]
    fn soft_argmin_hand_values_and_peaks() {
        let dev = candle_core::Device::Cpu;
        // Uniform cost: expectation is the mean level, (0+1+2+3)/4 * scale.
        let c = Tensor::zeros((1, 4, 1, 1), DType::F64, &dev).unwrap();
        let v: f64 = soft_argmin(&c, 8.0)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1::<f64>()
            .unwrap()[0];
        assert!((v - 12.0).abs() < 1e-12);
        // A sharp minimum at level 2 gives 2 * scale.
        let c = Tensor::from_vec(vec![50.0f64, 50.0, 0.0, 50.0], (1, 4, 1, 1), &dev).unwrap();
        let v: f64 = soft_argmin(&c, 8.0)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1::<f64>()
            .unwrap()[0];
        assert!((v - 16.0).abs() < 1e-9);
        // Two levels, costs 0 and ln 3 -> p = (3/4, 1/4) -> 0.25.
        let c = Tensor::from_vec(vec![0.0f64, 3f64.ln()], (1, 2, 1, 1), &dev).unwrap();
        let v: f64 = soft_argmin(&c, 1.0)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1::<f64>()
            .unwrap()[0];
        assert_close(&[v], &[0.25], 1e-12, "soft-argmin two levels");
    }

    #[test]
    fn soft_argmin_gradient_matches_finite_differences() {
        let c = rand_tensor(&[2, 5, 2, 3], 8, DType::F64);
        fd_check(&[c], |t| soft_argmin(&t[0], 2.0), 1e-7, "soft-argmin");
    }
}
