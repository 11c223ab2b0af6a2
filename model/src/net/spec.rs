//! The one description of the network (paper Sec 4.2, Tables 4-5; departures in [`crate::net`]):
//! every convolution of a [`GousmConfig`] with its tensor name, geometry, normalisation,
//! activation and residual, grouped as the forward pass uses them ([`Layout`]).
//!
//! Everything else follows from [`NetSpec::new`]: the f32 modules ([`super::Gousm`] maps each
//! [`ConvSpec`] to a conv-BN layer), the int8 layer list and graph ([`crate::quant::QuantGousm`]
//! maps it to layer indices), the MAC count ([`super::macs`]) and the tensor names
//! ([`super::tensor_names`], [`ConvSpec::tensors`]). A width changed in a preset therefore
//! changes all of them; a new layer is one entry here plus its use in each forward pass.

use super::config::{GousmConfig, NormStats};
use crate::ops::Act;

/// 2-D convolution over an image, or 3-D over the (levels, H, W) cost volume.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Dims {
    D2,
    D3,
}

/// What follows the convolution before the activation.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Norm {
    /// Batch norm (`NAME.bn.{weight,bias,running_mean,running_var}`), no conv bias; at
    /// inference with these statistics.
    BatchNorm(NormStats),
    /// A conv bias (`NAME.bias`), no batch norm.
    Bias,
}

/// What the layer's output is added to.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Residual {
    /// Nothing.
    None,
    /// The input of its residual block, after the activation (`x + block(x)`, no
    /// post-activation): the second conv of a feature residual block, an atrous block's conv.
    BlockInput,
    /// The upsampled disparity, then ReLU (`relu(up + residual)`): a refinement's conv_out.
    DisparityRelu,
}

/// The tensors of a batch norm, `NAME.bn.{..}`: gamma, beta and the running statistics.
pub const BN_TENSORS: [&str; 4] = ["weight", "bias", "running_mean", "running_var"];

/// One convolution.
#[derive(Clone, Debug, PartialEq)]
pub struct ConvSpec {
    /// Tensor prefix: `NAME.weight`, `NAME.bias` or `NAME.bn.*` (f32), `NAME.weight_q` ... (int8).
    pub name: String,
    pub dims: Dims,
    pub cin: usize,
    pub cout: usize,
    /// Kernel size along every axis (odd).
    pub kernel: usize,
    pub stride: usize,
    pub dilation: usize,
    pub norm: Norm,
    pub act: Act,
    pub residual: Residual,
    /// Resolution of the output, 1/`factor` of the padded input (the 3-D layers: 1/8, times the
    /// cost volume's levels).
    pub factor: usize,
}

impl ConvSpec {
    fn d2(name: String, cin: usize, cout: usize, kernel: usize, factor: usize) -> Self {
        Self {
            name,
            dims: Dims::D2,
            cin,
            cout,
            kernel,
            stride: 1,
            dilation: 1,
            norm: Norm::BatchNorm(NormStats::Running),
            act: Act::None,
            residual: Residual::None,
            factor,
        }
    }

    fn leaky(mut self, slope: f32) -> Self {
        self.act = Act::Leaky(slope);
        self
    }

    /// The last conv of a part: a conv bias, no batch norm, no activation.
    fn head(mut self) -> Self {
        self.norm = Norm::Bias;
        self.act = Act::None;
        self
    }

    /// A conv bias in place of the batch norm when `yes`.
    fn biased_if(mut self, yes: bool) -> Self {
        if yes {
            self.norm = Norm::Bias;
        }
        self
    }

    fn residual(mut self, r: Residual) -> Self {
        self.residual = r;
        self
    }

    /// "Same" padding: `dilation * (kernel - 1) / 2` on every side.
    pub fn padding(&self) -> usize {
        self.dilation * (self.kernel - 1) / 2
    }

    /// The kernel's size per axis (2 values for 2-D, 3 for 3-D).
    pub fn kernel_dims(&self) -> Vec<usize> {
        match self.dims {
            Dims::D2 => vec![self.kernel; 2],
            Dims::D3 => vec![self.kernel; 3],
        }
    }

    /// Shape of `NAME.weight`: (cout, cin, kernel...).
    pub fn weight_shape(&self) -> Vec<usize> {
        let mut s = vec![self.cout, self.cin];
        s.extend(self.kernel_dims());
        s
    }

