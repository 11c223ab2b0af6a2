//! Batch norm in training mode followed by the activation, as one differentiable op: what
//! `candle_nn::BatchNorm::forward_t(x, true)` then candle's ReLU / leaky ReLU compute (per
//! channel, over the batch and every spatial position, the biased variance), with the backward
//! pass written out.
//!
//! Why: composed from candle's element-wise ops, each batch norm and activation of a training
//! step is about fifteen full-size tensors forward (transpose, mean, subtraction, square, division,
//! `max(x, 0) + min(x, 0) * slope`) and more backward, and their allocations, page faults and
//! gradient sums made up most of what a training step spent outside the convolutions. Here the
//! forward is two passes over each channel and the backward three.
//!
//! The running statistics are not touched here: the op returns the batch's mean and biased
//! variance, and the caller updates the running values as candle's batch norm does.

use super::Act;
use super::float::{Float, FloatOp3, Op3, op_input, to_vec};
use super::norm::channel_stats;
use candle_core::{CpuStorage, Layout, Result, Shape, Tensor};
use rayon::prelude::*;

/// The op: `act(gamma (x - mean) / sqrt(var + eps) + beta)`.
struct BatchNormActTrain {
    eps: f64,
    act: Act,
}

/// `(n, c, plane)` of an (N, C, ...) tensor.
fn ncp(shape: &Shape) -> Result<(usize, usize, usize)> {
    let d = shape.dims();
    if d.len() < 2 {
        candle_core::bail!("batch norm: input {d:?} has no channel axis");
    }
    let (n, c) = (d[0], d[1]);
    Ok((n, c, d[2..].iter().product()))
}

/// The derivative of the activation at its input `z` (`max(z, slope z)` is `z` above 0).
#[inline(always)]
fn act_slope<T: Float>(z: T, slope: T) -> T {
    if z > T::ZERO { T::ONE } else { slope }
}

impl BatchNormActTrain {
    fn normalise<T: Float>(
        &self,
        x: &[T],
        g: &[T],
        b: &[T],
        (n, c, plane): (usize, usize, usize),
    ) -> Vec<T> {
        let stats = channel_stats(x, n, c);
        let slope = T::of(self.act.lower_slope() as f64);
        let mut y = vec![T::ZERO; x.len()];
        y.par_chunks_mut(plane)
            .zip(x.par_chunks(plane))
            .enumerate()
            .for_each(|(i, (yo, xi))| {
                let ch = i % c;
                let (mean, var) = stats[ch];
                let scale = g[ch].to_f64() / (var + self.eps).sqrt();
                let (s, t) = (T::of(scale), T::of(b[ch].to_f64() - mean * scale));
                for (o, &v) in yo.iter_mut().zip(xi) {
                    let z = v * s + t;
                    let w = z * slope;
                    *o = if z > w { z } else { w };
                }
            });
        y
    }

    fn gradients<T: Float>(
        &self,
        x: &Tensor,
        gamma: &Tensor,
        beta: &Tensor,
        gy: &Tensor,
    ) -> Result<[Tensor; 3]> {
        let (n, c, plane) = ncp(x.shape())?;
        let (xv, gv, bv, gyv) = (
            to_vec::<T>(x)?,
            to_vec::<T>(gamma)?,
            to_vec::<T>(beta)?,
            to_vec::<T>(gy)?,
        );
        let stats = channel_stats(&xv, n, c);
        let slope = T::of(self.act.lower_slope() as f64);
        let count = (n * plane) as f64;
        // Per channel: inverse deviation, the sums of gz and gz * xhat (gz the gradient before
        // the activation, xhat the normalised input).
        let per_channel: Vec<(f64, f64, f64)> = (0..c)
            .into_par_iter()
            .map(|ch| {
                let (mean, var) = stats[ch];
                let inv = 1.0 / (var + self.eps).sqrt();
                let (ga, be) = (gv[ch].to_f64(), bv[ch].to_f64());
                let (mut sg, mut sgx) = (0f64, 0f64);
                for i in 0..n {
                    let at = (i * c + ch) * plane;
                    for (&v, &g) in xv[at..at + plane].iter().zip(&gyv[at..at + plane]) {
                        let xh = (v.to_f64() - mean) * inv;
                        let gz = g.to_f64() * act_slope(T::of(ga * xh + be), slope).to_f64();
                        sg += gz;
                        sgx += gz * xh;
                    }
                }
                (inv, sg, sgx)
            })
            .collect();
        let mut gx = vec![T::ZERO; xv.len()];
        gx.par_chunks_mut(plane).enumerate().for_each(|(i, out)| {
            let ch = i % c;
            let (mean, _) = stats[ch];
            let (inv, sg, sgx) = per_channel[ch];
            let (ga, be) = (gv[ch].to_f64(), bv[ch].to_f64());
            let at = i * plane;
            for ((o, &v), &g) in out
                .iter_mut()
                .zip(&xv[at..at + plane])
                .zip(&gyv[at..at + plane])
            {
                let xh = (v.to_f64() - mean) * inv;
                let gz = g.to_f64() * act_slope(T::of(ga * xh + be), slope).to_f64();
                *o = T::of(ga * inv * (gz - sg / count - xh * sgx / count));
            }
        });
        let dev = x.device();
        let g_gamma: Vec<T> = per_channel.iter().map(|p| T::of(p.2)).collect();
        let g_beta: Vec<T> = per_channel.iter().map(|p| T::of(p.1)).collect();
        Ok([
            Tensor::from_vec(gx, x.shape(), dev)?,
            Tensor::from_vec(g_gamma, gamma.shape(), dev)?,
            Tensor::from_vec(g_beta, beta.shape(), dev)?,
        ])
    }
}

