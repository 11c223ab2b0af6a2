//! Batch norm by the statistics of the batch being run, then the activation, for inference
//! ([`crate::net::NormStats::Batch`]): what `candle_nn::BatchNorm` computes in training mode
//! (per channel, over the batch and every spatial position, the biased variance), without
//! touching the running statistics and without a backward pass (training's differentiable twin
//! is [`super::batch_norm_act_train`]).
//!
//! In place, in two passes over each channel (the sums, then the affine and the activation),
//! channels in parallel on rayon's pool (see [`super::add`] for why not candle's element-wise
//! ops). In place because a new output costs more than the arithmetic: a fresh 7.6 MB buffer
//! (conv1's output at 1248x384) took 9 ms to copy into on the AMD EPYC, its page faults, against
//! about 1 ms for the two passes.

use super::Act;
use super::float::{Float, contiguous_mut};
use candle_core::{CpuStorage, DType, InplaceOp1, Layout, Result, Tensor};
use rayon::prelude::*;

/// `act(gamma * (x - mean) / sqrt(var + eps) + beta)` for `x` (N, C, ...) with the mean and the
/// biased variance of each channel over N and the remaining axes; `gamma`, `beta` (C). f32 or
/// f64; not differentiable. Overwrites `x`'s storage and returns it: pass a tensor nothing else
/// reads (a convolution's fresh output).
pub fn batch_norm_act(
    x: Tensor,
    gamma: &Tensor,
    beta: &Tensor,
    eps: f64,
    act: Act,
) -> Result<Tensor> {
    let dims = x.dims();
    if dims.len() < 2 {
        candle_core::bail!("batch_norm_act: input {dims:?} has no channel axis");
    }
    let c = dims[1];
    let vec = |t: &Tensor| -> Result<Vec<f64>> { t.to_dtype(DType::F64)?.flatten_all()?.to_vec1() };
    let (gamma, beta) = (vec(gamma)?, vec(beta)?);
    if gamma.len() != c || beta.len() != c {
        candle_core::bail!(
            "batch_norm_act: {c} channels, gamma has {}, beta {}",
            gamma.len(),
            beta.len()
        );
    }
    let x = x.contiguous()?;
    x.inplace_op1(&BatchNormAct {
        gamma,
        beta,
        eps,
        act,
        n: dims[0],
        c,
    })?;
    Ok(x)
}

struct BatchNormAct {
    gamma: Vec<f64>,
    beta: Vec<f64>,
    eps: f64,
    act: Act,
    n: usize,
    c: usize,
}

impl InplaceOp1 for BatchNormAct {
    fn name(&self) -> &'static str {
        "gousm-batch-norm-act"
    }

    fn cpu_fwd(&self, storage: &mut CpuStorage, layout: &Layout) -> Result<()> {
        match storage {
            CpuStorage::F32(_) => self.run::<f32>(storage, layout),
            CpuStorage::F64(_) => self.run::<f64>(storage, layout),
            _ => candle_core::bail!("batch_norm_act: unsupported dtype (f32, f64 only)"),
        }
    }
}

/// Lanes of the partial sums: independent accumulators, so that the order of the additions
/// does not depend on the length (the compiler leaves this loop scalar on x86-64, seen in
/// `perf annotate`; an AVX2 version of the same lanes gave no measurable gain).
const LANES: usize = 16;
/// Elements summed in the lanes (type `T`) before they are added into f64 totals.
const BLOCK: usize = 4096;

impl BatchNormAct {
    fn run<T: Float>(&self, storage: &mut CpuStorage, layout: &Layout) -> Result<()> {
        let v = contiguous_mut::<T>(storage, layout, "batch_norm_act")?;
        let (n, c) = (self.n, self.c);
        if n == 0 || c == 0 || v.is_empty() {
            return Ok(());
        }
        let affine = channel_affine(v, n, c, &self.gamma, &self.beta, self.eps);
        let plane = v.len() / (n * c);
        let act = self.act;
        v.par_chunks_mut(plane).enumerate().for_each(|(i, p)| {
            let (s, t) = affine[i % c];
            #[cfg(target_arch = "x86_64")]
            if avx2_fma_available() {
                // SAFETY: AVX2 and FMA detected.
                return unsafe { apply_avx2(p, s, t, act) };
            }
            apply(p, s, t, act);
        });
        Ok(())
    }
}

/// Per channel of `v` (N, C, ...) contiguous, the `(scale, shift)` that batch norm by `v`'s own
/// statistics applies: `gamma / sqrt(var + eps)` and `beta - mean * scale`, with the mean and the
/// biased variance of [`channel_stats`]. (The int8 forward's twin, on its channels-last scratch,
/// is `crate::quant::norm`.)
pub(crate) fn channel_affine<T: Float>(
    v: &[T],
    n: usize,
    c: usize,
    gamma: &[f64],
    beta: &[f64],
    eps: f64,
) -> Vec<(T, T)> {
    if n == 0 || c == 0 || v.is_empty() {
        return vec![(T::ZERO, T::ZERO); c];
    }
    channel_stats(v, n, c)
        .into_iter()
        .enumerate()
        .map(|(ch, (mean, var))| {
            let scale = gamma[ch] / (var + eps).sqrt();
            (T::of(scale), T::of(beta[ch] - mean * scale))
        })
        .collect()
}