    /// The f32 tensors of this layer (names and shapes), as saved in a safetensors file.
    pub fn tensors(&self) -> Vec<(String, Vec<usize>)> {
        let n = &self.name;
        let mut v = vec![(format!("{n}.weight"), self.weight_shape())];
        match self.norm {
            Norm::Bias => v.push((format!("{n}.bias"), vec![self.cout])),
            Norm::BatchNorm(_) => {
                for t in BN_TENSORS {
                    v.push((format!("{n}.bn.{t}"), vec![self.cout]));
                }
            }
        }
        v
    }

    /// Multiply-accumulates for one image (batch 1) padded to `hp` x `wp`, `levels` disparity
    /// levels in the cost volume.
    pub fn macs(&self, hp: usize, wp: usize, levels: usize) -> u64 {
        let px = ((hp / self.factor) * (wp / self.factor)) as u64;
        let (taps, depth) = match self.dims {
            Dims::D2 => (self.kernel * self.kernel, 1),
            Dims::D3 => (self.kernel.pow(3), levels),
        };
        px * depth as u64 * taps as u64 * (self.cin * self.cout) as u64
    }
}

/// Siamese feature extractor (Table 4, conv1..conv4), run on both views in one batch.
#[derive(Clone, Debug, PartialEq)]
pub struct Features<L> {
    /// conv1..conv3, 5x5 stride 2: outputs at 1/2, 1/4, 1/8.
    pub down: [L; 3],
    /// Residual blocks at 1/8, `x + conv2(conv1(x))`.
    pub res: Vec<[L; 2]>,
    /// conv4: the features the cost volume correlates.
    pub out: L,
}

/// 3-D aggregation of the cost volume down to one channel (Table 4, 3dconv1..5).
#[derive(Clone, Debug, PartialEq)]
pub struct Aggregation<L> {
    pub layers: Vec<L>,
    pub out: L,
    /// Whether the score volume then goes through the semi-global aggregation (its tensors:
    /// [`SemiGlobalParams`]).
    pub semi_global: bool,
}

/// The learned scalars of the semi-global aggregation (not in the paper, see [`crate::net`];
/// the op: [`crate::ops::semi_global`]): the scores become `s + gain * A(s; P1, P2)`.
///
/// Stored as `1 / SCALE` of the values used (the penalties also clamped at 0), so that an
/// optimiser's steps, about the learning rate each for RMSprop, move these three scalars
/// `SCALE` times faster than a weight: a fine-tuning run of a few thousand steps can take
/// them to their scale.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct SemiGlobalParams {
    pub gain: f32,
    pub penalties: [f32; 2],
}

impl SemiGlobalParams {
    /// Tensor of the gain, shape `[1]`.
    pub const GAIN: &'static str = "aggregation.semi_global.gain";
    /// Tensor of the penalties `[P1, P2]`, shape `[2]`.
    pub const PENALTIES: &'static str = "aggregation.semi_global.penalties";
    /// Stored value x SCALE = value used.
    pub const SCALE: f64 = 32.0;
    /// Where a network starts (values used): gain 1, P1 2 and P2 8 in score units, the best
    /// of a small grid on the default weights' selection scenes, where it lowered D1 untrained
    /// (see `model/weights/README.md`; from gain 0, which leaves the scores unchanged, the
    /// gain took 500 steps to reach 0.14).
    pub const INITIAL: Self = Self {
        gain: 1.0,
        penalties: [2.0, 8.0],
    };

    /// Names and shapes of the tensors.
    pub fn tensors() -> [(String, Vec<usize>); 2] {
        [
            (Self::GAIN.to_string(), vec![1]),
            (Self::PENALTIES.to_string(), vec![2]),
        ]
    }

    /// The stored values of tensor `name` at [`Self::INITIAL`] (None: not one of them).
    pub fn initial_stored(name: &str) -> Option<Vec<f32>> {
        let i = Self::INITIAL;
        let v = match name {
            Self::GAIN => vec![i.gain],
            Self::PENALTIES => i.penalties.to_vec(),
            _ => return None,
        };
        Some(v.into_iter().map(|x| x / Self::SCALE as f32).collect())
    }

    /// The values used, from the stored ones.
    pub fn from_stored(gain: f32, penalties: [f32; 2]) -> Self {
        let k = Self::SCALE as f32;
        Self {
            gain: gain * k,
            penalties: penalties.map(|p| (p * k).max(0.0)),
        }
    }
}