impl FloatOp3 for BatchNormActTrain {
    const NAME: &'static str = "gousm-batch-norm-act-train";
    const SHORT: &'static str = "batch norm";

    fn out_shape(&self, x: &Layout) -> Shape {
        x.shape().clone()
    }

    fn forward<T: Float>(
        &self,
        [(s1, l1), (s2, l2), (s3, l3)]: [(&CpuStorage, &Layout); 3],
    ) -> Result<CpuStorage> {
        let dims = ncp(l1.shape())?;
        let what = Self::SHORT;
        let x = op_input::<T>(s1, l1, what)?;
        let (g, b) = (op_input::<T>(s2, l2, what)?, op_input::<T>(s3, l3, what)?);
        if g.len() != dims.1 || b.len() != dims.1 {
            candle_core::bail!(
                "batch norm: {} channels, gamma has {}, beta {}",
                dims.1,
                g.len(),
                b.len()
            );
        }
        if x.is_empty() {
            return Ok(T::storage(Vec::new()));
        }
        Ok(T::storage(self.normalise(x, g, b, dims)))
    }

    fn backward<T: Float>(
        &self,
        [x, gamma, beta]: [&Tensor; 3],
        _y: &Tensor,
        gy: &Tensor,
    ) -> Result<[Tensor; 3]> {
        self.gradients::<T>(x, gamma, beta, gy)
    }
}

