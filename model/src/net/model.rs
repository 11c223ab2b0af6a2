//! The GOUSM network: feature extractor, cost volume, aggregation, anytime refinement.

use super::config::GousmConfig;
use super::layers::{ConvBn, SemiGlobal};
use super::spec::{Aggregation, Features, Layout, NetSpec, Refine};
use crate::ops;
use candle_core::{Result, Tensor};
use candle_nn::VarBuilder;

/// Number of anytime stages (1/8, 1/4, 1/2, full).
pub const STAGES: usize = 4;

/// (batch, height, width) of a forward pass's inputs, or the error that names what is wrong with
/// them (the f32 and the int8 network accept the same inputs).
pub(crate) fn check_inputs(
    left: &Tensor,
    right: &Tensor,
    last_stage: usize,
) -> Result<(usize, usize, usize)> {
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
    Ok((b, h, w))
}

/// `d`, computed on the padded input, cropped to stage `s`'s share of an `h` x `w` image.
pub(crate) fn crop_to_stage(d: &Tensor, s: usize, h: usize, w: usize) -> Result<Tensor> {
    let fct = stage_factor(s);
    d.narrow(2, 0, h.div_ceil(fct))?
        .narrow(3, 0, w.div_ceil(fct))
}

/// Down-sampling factor of stage `s` (8, 4, 2, 1).
pub fn stage_factor(s: usize) -> usize {
    8 >> s.min(3)
}

/// Outputs of the convs of [`Features::down`] that a refinement stage taps, both views stacked
/// along the batch (None for the others: not kept alive), and both views' features at 1/8.
struct FeatureMaps {
    down: Vec<Option<Tensor>>,
    eighth_left: Tensor,
    eighth_right: Tensor,
}

/// The local correlation a refinement stage at stage `s` reads (see
/// [`crate::ops::warp_correlation`]): `left`/`right` are the stage's features, `up` the upsampled
/// disparity in full-resolution pixels, converted here to the stage's own pixels.
pub(crate) fn stage_correlation(
    left: &Tensor,
    right: &Tensor,
    up: &Tensor,
    s: usize,
    radius: usize,
) -> Result<Tensor> {
    let d = (up * (1.0 / stage_factor(s) as f64))?;
    ops::warp_correlation(left, right, &d, radius)
}

/// Siamese feature extractor (Table 4, conv1..conv4). `x`: left and right stacked along the
/// batch (2B, 3, H, W); `tapped(i)`: whether the output of `down[i]` is needed.
fn features(
    f: &Features<ConvBn>,
    x: &Tensor,
    b: usize,
    tapped: impl Fn(usize) -> bool,
    train: bool,
) -> Result<FeatureMaps> {
    let mut h = x.clone();
    let mut down = Vec::with_capacity(f.down.len());
    for (i, l) in f.down.iter().enumerate() {
        h = l.forward_t(&h, train)?;
        down.push(tapped(i).then(|| h.clone()));
    }
    for [c1, c2] in &f.res {
        h = ops::add(&h, &c2.forward_t(&c1.forward_t(&h, train)?, train)?)?;
    }
    let h = f.out.forward_t(&h, train)?;
    Ok(FeatureMaps {
        down,
        eighth_left: h.narrow(0, 0, b)?,
        eighth_right: h.narrow(0, b, b)?,
    })
}

/// 3D aggregation of the cost volume down to one channel (Table 4, 3dconv1..5).
fn aggregation(a: &Aggregation<ConvBn>, x: &Tensor, train: bool) -> Result<Tensor> {
    let mut h = x.clone();
    for l in &a.layers {
        h = l.forward_t(&h, train)?;
    }
    a.out.forward_t(&h, train)
}

/// One refinement stage's residual (Table 4 atrous rows, Table 5) from its input concatenation.
fn refine(r: &Refine<ConvBn>, x: &Tensor, train: bool) -> Result<Tensor> {
    let mut h = r.conv_in.forward_t(x, train)?;
    for blk in &r.blocks {
        h = ops::add(&h, &blk.forward_t(&h, train)?)?;
    }
    r.conv_out.forward_t(&h, train)
}