/// One refinement stage (Table 4 bilinear/concat/atrous rows, Table 5).
#[derive(Clone, Debug, PartialEq)]
pub struct Refine<L> {
    /// The conv of [`Features::down`] whose left-view output joins this stage's input (conv2 at
    /// 1/4, conv1 at 1/2, none at full resolution).
    pub tap: Option<usize>,
    /// Offsets of the local correlation on either side (0: none): of the tapped features of
    /// both views, or of the images at full resolution ([`crate::ops::warp_correlation`]).
    pub corr_radius: usize,
    /// Reads the concatenation (disparity / max_disp, the tapped features, the left image, the
    /// local correlation).
    pub conv_in: L,
    /// Atrous blocks, `x + conv_dilated(x)`.
    pub blocks: Vec<L>,
    /// Convex upsampling ([`crate::ops::convex_refine`]): `conv_out` gives the residual, a gate
    /// and 9 neighbour logits, no residual sum of its own.
    pub convex: bool,
    /// The 1-channel residual added to the upsampled disparity (convex: the
    /// [`crate::ops::CONVEX_CHANNELS`] of [`crate::ops::convex_refine`]).
    pub conv_out: L,
}

/// The network's parts, each layer an `L`: [`ConvSpec`] for the description ([`NetSpec`]), the
/// f32 conv layers in [`super::Gousm`], layer indices in the int8 graph.
#[derive(Clone, Debug, PartialEq)]
pub struct Layout<L> {
    pub features: Features<L>,
    pub aggregation: Aggregation<L>,
    /// At 1/4, 1/2 and full resolution (stages 1, 2, 3).
    pub refine: [Refine<L>; 3],
}

/// The description of a configuration.
pub type NetSpec = Layout<ConvSpec>;

/// Input channels of a refinement stage: the upsampled disparity (1), the features tapped from
/// the extractor (`tap_channels`), the left image (3), then the local correlation
/// (`corr_channels`, last: a network grown from one without it keeps the meaning of the others).
pub fn refine_input_channels(tap_channels: usize, corr_channels: usize) -> usize {
    1 + tap_channels + 3 + corr_channels
}

impl NetSpec {
    /// The layers of `cfg` (assumed valid, see [`GousmConfig::validate`]).
    pub fn new(cfg: &GousmConfig) -> Self {
        let slope = cfg.leaky_slope;
        let (k, c) = (cfg.feat_kernel, cfg.feat_channels);
        let down_in = [3, c[0], c[1]];
        let down = std::array::from_fn(|i| {
            let mut s = ConvSpec::d2(
                format!("feature.conv{}", i + 1),
                down_in[i],
                c[i],
                k,
                2 << i,
            )
            .leaky(slope);
            s.stride = 2;
            s
        });
        let res = (1..=cfg.res_blocks)
            .map(|i| {
                let conv = |j: usize| {
                    ConvSpec::d2(format!("feature.res{i}.conv{j}"), c[2], c[2], 3, 8).leaky(slope)
                };
                [conv(1), conv(2).residual(Residual::BlockInput)]
            })
            .collect();
        let out = ConvSpec::d2("feature.conv4".into(), c[2], cfg.feat_out, 3, 8).head();
        let features = Features { down, res, out };

        let vol = |name: String, cin: usize, cout: usize| ConvSpec {
            dims: Dims::D3,
            ..ConvSpec::d2(name, cin, cout, 3, 8)
        };
        let mut cin = cfg.groups;
        let mut layers = Vec::new();
        for (i, &co) in cfg.agg_channels.iter().enumerate() {
            layers.push(vol(format!("aggregation.conv{}", i + 1), cin, co).leaky(slope));
            cin = co;
        }
        let out = vol("aggregation.out".into(), cin, 1).head();
        let aggregation = Aggregation {
            layers,
            out,
            semi_global: cfg.semi_global,
        };

        let taps = [Some(1), Some(0), None];
        let refine = std::array::from_fn(|i| {
            let (r, tap) = (&cfg.refine[i], taps[i]);
            let (p, f, w) = (format!("refine{}", i + 1), 4 >> i, r.channels);
            let cin = refine_input_channels(tap.map_or(0, |t| c[t]), r.corr_channels());
            let blocks = r
                .dilations
                .iter()
                .enumerate()
                .map(|(j, &d)| {
                    let mut s = ConvSpec::d2(format!("{p}.atrous{}.conv", j + 1), w, w, 3, f)
                        .leaky(slope)
                        .biased_if(r.no_batch_norm)
                        .residual(Residual::BlockInput);
                    s.dilation = d;
                    s
                })
                .collect();
            Refine {
                tap,
                corr_radius: r.corr_radius,
                conv_in: ConvSpec::d2(format!("{p}.conv_in"), cin, w, 3, f)
                    .leaky(slope)
                    .biased_if(r.no_batch_norm),
                blocks,
                convex: r.convex_upsample,
                conv_out: if r.convex_upsample {
                    ConvSpec::d2(
                        format!("{p}.conv_out"),
                        w,
                        crate::ops::CONVEX_CHANNELS,
                        3,
                        f,
                    )
                    .head()
                } else {
                    ConvSpec::d2(format!("{p}.conv_out"), w, 1, 3, f)
                        .head()
                        .residual(Residual::DisparityRelu)
                },
            }
        });
        let spec = Self {
            features,
            aggregation,
            refine,
        };
        // Every batch norm takes the configuration's statistics at inference.
        spec.map(|s| {
            let mut s = s.clone();
            if let Norm::BatchNorm(_) = s.norm {
                s.norm = Norm::BatchNorm(cfg.norm_stats);
            }
            s
        })
    }
}

