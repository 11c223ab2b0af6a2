//! The f32 layers of the network (paper Sec 4.2): convolution + batch norm + activation, 2-D and
//! 3-D, built from its [`ConvSpec`]; the semi-global aggregation's scalars.

use super::config::NormStats;
use super::spec::{ConvSpec, Dims, Norm, SemiGlobalParams};
use crate::ops::{self, Act, Conv2dCfg, Conv3dCfg};
use candle_core::{Result, Tensor};
use candle_nn::{BatchNorm, BatchNormConfig, Init, VarBuilder};

/// `act(bn(conv(x)))`, or `act(conv(x) + bias)` without batch norm.
///
/// Training (`train = true`): the convolution, then batch norm by the batch's statistics and the
/// activation as one differentiable op ([`ops::batch_norm_act_train`]; the running statistics
/// updated as candle's `BatchNorm::forward_t` updates them). Evaluation
/// with [`NormStats::Running`]: the batch norm (running statistics, detached) is folded into the
/// convolution's weights and bias, and the activation fused, so the whole layer is one pass
/// (still differentiable in the weights). With [`NormStats::Batch`]: the convolution, then
/// [`ops::batch_norm_act`] (the batch's statistics, as in training; no gradient).
#[derive(Clone, Debug)]
pub(crate) struct ConvBn {
    weight: Tensor,
    bias: Option<Tensor>,
    bn: Option<BatchNorm>,
    /// Where the batch norm takes its statistics in evaluation.
    stats: NormStats,
    geom: Geometry,
    act: Act,
    out_channels: usize,
}

#[derive(Clone, Copy, Debug)]
enum Geometry {
    D2(Conv2dCfg),
    D3(Conv3dCfg),
}

fn kaiming(fan_in: usize) -> Init {
    Init::Randn {
        mean: 0.0,
        stdev: (2.0 / fan_in as f64).sqrt(),
    }
}

impl ConvBn {
    /// The layer `spec` describes, its tensors under `vb` (`vb` at the root: the spec's name
    /// is the full prefix).
    pub(crate) fn new(vb: VarBuilder, spec: &ConvSpec) -> Result<Self> {
        let vb = vb.pp(&spec.name);
        let (cin, cout) = (spec.cin, spec.cout);
        let k = spec.kernel_dims();
        let fan_in = cin * k.iter().product::<usize>();
        let weight = vb.get_with_hints(spec.weight_shape(), "weight", kaiming(fan_in))?;
        let (bias, bn, stats) = match spec.norm {
            Norm::BatchNorm(stats) => {
                let cfg = BatchNormConfig {
                    eps: BN_EPS,
                    remove_mean: true,
                    affine: true,
                    momentum: 0.1,
                };
                let bn = candle_nn::batch_norm(cout, cfg, vb.pp("bn"))?;
                (None, Some(bn), stats)
            }
            Norm::Bias => (
                Some(vb.get_with_hints(cout, "bias", Init::Const(0.0))?),
                None,
                NormStats::Running,
            ),
        };
        let (s, p, d) = (spec.stride, spec.padding(), spec.dilation);
        let geom = match spec.dims {
            Dims::D2 => Geometry::D2(Conv2dCfg {
                stride: (s, s),
                padding: (p, p),
                dilation: (d, d),
            }),
            Dims::D3 => Geometry::D3(Conv3dCfg {
                stride: [s; 3],
                padding: [p; 3],
                dilation: [d; 3],
            }),
        };
        Ok(Self {
            weight,
            bias,
            bn,
            stats,
            geom,
            act: spec.act,
            out_channels: cout,
        })
    }

    fn conv(&self, x: &Tensor, w: &Tensor, b: Option<&Tensor>, act: Act) -> Result<Tensor> {
        match self.geom {
            Geometry::D2(c) => ops::conv2d_act(x, w, b, c, act),
            Geometry::D3(c) => ops::conv3d_act(x, w, b, c, act),
        }
    }

    /// Weight and bias with the batch norm's running statistics folded in.
    pub(crate) fn folded(&self) -> Result<(Tensor, Tensor)> {
        match &self.bn {
            None => Ok((
                self.weight.clone(),
                match &self.bias {
                    Some(b) => b.clone(),
                    None => {
                        Tensor::zeros(self.out_channels, self.weight.dtype(), self.weight.device())?
                    }
                },
            )),
            Some(bn) => {
                let (g, b) = affine(bn)?;
                let (mean, var) = (bn.running_mean().detach(), bn.running_var().detach());
                fold_batch_norm(&self.weight, g, b, &mean, &var, bn.eps())
            }
        }
    }