/// Training-mode batch norm of `x` (N, C, ...) by its own statistics, then `act`; `gamma`,
/// `beta` (C). Differentiable in all three. Also returns each channel's batch mean and biased
/// variance (for the caller's running statistics). f32 or f64.
pub fn batch_norm_act_train(
    x: &Tensor,
    gamma: &Tensor,
    beta: &Tensor,
    eps: f64,
    act: Act,
) -> Result<(Tensor, Vec<(f64, f64)>)> {
    let x = x.contiguous()?;
    let (n, c, _) = ncp(x.shape())?;
    let y = x.apply_op3(
        &gamma.contiguous()?,
        &beta.contiguous()?,
        Op3(BatchNormActTrain { eps, act }),
    )?;
    let stats = if x.elem_count() == 0 {
        vec![(0.0, 0.0); c]
    } else {
        match x.dtype() {
            candle_core::DType::F32 => channel_stats(&to_vec::<f32>(&x)?, n, c),
            _ => channel_stats(&to_vec::<f64>(&x)?, n, c),
        }
    };
    Ok((y, stats))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ops::testutil::{
        assert_close, bn_cases, bn_inputs, candle_bn_train, fd_check, rand_tensor, values_f64,
    };
    use candle_core::{DType, Var};

    /// candle's batch norm in training mode then the activation: the values, the gradients of
    /// `sum(y * r)` for x, gamma, beta, and the batch norm's running mean and variance after it.
    fn candle_reference(
        x: &Tensor,
        g: &Tensor,
        b: &Tensor,
        r: &Tensor,
        act: Act,
    ) -> (Vec<f64>, [Vec<f64>; 3], [Vec<f64>; 2]) {
        let xv = Var::from_tensor(x).unwrap();
        let (y, bn, [gv, bv]) = candle_bn_train(xv.as_tensor(), g, b, act);
        let grads = y.mul(r).unwrap().sum_all().unwrap().backward().unwrap();
        let grad = |v: &Var| values_f64(grads.get(v.as_tensor()).unwrap());
        (
            values_f64(&y),
            [grad(&xv), grad(&gv), grad(&bv)],
            [values_f64(bn.running_mean()), values_f64(bn.running_var())],
        )
    }

    #[test]
    fn values_and_gradients_equal_candle_batch_norm_in_training_mode() {
        // Also one value per channel (a zero variance).
        for (shape, act) in bn_cases()
            .into_iter()
            .chain([(vec![1, 2, 1, 1], Act::Leaky(0.1))])
        {
            let [x, g, b] = bn_inputs(&shape, 1);
            let r = rand_tensor(&shape, 4, DType::F64);
            let (want, want_g, _) = candle_reference(&x, &g, &b, &r, act);
            let (gx, gg, gb) = (
                Var::from_tensor(&x).unwrap(),
                Var::from_tensor(&g).unwrap(),
                Var::from_tensor(&b).unwrap(),
            );
            let (y, _) =
                batch_norm_act_train(gx.as_tensor(), gg.as_tensor(), gb.as_tensor(), 1e-5, act)
                    .unwrap();
            assert_close(&values_f64(&y), &want, 1e-9, &format!("{shape:?} values"));
            let grads = y.mul(&r).unwrap().sum_all().unwrap().backward().unwrap();
            for (v, (want, what)) in [&gx, &gg, &gb]
                .iter()
                .zip(want_g.iter().zip(["x", "gamma", "beta"]))
            {
                let got = values_f64(grads.get(v.as_tensor()).unwrap());
                assert_close(&got, want, 1e-8, &format!("{shape:?} d/d{what}"));
            }
        }
    }

    #[test]
    fn gradients_match_finite_differences() {
        let x = ((rand_tensor(&[2, 3, 4, 5], 7, DType::F64) * 2.0).unwrap() + 0.3).unwrap();
        let g = rand_tensor(&[3], 8, DType::F64);
        let b = rand_tensor(&[3], 9, DType::F64);
        for act in [Act::None, Act::Leaky(0.2)] {
            fd_check(
                &[x.clone(), g.clone(), b.clone()],
                |t| Ok(batch_norm_act_train(&t[0], &t[1], &t[2], 1e-5, act)?.0),
                1e-6,
                "batch norm train",
            );
        }
    }

    #[test]
    fn returns_the_batch_statistics_candle_updates_its_running_values_with() {
        let shape = [2, 3, 5, 7];
        let [x, g, b] = bn_inputs(&shape, 11);
        let r = rand_tensor(&shape, 14, DType::F64);
        let (_, _, [rm, rv]) = candle_reference(&x, &g, &b, &r, Act::None);
        let (_, stats) = batch_norm_act_train(&x, &g, &b, 1e-5, Act::None).unwrap();
        let m = (2 * 5 * 7) as f64;
        // From candle's initial values (mean 0, variance 1) with momentum 0.1.
        let mean: Vec<f64> = stats.iter().map(|s| 0.1 * s.0).collect();
        let var: Vec<f64> = stats
            .iter()
            .map(|s| 0.9 + 0.1 * s.1 * m / (m - 1.0))
            .collect();
        assert_close(&mean, &rm, 1e-12, "running mean");
        assert_close(&var, &rv, 1e-12, "running variance");
    }

    #[test]
    fn f32_equals_f64() {
        let [x, g, b] = bn_inputs(&[1, 4, 6, 9], 21);
        let want = values_f64(
            &batch_norm_act_train(&x, &g, &b, 1e-5, Act::Leaky(0.2))
                .unwrap()
                .0,
        );
        let f = |t: &Tensor| t.to_dtype(DType::F32).unwrap();
        let got = values_f64(
            &batch_norm_act_train(&f(&x), &f(&g), &f(&b), 1e-5, Act::Leaky(0.2))
                .unwrap()
                .0,
        );
        assert_close(&got, &want, 1e-5, "f32");
    }
}