impl<L> Layout<L> {
    /// The same layout with every layer mapped by `f`, called in forward order.
    pub fn try_map<M, E>(&self, mut f: impl FnMut(&L) -> Result<M, E>) -> Result<Layout<M>, E> {
        let fe = &self.features;
        let [d0, d1, d2] = &fe.down;
        let down = [f(d0)?, f(d1)?, f(d2)?];
        let mut res = Vec::with_capacity(fe.res.len());
        for [a, b] in &fe.res {
            res.push([f(a)?, f(b)?]);
        }
        let features = Features {
            down,
            res,
            out: f(&fe.out)?,
        };
        let ag = &self.aggregation;
        let aggregation = Aggregation {
            layers: ag.layers.iter().map(&mut f).collect::<Result<_, E>>()?,
            out: f(&ag.out)?,
            semi_global: ag.semi_global,
        };
        let mut stage = |r: &Refine<L>| -> Result<Refine<M>, E> {
            Ok(Refine {
                tap: r.tap,
                corr_radius: r.corr_radius,
                convex: r.convex,
                conv_in: f(&r.conv_in)?,
                blocks: r.blocks.iter().map(&mut f).collect::<Result<_, E>>()?,
                conv_out: f(&r.conv_out)?,
            })
        };
        let [r1, r2, r3] = &self.refine;
        let refine = [stage(r1)?, stage(r2)?, stage(r3)?];
        Ok(Layout {
            features,
            aggregation,
            refine,
        })
    }

    /// The same layout with every layer mapped by `f`, called in forward order.
    pub fn map<M>(&self, mut f: impl FnMut(&L) -> M) -> Layout<M> {
        self.try_map(|l| Ok::<M, std::convert::Infallible>(f(l)))
            .unwrap_or_else(|e| match e {})
    }

    /// The chains of layers that feed each other in order (each layer's input is the previous
    /// one's output): the feature extractor, the aggregation, each refinement stage. The first
    /// layer of a chain reads f32 (images, the cost volume, the refinement's concatenation) and
    /// the last one writes f32 (features to correlate, the score volume, the disparity residual).
    pub fn chains(&self) -> Vec<Vec<&L>> {
        let fe = &self.features;
        let mut feat: Vec<&L> = fe.down.iter().collect();
        feat.extend(fe.res.iter().flatten());
        feat.push(&fe.out);
        let mut agg: Vec<&L> = self.aggregation.layers.iter().collect();
        agg.push(&self.aggregation.out);
        let mut v = vec![feat, agg];
        for r in &self.refine {
            let mut c = vec![&r.conv_in];
            c.extend(&r.blocks);
            c.push(&r.conv_out);
            v.push(c);
        }
        v
    }

    /// Every layer in forward order.
    pub fn layers(&self) -> Vec<&L> {
        self.chains().into_iter().flatten().collect()
    }
}