/// The GOUSM stereo network (paper Sec 4.2, Tables 4-5), see [`crate::net`].
#[derive(Clone, Debug)]
pub struct Gousm {
    cfg: GousmConfig,
    layers: Layout<ConvBn>,
    semi_global: Option<SemiGlobal>,
}

/// Input normalisation: RGB in [0, 1] is mapped to `(x - 0.5) / 0.25`.
const INPUT_MEAN: f64 = 0.5;
const INPUT_STD: f64 = 0.25;

impl Gousm {
    pub fn new(cfg: &GousmConfig, vb: VarBuilder) -> Result<Self> {
        cfg.validate()
            .map_err(|e| candle_core::Error::Msg(format!("invalid GousmConfig: {e}")))?;
        let layers = NetSpec::new(cfg).try_map(|s| ConvBn::new(vb.clone(), s))?;
        let semi_global = cfg.semi_global.then(|| SemiGlobal::new(vb)).transpose()?;
        Ok(Self {
            cfg: cfg.clone(),
            layers,
            semi_global,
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
    /// distribution (see [`crate::net::StereoNet::infer_with_confidence`]): computed by the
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
        let (b, h, w) = check_inputs(left, right, last_stage)?;
        // Pad (replicating the border) to a multiple of 8.
        let (hp, wp) = (h.div_ceil(8) * 8, w.div_ceil(8) * 8);
        let prep = |x: &Tensor| -> Result<Tensor> {
            ops::pad_replicate(&((x - INPUT_MEAN)? * (1.0 / INPUT_STD))?, hp, wp)
        };
        let (l, r_img) = (prep(left)?, prep(right)?);
        let both = Tensor::cat(&[&l, &r_img], 0)?;
        let stages = &self.layers.refine;
        let tapped = |i| stages.iter().any(|r| r.tap == Some(i));
        let f = features(&self.layers.features, &both, b, tapped, train)?;

        let levels = self.cfg.levels();
        let cost = ops::gwc_volume(&f.eighth_left, &f.eighth_right, self.cfg.groups, levels)?;
        let mut score = aggregation(&self.layers.aggregation, &cost, train)?.squeeze(1)?;
        if let Some(sg) = &self.semi_global {
            score = sg.forward(&score)?;
        }
        let radius = self.cfg.soft_argmax_radius;
        let mut disp = ops::soft_argmax_window(&score, 8.0, radius)?;
        let conf = match kind {
            Some(k) => ops::soft_argmax_confidence(&score.detach(), 8.0, Some(k), radius)?.1,
            None => None,
        };

        let crop = |d: &Tensor, s: usize| crop_to_stage(d, s, h, w);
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
            let r = &self.layers.refine[s - 1];
            let tap = match r.tap {
                Some(t) => Some(
                    f.down[t]
                        .as_ref()
                        .ok_or_else(|| candle_core::Error::Msg("untapped features".into()))?,
                ),
                None => None,
            };
            let mut parts = vec![d_in];
            if let Some(t) = tap {
                parts.push(t.narrow(0, 0, b)?);
            }
            parts.push(img);
            if r.corr_radius > 0 {
                // The stage's matching features: the tapped ones, or the images themselves.
                let (fl, fr) = match tap {
                    Some(t) => (t.narrow(0, 0, b)?, t.narrow(0, b, b)?),
                    None => (
                        ops::resize_bilinear(&l, hs, ws)?,
                        ops::resize_bilinear(&r_img, hs, ws)?,
                    ),
                };
                parts.push(stage_correlation(&fl, &fr, &up, s, r.corr_radius)?);
            }
            let x = Tensor::cat(&parts, 1)?;
            let res = refine(r, &x, train)?;
            disp = if r.convex && train {
                ops::convex_refine(&up, &disp, &res)?
            } else if r.convex {
                ops::convex_refine_infer(&up, &disp, &res)?
            } else {
                ops::add_relu(&up, &res)?
            };
            out.push(crop(&disp, s)?);
        }
        Ok((out, conf))
    }
}
