//! The GOUSM network: feature extractor, cost volume, aggregation, anytime refinement.

use super::config::GousmConfig;
use super::layers::{AtrousBlock, ConvBn, Geometry, ResBlock};
use crate::ops::{self, Act, Conv2dCfg, Conv3dCfg};
use candle_core::{Result, Tensor};
use candle_nn::VarBuilder;

/// Number of anytime stages (1/8, 1/4, 1/2, full).
pub const STAGES: usize = 4;

/// Down-sampling factor of stage `s` (8, 4, 2, 1).
pub fn stage_factor(s: usize) -> usize {
    8 >> s.min(3)
}

/// Siamese feature extractor (Table 4, conv1..conv4).
#[derive(Clone, Debug)]
struct Features {
    down: [ConvBn; 3],
    res: Vec<ResBlock>,
    out: ConvBn,
}

/// Left-view features at the scales the refinement needs, and both views at 1/8.
struct FeatureMaps {
    half_left: Tensor,
    quarter_left: Tensor,
    eighth_left: Tensor,
    eighth_right: Tensor,
}

impl Features {
    fn new(cfg: &GousmConfig, vb: VarBuilder) -> Result<Self> {
        let k = cfg.feat_kernel;
        let slope = Act::Leaky(cfg.leaky_slope);
        let g = Geometry::D2(Conv2dCfg::same(k, 2, 1));
        let c = cfg.feat_channels;
        let down = [
            ConvBn::new(vb.pp("conv1"), 3, c[0], &[k, k], g, true, slope)?,
            ConvBn::new(vb.pp("conv2"), c[0], c[1], &[k, k], g, true, slope)?,
            ConvBn::new(vb.pp("conv3"), c[1], c[2], &[k, k], g, true, slope)?,
        ];
        let res = (0..cfg.res_blocks)
            .map(|i| ResBlock::new(vb.pp(format!("res{}", i + 1)), c[2], cfg.leaky_slope))
            .collect::<Result<Vec<_>>>()?;
        let out = ConvBn::new(
            vb.pp("conv4"),
            c[2],
            cfg.feat_out,
            &[3, 3],
            Geometry::D2(Conv2dCfg::same(3, 1, 1)),
            false,
            Act::None,
        )?;
        Ok(Self { down, res, out })
    }

    /// `x`: left and right stacked along the batch (2B, 3, H, W).
    fn forward_t(&self, x: &Tensor, b: usize, train: bool) -> Result<FeatureMaps> {
        let f1 = self.down[0].forward_t(x, train)?;
        let f2 = self.down[1].forward_t(&f1, train)?;
        let mut f = self.down[2].forward_t(&f2, train)?;
        for r in &self.res {
            f = r.forward_t(&f, train)?;
        }
        let f = self.out.forward_t(&f, train)?;
        Ok(FeatureMaps {
            half_left: f1.narrow(0, 0, b)?,
            quarter_left: f2.narrow(0, 0, b)?,
            eighth_left: f.narrow(0, 0, b)?,
            eighth_right: f.narrow(0, b, b)?,
        })
    }
}

/// 3D aggregation of the cost volume down to one channel (Table 4, 3dconv1..5).
#[derive(Clone, Debug)]
struct Aggregation {
    layers: Vec<ConvBn>,
    out: ConvBn,
}

impl Aggregation {
    fn new(cfg: &GousmConfig, vb: VarBuilder) -> Result<Self> {
        let g = Geometry::D3(Conv3dCfg::same(3));
        let mut cin = cfg.groups;
        let mut layers = Vec::new();
        for (i, &c) in cfg.agg_channels.iter().enumerate() {
            layers.push(ConvBn::new(
                vb.pp(format!("conv{}", i + 1)),
                cin,
                c,
                &[3, 3, 3],
                g,
                true,
                Act::Leaky(cfg.leaky_slope),
            )?);
            cin = c;
        }
        let out = ConvBn::new(vb.pp("out"), cin, 1, &[3, 3, 3], g, false, Act::None)?;
        Ok(Self { layers, out })
    }

