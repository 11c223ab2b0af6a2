//! The f32 layers of the network (paper Sec 4.2): convolution + batch norm + activation, 2-D and
//! 3-D, built from its [`ConvSpec`]; the semi-global aggregation's scalars.

use super::config::NormStats;
use super::spec::{ConvSpec, Dims, Norm, SemiGlobalParams};
use crate::ops::{self, Act, Conv2dCfg, Conv3dCfg};
use candle_core::{Result, Tensor};
use candle_nn::{BatchNorm, BatchNormConfig, Init, ModuleT, VarBuilder};

/// `act(bn(conv(x)))`, or `act(conv(x) + bias)` without batch norm.
///
/// Training (`train = true`): the convolution, candle's `BatchNorm::forward_t` (batch statistics,
/// running statistics updated) and the activation as separate differentiable ops. Evaluation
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
                    eps: 1e-5,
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
                let mean = bn.running_mean().detach();
                let var = bn.running_var().detach();
                let s = (var + bn.eps())?.sqrt()?.recip()?;
                let (s, beta) = match bn.weight_and_bias() {
                    Some((g, b)) => (s.mul(g)?, b.clone()),
                    None => (s, mean.zeros_like()?),
                };
                let mut wshape = vec![self.out_channels];
                wshape.resize(self.weight.rank(), 1);
                let w = self.weight.broadcast_mul(&s.reshape(wshape)?)?;
                let b = (beta - mean.mul(&s)?)?;
                Ok((w, b))
            }
        }
    }

    pub(crate) fn forward_t(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        match (&self.bn, train) {
            (Some(bn), true) => {
                let y = self.conv(x, &self.weight, None, Act::None)?;
                let y = bn.forward_t(&y, true)?;
                match self.act {
                    Act::None => Ok(y),
                    Act::Relu => y.relu(),
                    Act::Leaky(s) => candle_nn::ops::leaky_relu(&y, s as f64),
                }
            }
            (Some(bn), false) if self.stats == NormStats::Batch => {
                let y = self.conv(x, &self.weight, None, Act::None)?;
                let (g, b) = bn.weight_and_bias().ok_or_else(|| {
                    candle_core::Error::Msg("batch norm without affine parameters".into())
                })?;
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