/// Per channel of `v` (N, C, ...) contiguous, non-empty: the mean and the biased variance over
/// N and the remaining axes. Channels in parallel.
pub(crate) fn channel_stats<T: Float>(v: &[T], n: usize, c: usize) -> Vec<(f64, f64)> {
    let plane = v.len() / (n * c);
    let count = (n * plane) as f64;
    (0..c)
        .into_par_iter()
        .map(|ch| {
            // Sums of x - shift (the channel's first value): no cancellation in the variance.
            let shift = v[ch * plane];
            let (mut s, mut q) = (0f64, 0f64);
            for i in 0..n {
                let p = &v[(i * c + ch) * plane..(i * c + ch + 1) * plane];
                let (ps, pq) = sums_dispatch(p, shift);
                s += ps;
                q += pq;
            }
            let (m, var) = (s / count, (q / count - (s / count).powi(2)).max(0.0));
            (m + shift.to_f64(), var)
        })
        .collect()
}

/// Whether the loops here may be compiled for AVX2 + FMA (the crate's baseline is SSE2, half
/// their width): the CPU has both.
pub(crate) fn avx2_fma_available() -> bool {
    super::F32Path::Avx2.is_available()
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn apply_avx2<T: Float>(p: &mut [T], s: T, t: T, act: Act) {
    apply(p, s, t, act)
}

fn sums_dispatch<T: Float>(p: &[T], shift: T) -> (f64, f64) {
    #[cfg(target_arch = "x86_64")]
    if avx2_fma_available() {
        // SAFETY: AVX2 and FMA detected.
        return unsafe { sums_avx2(p, shift) };
    }
    sums(p, shift)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn sums_avx2<T: Float>(p: &[T], shift: T) -> (f64, f64) {
    sums(p, shift)
}

/// `p = act(p * s + t)`, the activation as `max(v, slope * v)` ([`Act::lower_slope`]): a
/// select, no branch, so the loop vectorises.
#[inline(always)]
fn apply<T: Float>(p: &mut [T], s: T, t: T, act: Act) {
    let slope = T::of(act.lower_slope() as f64);
    p.iter_mut().for_each(|y| {
        let v = *y * s + t;
        let w = v * slope;
        *y = if v > w { v } else { w };
    })
}

/// (sum of `x - shift`, sum of its squares) over `p`, in lanes of `T` within blocks, f64 across.
#[inline(always)]
fn sums<T: Float>(p: &[T], shift: T) -> (f64, f64) {
    let (mut s, mut q) = (0f64, 0f64);
    for block in p.chunks(BLOCK) {
        let (mut ls, mut lq) = ([T::ZERO; LANES], [T::ZERO; LANES]);
        let mut chunks = block.chunks_exact(LANES);
        let rest = chunks.remainder();
        for ch in (&mut chunks).chain([rest]) {
            for (k, &x) in ch.iter().enumerate() {
                let d = x - shift;
                ls[k] += d;
                lq[k] += d * d;
            }
        }
        s += ls.iter().map(|v| v.to_f64()).sum::<f64>();
        q += lq.iter().map(|v| v.to_f64()).sum::<f64>();
    }
    (s, q)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ops::testutil::{assert_close, bn_cases, bn_inputs, candle_bn_train, values_f64};
    use candle_core::Device;

    /// The reference: candle's batch norm in training mode (what training runs), then the act.
    fn candle_train_mode(x: &Tensor, g: &Tensor, b: &Tensor, act: Act) -> Vec<f64> {
        values_f64(&candle_bn_train(x, g, b, act).0)
    }

    #[test]
    fn equals_candle_batch_norm_in_training_mode() {
        for (shape, act) in bn_cases() {
            let [x, g, b] = bn_inputs(&shape, 1);
            let want = candle_train_mode(&x, &g, &b, act);
            let got = values_f64(&batch_norm_act(x.copy().unwrap(), &g, &b, 1e-5, act).unwrap());
            assert_close(&got, &want, 1e-9, "batch_norm_act f64");
            let xf = x.to_dtype(DType::F32).unwrap();
            let got = values_f64(&batch_norm_act(xf, &g, &b, 1e-5, act).unwrap());
            assert_close(&got, &want, 1e-4, "batch_norm_act f32");
        }
    }

    #[test]
    fn normalises_each_channel_to_its_affine() {
        // gamma 2, beta -1 on a channel of values 1..=4 (mean 2.5, variance 1.25).
        let x = Tensor::new(&[[[1f64, 2.0], [3.0, 4.0]]], &Device::Cpu)
            .unwrap()
            .unsqueeze(0)
            .unwrap();
        let g = Tensor::new(&[2f64], &Device::Cpu).unwrap();
        let b = Tensor::new(&[-1f64], &Device::Cpu).unwrap();
        let got = values_f64(&batch_norm_act(x.copy().unwrap(), &g, &b, 0.0, Act::None).unwrap());
        let s = 2.0 / 1.25f64.sqrt();
        let want: Vec<f64> = [1.0, 2.0, 3.0, 4.0]
            .iter()
            .map(|v| (v - 2.5) * s - 1.0)
            .collect();
        assert_close(&got, &want, 1e-12, "hand-computed");
        let bad = Tensor::new(&[1f64, 2.0], &Device::Cpu).unwrap();
        assert!(batch_norm_act(x, &bad, &b, 0.0, Act::None).is_err());
    }
}