    fn forward_t(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        let mut h = x.clone();
        for l in &self.layers {
            h = l.forward_t(&h, train)?;
        }
        self.out.forward_t(&h, train)
    }
}

/// One refinement stage (Table 4 bilinear/concat/atrous rows, Table 5).
#[derive(Clone, Debug)]
struct Refine {
    conv_in: ConvBn,
    blocks: Vec<AtrousBlock>,
    conv_out: ConvBn,
}

impl Refine {
    fn new(cfg: &GousmConfig, stage: usize, cin: usize, vb: VarBuilder) -> Result<Self> {
        let r = &cfg.refine[stage - 1];
        let g = Geometry::D2(Conv2dCfg::same(3, 1, 1));
        let slope = Act::Leaky(cfg.leaky_slope);
        let conv_in = ConvBn::new(vb.pp("conv_in"), cin, r.channels, &[3, 3], g, true, slope)?;
        let blocks = r
            .dilations
            .iter()
            .enumerate()
            .map(|(i, &d)| {
                AtrousBlock::new(
                    vb.pp(format!("atrous{}", i + 1)),
                    r.channels,
                    d,
                    cfg.leaky_slope,
                )
            })
            .collect::<Result<Vec<_>>>()?;
        let conv_out = ConvBn::new(
            vb.pp("conv_out"),
            r.channels,
            1,
            &[3, 3],
            g,
            false,
            Act::None,
        )?;
        Ok(Self {
            conv_in,
            blocks,
            conv_out,
        })
    }

    fn forward_t(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        let mut h = self.conv_in.forward_t(x, train)?;
        for b in &self.blocks {
            h = b.forward_t(&h, train)?;
        }
        self.conv_out.forward_t(&h, train)
    }
}

/// The GOUSM stereo network (paper Sec 4.2, Tables 4-5), see [`crate::net`].
#[derive(Clone, Debug)]
pub struct Gousm {
    cfg: GousmConfig,
    features: Features,
    agg: Aggregation,
    refine: [Refine; 3],
}

/// Input normalisation: RGB in [0, 1] is mapped to `(x - 0.5) / 0.25`.
const INPUT_MEAN: f64 = 0.5;
const INPUT_STD: f64 = 0.25;

impl Gousm {
    pub fn new(cfg: &GousmConfig, vb: VarBuilder) -> Result<Self> {
        cfg.validate()
            .map_err(|e| candle_core::Error::Msg(format!("invalid GousmConfig: {e}")))?;
        let features = Features::new(cfg, vb.pp("feature"))?;
        let agg = Aggregation::new(cfg, vb.pp("aggregation"))?;
        // Inputs of the refinement: disparity (1) + features of that scale + left image (3).
        let c = cfg.feat_channels;
        let refine = [
            Refine::new(cfg, 1, 1 + c[1] + 3, vb.pp("refine1"))?,
            Refine::new(cfg, 2, 1 + c[0] + 3, vb.pp("refine2"))?,
            Refine::new(cfg, 3, 1 + 3, vb.pp("refine3"))?,
        ];
        Ok(Self {
            cfg: cfg.clone(),
            features,
            agg,
            refine,
        })
    }

    pub fn config(&self) -> &GousmConfig {
        &self.cfg
    }

    /// Runs the network on `left`, `right` (B, 3, H, W), RGB in [0, 1], any H and W (>= 1).
    ///
    /// Returns the disparity of every stage `0..=last_stage` in order (0: 1/8, 1: 1/4, 2: 1/2,
    /// 3: full resolution), each (B, 1, ceil(H/f), ceil(W/f)) with f = 8, 4, 2, 1, values in
    /// full-resolution pixels. Stops after `last_stage`. `train` selects batch statistics (and
    /// updates the running ones) in every batch norm.
    pub fn forward(
        &self,
        left: &Tensor,
        right: &Tensor,
        last_stage: usize,
        train: bool,
    ) -> Result<Vec<Tensor>> {
        Ok(self.forward_inner(left, right, last_stage, train, None)?.0)
    }