    pub(crate) fn forward_t(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        match (&self.bn, train) {
            (Some(bn), true) => {
                let y = self.conv(x, &self.weight, None, Act::None)?;
                let (g, b) = affine(bn)?;
                let (y, stats) = ops::batch_norm_act_train(&y, g, b, bn.eps(), self.act)?;
                let count = y.elem_count() / self.out_channels.max(1);
                update_running_stats(bn, &stats, count)?;
                Ok(y)
            }
            (Some(bn), false) if self.stats == NormStats::Batch => {
                let y = self.conv(x, &self.weight, None, Act::None)?;
                let (g, b) = affine(bn)?;
                ops::batch_norm_act(y, &g.detach(), &b.detach(), bn.eps(), self.act)
            }
            (Some(_), false) => {
                let (w, b) = self.folded()?;
                self.conv(x, &w, Some(&b), self.act)
            }
            (None, _) => self.conv(x, &self.weight, self.bias.as_ref(), self.act),
        }
    }
}

/// The epsilon of every batch norm (candle's and PyTorch's default).
pub(crate) const BN_EPS: f64 = 1e-5;

/// `w` and a bias with an affine batch norm of fixed statistics folded in (`gamma`, `beta`,
/// `mean`, `var` per output channel): the convolution by them equals the batch norm (eval mode)
/// of the convolution by `w`.
pub(crate) fn fold_batch_norm(
    w: &Tensor,
    gamma: &Tensor,
    beta: &Tensor,
    mean: &Tensor,
    var: &Tensor,
    eps: f64,
) -> Result<(Tensor, Tensor)> {
    let s = (var + eps)?.sqrt()?.recip()?.mul(gamma)?;
    let mut shape = vec![w.dim(0)?];
    shape.resize(w.rank(), 1);
    let wf = w.broadcast_mul(&s.reshape(shape)?)?;
    let bf = (beta - mean.mul(&s)?)?;
    Ok((wf, bf))
}

/// The batch norm's `(gamma, beta)` (every batch norm here is affine).
fn affine(bn: &BatchNorm) -> Result<(&Tensor, &Tensor)> {
    bn.weight_and_bias()
        .ok_or_else(|| candle_core::Error::Msg("batch norm without affine parameters".into()))
}

/// The running statistics after a training step, as `candle_nn::BatchNorm` updates them:
/// `(1 - momentum) running + momentum batch`, the variance unbiased over the `count` values of
/// each channel.
fn update_running_stats(bn: &BatchNorm, stats: &[(f64, f64)], count: usize) -> Result<()> {
    let m = bn.momentum();
    let unbias = if count > 1 {
        count as f64 / (count as f64 - 1.0)
    } else {
        1.0
    };
    for (running, batch) in [
        (
            bn.running_mean(),
            stats.iter().map(|s| s.0).collect::<Vec<_>>(),
        ),
        (
            bn.running_var(),
            stats.iter().map(|s| s.1 * unbias).collect(),
        ),
    ] {
        let batch = Tensor::new(batch, running.device())?.to_dtype(running.dtype())?;
        let next = ((running.detach() * (1.0 - m))? + (batch * m)?)?;
        // The running values are candle variables: this writes the batch norm's own storage.
        candle_core::Var::from_tensor(running)?.set(&next)?;
    }
    Ok(())
}

/// The semi-global aggregation of the score volume with its learned scalars (see
/// [`SemiGlobalParams`] for how they are stored).
#[derive(Clone, Debug)]
pub(crate) struct SemiGlobal {
    gain: Tensor,
    penalties: Tensor,
}

impl SemiGlobal {
    /// The tensors under `vb` (at the root). A fresh network's values are set by
    /// `crate::net::build` ([`SemiGlobalParams::INITIAL`]).
    pub(crate) fn new(vb: VarBuilder) -> Result<Self> {
        let [(gain, gs), (pen, ps)] = SemiGlobalParams::tensors();
        Ok(Self {
            gain: vb.get_with_hints(gs, &gain, Init::Const(0.0))?,
            penalties: vb.get_with_hints(ps, &pen, Init::Const(0.0))?,
        })
    }

    /// `score + gain * A(score; P1, P2)` for a score volume (B, D, H, W); differentiable in the
    /// scores and the three scalars.
    pub(crate) fn forward(&self, score: &Tensor) -> Result<Tensor> {
        let k = SemiGlobalParams::SCALE;
        let penalties = (&self.penalties * k)?.relu()?;
        let a = ops::semi_global(score, &penalties)?;
        score + a.broadcast_mul(&(&self.gain * k)?)?
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::net::{GousmConfig, NetSpec};
    use crate::ops::testutil::{assert_close, rand_tensor, values_f64};
    use candle_core::{DType, Device};
    use candle_nn::{ModuleT, VarMap};

    #[test]
    fn training_forward_is_candle_batch_norm_then_the_activation() {
        // A 2-D layer (leaky ReLU) and a 3-D one (leaky ReLU) of a tiny network: the values, the
        // weight gradient and the running statistics after two steps equal the composed form
        // (convolution, candle_nn's BatchNorm::forward_t in training mode, candle's leaky ReLU).
        let net = NetSpec::new(&GousmConfig::tiny());
        let chains = net.chains();
        for (spec, shape) in [
            (chains[0][0], vec![2, 3, 9, 10]),
            (chains[1][0], vec![1, 2, 4, 5, 6]),
        ] {
            let vm = VarMap::new();
            let layer =
                ConvBn::new(VarBuilder::from_varmap(&vm, DType::F64, &Device::Cpu), spec).unwrap();
            let bn_ref = candle_nn::batch_norm(
                spec.cout,
                BatchNormConfig {
                    eps: BN_EPS,
                    remove_mean: true,
                    affine: true,
                    momentum: 0.1,
                },
                VarBuilder::from_varmap(&VarMap::new(), DType::F64, &Device::Cpu),
            )
            .unwrap();
            let (g, b) = affine(layer.bn.as_ref().unwrap()).unwrap();
            let (g_ref, b_ref) = affine(&bn_ref).unwrap();
            candle_core::Var::from_tensor(g_ref)
                .unwrap()
                .set(&rand_tensor(&[spec.cout], 3, DType::F64))
                .unwrap();
            candle_core::Var::from_tensor(b_ref)
                .unwrap()
                .set(&rand_tensor(&[spec.cout], 4, DType::F64))
                .unwrap();
            candle_core::Var::from_tensor(g)
                .unwrap()
                .set(g_ref)
                .unwrap();
            candle_core::Var::from_tensor(b)
                .unwrap()
                .set(b_ref)
                .unwrap();
            let Act::Leaky(slope) = spec.act else {
                panic!("{}: not leaky", spec.name)
            };
            for step in 0..2 {
                let x = rand_tensor(&shape, 10 + step, DType::F64);
                let got = layer.forward_t(&x, true).unwrap();
                let conv = layer.conv(&x, &layer.weight, None, Act::None).unwrap();
                let want = candle_nn::ops::leaky_relu(
                    &bn_ref.forward_t(&conv, true).unwrap(),
                    slope as f64,
                )
                .unwrap();
                let what = format!("{} step {step}", spec.name);
                assert_close(
                    &values_f64(&got),
                    &values_f64(&want),
                    1e-9,
                    &format!("{what} values"),
                );
                let r = rand_tensor(got.dims(), 20 + step, DType::F64);
                let gw = |y: &Tensor| {
                    values_f64(
                        y.mul(&r)
                            .unwrap()
                            .sum_all()
                            .unwrap()
                            .backward()
                            .unwrap()
                            .get(&layer.weight)
                            .unwrap(),
                    )
                };
                assert_close(
                    &gw(&got),
                    &gw(&want),
                    1e-8,
                    &format!("{what} weight gradient"),
                );
                let bn = layer.bn.as_ref().unwrap();
                assert_close(
                    &values_f64(bn.running_mean()),
                    &values_f64(bn_ref.running_mean()),
                    1e-12,
                    &format!("{what} running mean"),
                );
                assert_close(
                    &values_f64(bn.running_var()),
                    &values_f64(bn_ref.running_var()),
                    1e-12,
                    &format!("{what} running variance"),
                );
            }
        }
    }
}