    /// [`Self::forward`] in inference mode, and the confidence of the first stage's soft-argmax
    /// distribution (see [`crate::quant::StereoNet::infer_with_confidence`]): computed by the
    /// fused soft-argmax of the int8 network over the same score volume (no gradient).
    pub fn forward_with_confidence(
        &self,
        left: &Tensor,
        right: &Tensor,
        last_stage: usize,
        kind: ops::ConfidenceKind,
    ) -> Result<(Vec<Tensor>, Tensor)> {
        let (out, conf) = self.forward_inner(left, right, last_stage, false, Some(kind))?;
        let conf = conf.ok_or_else(|| candle_core::Error::Msg("no confidence".into()))?;
        Ok((out, conf))
    }

    fn forward_inner(
        &self,
        left: &Tensor,
        right: &Tensor,
        last_stage: usize,
        train: bool,
        kind: Option<ops::ConfidenceKind>,
    ) -> Result<(Vec<Tensor>, Option<Tensor>)> {
        if last_stage >= STAGES {
            candle_core::bail!("last_stage {last_stage} > 3");
        }
        let (b, c, h, w) = left.dims4()?;
        if c != 3 {
            candle_core::bail!("left image has {c} channels, expected 3 (RGB)");
        }
        if right.dims() != left.dims() {
            candle_core::bail!(
                "left {:?} and right {:?} differ in size",
                left.dims(),
                right.dims()
            );
        }
        if h == 0 || w == 0 {
            candle_core::bail!("empty image {h}x{w}");
        }
        // Pad (replicating the border) to a multiple of 8.
        let (hp, wp) = (h.div_ceil(8) * 8, w.div_ceil(8) * 8);
        let prep = |x: &Tensor| -> Result<Tensor> {
            let x = ((x - INPUT_MEAN)? * (1.0 / INPUT_STD))?;
            let x = if hp > h {
                x.pad_with_same(2, 0, hp - h)?
            } else {
                x
            };
            if wp > w {
                x.pad_with_same(3, 0, wp - w)
            } else {
                Ok(x)
            }
        };
        let (l, r) = (prep(left)?, prep(right)?);
        let both = Tensor::cat(&[&l, &r], 0)?;
        let f = self.features.forward_t(&both, b, train)?;

        let levels = self.cfg.levels();
        let cost = ops::gwc_volume(&f.eighth_left, &f.eighth_right, self.cfg.groups, levels)?;
        let score = self.agg.forward_t(&cost, train)?.squeeze(1)?;
        let mut disp = ops::soft_argmax(&score, 8.0)?;
        let conf = match kind {
            Some(k) => ops::soft_argmax_confidence(&score.detach(), 8.0, Some(k))?.1,
            None => None,
        };

        let crop = |d: &Tensor, s: usize| -> Result<Tensor> {
            let fct = stage_factor(s);
            d.narrow(2, 0, h.div_ceil(fct))?
                .narrow(3, 0, w.div_ceil(fct))
        };
        let conf = conf.map(|c| crop(&c, 0)).transpose()?;
        let mut out = Vec::with_capacity(last_stage + 1);
        out.push(crop(&disp, 0)?);
        let inv_max = 1.0 / self.cfg.max_disp as f64;
        for s in 1..=last_stage {
            let fct = stage_factor(s);
            let (hs, ws) = (hp / fct, wp / fct);
            let up = ops::resize_bilinear(&disp, hs, ws)?;
            let img = ops::resize_bilinear(&l, hs, ws)?;
            let d_in = (&up * inv_max)?;
            let x = match s {
                1 => Tensor::cat(&[&d_in, &f.quarter_left, &img], 1)?,
                2 => Tensor::cat(&[&d_in, &f.half_left, &img], 1)?,
                _ => Tensor::cat(&[&d_in, &img], 1)?,
            };
            let res = self.refine[s - 1].forward_t(&x, train)?;
            disp = ops::add_relu(&up, &res)?;
            out.push(crop(&disp, s)?);
        }
        Ok((out, conf))
    }
}
