//! Per-pixel confidence of a predicted disparity, and how to tell whether it means something.
//!
//! The network's confidence is the sharpness of the soft-argmax distribution over the disparity
//! levels of the 1/8 cost volume ([`ConfidenceKind`], computed inside the forward pass by
//! [`crate::quant::StereoNet::infer_with_confidence`]); [`confidence_map`] brings it to full
//! resolution (bilinear, on the grid the disparity is upsampled on), optionally lowered on the
//! pixels that the predicted disparity marks occluded or left-exclusive (paper Eq 7-8).
//!
//! Sparsification (Ilg et al. 2018, "Uncertainty estimates and multi-hypotheses networks for
//! optical flow"): remove the pixels in order of increasing confidence and track a metric (D1 or
//! EPE) of the rest; the oracle removes them in order of decreasing true error. AUSE is the area
//! between the two curves over the removed fraction; a confidence that orders pixels as the
//! error does has AUSE 0, one that says nothing has about the AUSE of a random order.

use image::GrayImage;

use crate::error::{ModelError, Result};
use crate::occlusion::{OcclusionParams, occlusion_mask};
use crate::plane::{DisparityMap, Mask, Plane};
use crate::quant::StereoNet;
use crate::rng::Rng;

pub use crate::ops::{ConfidenceKind, soft_argmax_confidence};

/// Full-resolution confidence in [0, 1], one value per pixel.
pub type ConfidenceMap = Plane<f32>;

/// How [`confidence_map`] turns the network's 1/8 confidence into the published one.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ConfidenceParams {
    /// Sharpness measure of the soft-argmax distribution.
    pub kind: ConfidenceKind,
    /// Factor on the confidence of the pixels that the predicted disparity marks occluded or
    /// left-exclusive (1: the mask is not used; else it costs one pass over the disparity).
    pub occluded_factor: f32,
    /// With `Some(tau)`, the confidence is also multiplied by `exp(-|d - d0| / tau)`, `d` the
    /// prediction and `d0` the first stage's upsampled (px): where the refinement had to move
    /// the disparity far, the cost volume's answer was wrong (one bilinear upsample and one `exp`
    /// per pixel).
    pub refine_tau_px: Option<f32>,
}

impl Default for ConfidenceParams {
    /// The choice measured best (lowest AUSE of D1) on held-out synthetic scenes with the default
    /// weights, selected on other scenes than those of the README's Confidence table.
    fn default() -> Self {
        Self {
            kind: ConfidenceKind::default(),
            occluded_factor: 0.5,
            refine_tau_px: Some(16.0),
        }
    }
}

impl ConfidenceParams {
    /// Only the network's confidence, upsampled (no occlusion mask, no refinement term).
    pub fn network_only(kind: ConfidenceKind) -> Self {
        Self {
            kind,
            occluded_factor: 1.0,
            refine_tau_px: None,
        }
    }
}

/// Taps `(i0, i1, f)` of 1-D linear resampling from `n_in` to `n_out` values with half-pixel
/// centres: `out[o] = (1 - f) in[i0] + f in[i1]` (the weights of
/// [`crate::ops::stage_to_full`]'s resize matrix).
fn taps(n_out: usize, n_in: usize) -> impl Iterator<Item = (usize, usize, f32)> {
    let scale = n_in as f32 / n_out as f32;
    (0..n_out).map(move |o| {
        let s = ((o as f32 + 0.5) * scale - 0.5).clamp(0.0, (n_in - 1) as f32);
        let i0 = (s.floor() as usize).min(n_in - 1);
        (i0, (i0 + 1).min(n_in - 1), s - i0 as f32)
    })
}

/// The first item of a stage `(B, 1, ceil(H/f), ceil(W/f))` at `width` x `height`, as
/// [`crate::ops::stage_to_full`] (resized by exactly `f` and cropped) but separable, two taps
/// per axis, into `out` (`width * height`; 0.23 ms at 1248x384 against 3.2 ms for the dense
/// resize matrices). Allocates the stage's values and one row buffer.
fn stage_to_full_plane(
    t: &candle_core::Tensor,
    width: usize,
    height: usize,
    out: &mut [f32],
) -> Result<()> {
    if out.len() != width * height {
        return Err(ModelError::Shape(format!(
            "{} values for a {width}x{height} map",
            out.len()
        )));
    }
    let (_, c, hs, ws) = t.dims4()?;
    let f = [1usize, 2, 4, 8, 16, 32]
        .into_iter()
        .find(|&f| height.div_ceil(f) == hs && width.div_ceil(f) == ws);
    let (Some(f), 1) = (f, c) else {
        return Err(ModelError::Shape(format!(
            "stage {c}x{hs}x{ws} for a {width}x{height} map"
        )));
    };
    let src: Vec<f32> = t
        .narrow(0, 0, 1)?
        .to_dtype(candle_core::DType::F32)?
        .flatten_all()?
        .to_vec1()?;
    // horizontal pass on every source row, then two rows per output row
    let tx: Vec<_> = taps(ws * f, ws).take(width).collect();
    let mut rows = vec![0f32; hs * width];
    for (y, row) in rows.chunks_exact_mut(width).enumerate() {
        let s = &src[y * ws..(y + 1) * ws];
        for (o, &(i0, i1, a)) in row.iter_mut().zip(&tx) {
            *o = (1.0 - a) * s[i0] + a * s[i1];
        }
    }
    for ((i0, i1, a), o) in taps(hs * f, hs)
        .take(height)
        .zip(out.chunks_exact_mut(width))
    {
        let (r0, r1) = (
            &rows[i0 * width..(i0 + 1) * width],
            &rows[i1 * width..(i1 + 1) * width],
        );
        for ((o, &p), &q) in o.iter_mut().zip(r0).zip(r1) {
            *o = (1.0 - a) * p + a * q;
        }
    }
    Ok(())
}

/// The full-resolution confidence of the prediction `disp` (the last stage at full resolution):
/// the first batch item of the network's confidence `conf` (`(B, 1, ceil(H/8), ceil(W/8))`, from
/// [`StereoNet::infer_with_confidence`]) upsampled bilinearly like the disparity, clamped to
/// [0, 1], then lowered as `params` says; `stages` are the disparities the same call returned
/// (the first one is the cost volume's, for [`ConfidenceParams::refine_tau_px`]). A library
/// function for every consumer of the network (`gousm infer`, the runtime's pipeline).
///
/// Allocates per call: the returned map and one row buffer per upsampling, and with the terms an
/// occlusion mask and the first stage's upsampled disparity (see the README's Confidence section
/// for the cost).
pub fn confidence_map(
    conf: &candle_core::Tensor,
    stages: &[candle_core::Tensor],
    disp: &DisparityMap,
    params: &ConfidenceParams,
) -> Result<ConfidenceMap> {
    confidence_map_with_mask(conf, stages, disp, None, params)
}

/// [`confidence_map`] with the occlusion mask of `disp` given by a caller that has it already
/// (the runtime computes it for GOAPP and publishing): it is most of the cost of the terms.
/// [`network_confidence_into`] then [`lower_occluded`], into a new map.
pub fn confidence_map_with_mask(
    conf: &candle_core::Tensor,
    stages: &[candle_core::Tensor],
    disp: &DisparityMap,
    occlusion: Option<&Mask>,
    params: &ConfidenceParams,
) -> Result<ConfidenceMap> {
    let (width, height) = (disp.width, disp.height);
    let mut map = ConfidenceMap::new(width, height);
    network_confidence_into(conf, stages, disp, params, &mut map.data)?;
    if params.occluded_factor != 1.0 {
        let own;
        let m = match occlusion {
            Some(m) if m.same_size(disp) => m,
            Some(m) => {
                return Err(ModelError::Shape(format!(
                    "occlusion mask {}x{}, disparity {width}x{height}",
                    m.width, m.height
                )));
            }
            None => {
                let mut m = Mask::new(width, height);
                occlusion_mask(disp, &OcclusionParams::default(), &mut m);
                own = m;
                &own
            }
        };
        lower_occluded(&mut map.data, &m.data, params.occluded_factor)?;
    }
    Ok(map)
}

/// The part of [`confidence_map_with_mask`] that needs the network's tensors, into `out`
/// (`disp.width * disp.height`): the network's confidence upsampled, clamped to [0, 1] (0 where
/// not finite) and, with [`ConfidenceParams::refine_tau_px`], lowered where the refinement moved
/// the disparity far from the first stage's. The occlusion term is [`lower_occluded`], apart
/// because a pipeline computes the mask in a later stage than the forward pass.
///
/// Allocates the upsampling's scratch (the stage's values, one row buffer, and with the
/// refinement term the first stage at full resolution), as the forward pass around it does.
pub fn network_confidence_into(
    conf: &candle_core::Tensor,
    stages: &[candle_core::Tensor],
    disp: &DisparityMap,
    params: &ConfidenceParams,
    out: &mut [f32],
) -> Result<()> {
    let (width, height) = (disp.width, disp.height);
    stage_to_full_plane(conf, width, height, out)?;
    for c in out.iter_mut() {
        *c = if c.is_finite() {
            c.clamp(0.0, 1.0)
        } else {
            0.0
        };
    }
    if let (Some(tau), Some(first)) = (params.refine_tau_px, stages.first())
        && uses_refinement_term(params, stages.len())
    {
        let mut d0 = vec![0f32; width * height];
        stage_to_full_plane(first, width, height, &mut d0)?;
        let inv = 1.0 / tau;
        for ((c, &d), &d0) in out.iter_mut().zip(&disp.data).zip(&d0) {
            // `min` maps NaN and infinity to 100 (exp(-100) is 0 in f32): branch-free, vectorises
            *c *= crate::ops::exp_neg(((d - d0).abs() * inv).min(100.0));
        }
    }
    Ok(())
}

/// Whether [`network_confidence_into`] reads the full-resolution prediction `disp` for its
/// refinement term: with `refine_tau_px` set and more than one anytime stage run (with only the
/// first there is nothing the refinement moved). Otherwise only `disp`'s size is used.
pub fn uses_refinement_term(params: &ConfidenceParams, stages_run: usize) -> bool {
    params.refine_tau_px.is_some_and(|tau| tau > 0.0) && stages_run > 1
}

/// Multiplies the confidence of the pixels `mask` marks occluded or left-exclusive (non-zero) by
/// `occluded_factor` (clamped to [0, 1]; [`ConfidenceParams::occluded_factor`]): the occlusion
/// term of [`confidence_map_with_mask`], in place, no allocation.
#[inline]
pub fn lower_occluded(conf: &mut [f32], mask: &[u8], occluded_factor: f32) -> Result<()> {
    if conf.len() != mask.len() {
        return Err(ModelError::Shape(format!(
            "confidence of {} pixels, occlusion mask of {}",
            conf.len(),
            mask.len()
        )));
    }
    let f = occluded_factor.clamp(0.0, 1.0);
    // A select, not a branch: the loop vectorises (and costs the same whatever the mask).
    for (c, &o) in conf.iter_mut().zip(mask) {
        *c *= if o != 0 { f } else { 1.0 };
    }
    Ok(())
}

/// A confidence in [0, 1] as 8 bits: `round(255 c)` (clamped; 0 where not finite), 255 = most
/// confident; the form of [`confidence_to_gray`] and of the runtime's published confidence.
#[inline]
pub fn confidence_to_u8(c: f32) -> u8 {
    // `round` is a libm call on baseline x86-64 and a saturating `as` is per lane, which kept
    // the per-frame loop scalar. For v in [0, 255] rounding is the truncation plus one when the
    // (exact) fraction is at least 1/2. A NaN clamps to NaN, and the comparison makes it 0.
    let v = c.clamp(0.0, 1.0) * 255.0;
    let v = if v >= 0.0 { v } else { 0.0 };
    // SAFETY: v is finite and in [0, 255], so it fits an i32.
    let t = unsafe { v.to_int_unchecked::<i32>() };
    (t + i32::from(v - t as f32 >= 0.5)) as u8
}

/// [`confidence_to_u8`] of every value of `conf` into `out` (same length), no allocation.
#[inline]
pub fn confidence_to_u8_into(conf: &[f32], out: &mut [u8]) -> Result<()> {
    if conf.len() != out.len() {
        return Err(ModelError::Shape(format!(
            "confidence of {} pixels into {} bytes",
            conf.len(),
            out.len()
        )));
    }
    for (o, &c) in out.iter_mut().zip(conf) {
        *o = confidence_to_u8(c);
    }
    Ok(())
}

/// The 8-bit picture of a confidence map: `round(255 * c)`, 255 = most confident.
pub fn confidence_to_gray(conf: &ConfidenceMap) -> GrayImage {
    let v = conf.data.iter().map(|&c| confidence_to_u8(c)).collect();
    GrayImage::from_raw(conf.width as u32, conf.height as u32, v)
        .expect("a plane's data has width x height values")
}

/// One metric's sparsification: the metric of the pixels left after removing the fraction
/// `fractions[k]`, in three orders, and the areas between them.
#[derive(Clone, Debug, Default, PartialEq, serde::Serialize)]
pub struct MetricCurves {
    pub fractions: Vec<f64>,
    /// Removing the least confident first.
    pub model: Vec<f64>,
    /// Removing the largest true error first.
    pub oracle: Vec<f64>,
    /// Removing in a (seeded) random order.
    pub random: Vec<f64>,
    /// Area between `model` and `oracle` (trapezoids over `fractions`).
    pub ause: f64,
    /// Area between `random` and `oracle`.
    pub ause_random: f64,
}

/// Sparsification of D1 and EPE over the pixels gathered by a [`Sparsification`].
#[derive(Clone, Debug, Default, PartialEq, serde::Serialize)]
pub struct SparsificationReport {
    pub n: u64,
    pub d1: MetricCurves,
    pub epe: MetricCurves,
    /// D1 (share) of all pixels, after removing the least confident 10 %, and after removing a
    /// random 10 %.
    pub d1_all: f64,
    pub d1_drop10_confidence: f64,
    pub d1_drop10_random: f64,
}

/// Pixels (confidence, absolute error, D1 outlier) gathered over one or many images.
#[derive(Clone, Debug, Default)]
pub struct Sparsification {
    conf: Vec<f32>,
    err: Vec<f32>,
    d1: Vec<bool>,
}

/// Trapezoidal area of `a - b` over `x`.
fn area_between(x: &[f64], a: &[f64], b: &[f64]) -> f64 {
    (1..x.len())
        .map(|k| (x[k] - x[k - 1]) * ((a[k] - b[k]) + (a[k - 1] - b[k - 1])) / 2.0)
        .sum()
}

impl Sparsification {
    /// Adds the valid pixels (ground truth finite and > 0) of one prediction; a non-finite
    /// prediction counts as disparity 0 and a non-finite confidence as 0, as in
    /// [`crate::metrics`].
    pub fn add(
        &mut self,
        pred: &DisparityMap,
        gt: &DisparityMap,
        conf: &ConfidenceMap,
    ) -> Result<()> {
        if !pred.same_size(gt) || !conf.same_size(gt) {
            return Err(ModelError::Shape(format!(
                "prediction {}x{}, ground truth {}x{}, confidence {}x{}",
                pred.width, pred.height, gt.width, gt.height, conf.width, conf.height
            )));
        }
        for ((&p, &g), &c) in pred.data.iter().zip(&gt.data).zip(&conf.data) {
            if !(g.is_finite() && g > 0.0) {
                continue;
            }
            let p = if p.is_finite() { p } else { 0.0 };
            let e = (p - g).abs();
            self.conf.push(if c.is_finite() { c } else { 0.0 });
            self.err.push(e);
            self.d1.push(e > 3.0 && e > 0.05 * g);
        }
        Ok(())
    }

    pub fn len(&self) -> usize {
        self.err.len()
    }

    pub fn is_empty(&self) -> bool {
        self.err.is_empty()
    }

    /// Mean of `v` over the pixels left after removing the first `fraction` of `order`.
    fn remaining_mean(v: &[f64], order: &[usize], fraction: f64) -> f64 {
        let skip = ((fraction * order.len() as f64).round() as usize).min(order.len());
        let rest = &order[skip..];
        if rest.is_empty() {
            return 0.0;
        }
        rest.iter().map(|&i| v[i]).sum::<f64>() / rest.len() as f64
    }

    fn curves(v: &[f64], orders: [&[usize]; 3], fractions: &[f64]) -> MetricCurves {
        let curve = |o: &[usize]| -> Vec<f64> {
            // suffix sums: one pass per order
            let mut suffix = vec![0.0; o.len() + 1];
            for k in (0..o.len()).rev() {
                suffix[k] = suffix[k + 1] + v[o[k]];
            }
            fractions
                .iter()
                .map(|f| {
                    let skip = ((f * o.len() as f64).round() as usize).min(o.len());
                    let left = o.len() - skip;
                    if left == 0 {
                        0.0
                    } else {
                        suffix[skip] / left as f64
                    }
                })
                .collect()
        };
        let (model, oracle, random) = (curve(orders[0]), curve(orders[1]), curve(orders[2]));
        MetricCurves {
            fractions: fractions.to_vec(),
            ause: area_between(fractions, &model, &oracle),
            ause_random: area_between(fractions, &random, &oracle),
            model,
            oracle,
            random,
        }
    }

    /// The curves at the removed fractions `k / steps`, `k = 0..steps` (0 to `1 - 1/steps`),
    /// the random order drawn from `seed`. Ties in confidence keep the pixels' order of addition;
    /// the oracle breaks ties in D1 by the absolute error.
    pub fn report(&self, steps: usize, seed: u64) -> SparsificationReport {
        let n = self.len();
        let steps = steps.max(1);
        let fractions: Vec<f64> = (0..steps).map(|k| k as f64 / steps as f64).collect();
        let mut by_conf: Vec<usize> = (0..n).collect();
        by_conf.sort_by(|&a, &b| self.conf[a].total_cmp(&self.conf[b]));
        let mut by_err: Vec<usize> = (0..n).collect();
        by_err.sort_by(|&a, &b| self.err[b].total_cmp(&self.err[a]));
        let mut by_d1 = by_err.clone();
        by_d1.sort_by_key(|&i| !self.d1[i]); // stable: outliers first, larger error first
        let mut random: Vec<usize> = (0..n).collect();
        let mut rng = Rng::new(seed);
        for i in (1..n).rev() {
            random.swap(i, rng.below(i + 1));
        }
        let err: Vec<f64> = self.err.iter().map(|&e| e as f64).collect();
        let d1: Vec<f64> = self.d1.iter().map(|&o| f64::from(u8::from(o))).collect();
        SparsificationReport {
            n: n as u64,
            d1: Self::curves(&d1, [&by_conf, &by_d1, &random], &fractions),
            epe: Self::curves(&err, [&by_conf, &by_err, &random], &fractions),
            d1_all: Self::remaining_mean(&d1, &by_conf, 0.0),
            d1_drop10_confidence: Self::remaining_mean(&d1, &by_conf, 0.1),
            d1_drop10_random: Self::remaining_mean(&d1, &random, 0.1),
        }
    }
}

/// Gathers the sparsification of `net`'s full-resolution prediction (stage `last_stage`) and
/// its confidence ([`confidence_map`] with `params`) over stereo pairs with ground truth.
pub fn sparsify<'a>(
    net: &dyn StereoNet,
    last_stage: usize,
    params: &ConfidenceParams,
    pairs: impl IntoIterator<Item = (&'a image::RgbImage, &'a image::RgbImage, &'a DisparityMap)>,
) -> Result<Sparsification> {
    let mut s = Sparsification::default();
    for (left, right, gt) in pairs {
        let (d, c) = predict_with_confidence(net, last_stage, params, left, right)?;
        s.add(&d, gt, &c)?;
    }
    Ok(s)
}

/// The full-resolution disparity of stage `last_stage` and its confidence ([`confidence_map`]).
pub fn predict_with_confidence(
    net: &dyn StereoNet,
    last_stage: usize,
    params: &ConfidenceParams,
    left: &image::RgbImage,
    right: &image::RgbImage,
) -> Result<(DisparityMap, ConfidenceMap)> {
    let dev = candle_core::Device::Cpu;
    let l = crate::net::rgb_to_tensor(left, &dev)?;
    let r = crate::net::rgb_to_tensor(right, &dev)?;
    let (w, h) = (left.width() as usize, left.height() as usize);
    let (stages, conf) = net.infer_with_confidence(&l, &r, last_stage, params.kind)?;
    let last = stages
        .last()
        .ok_or_else(|| ModelError::Invalid("the network returned no stage".into()))?;
    let d = crate::ops::stage_to_full(last, h, w)?;
    let d = crate::net::tensor_to_disparity(&d)?;
    let c = confidence_map(&conf, &stages, &d, params)?;
    Ok((d, c))
}

impl SparsificationReport {
    /// One markdown table row: `| label | n | AUSE D1 (model / random) | AUSE EPE (...) | D1 all
    /// | D1 -10 % least confident | D1 -10 % random |`, shares in %.
    pub fn markdown_row(&self, label: &str) -> String {
        format!(
            "| {label} | {} | {:.2} / {:.2} | {:.3} / {:.3} | {:.2} | {:.2} | {:.2} |",
            self.n,
            100.0 * self.d1.ause,
            100.0 * self.d1.ause_random,
            self.epe.ause,
            self.epe.ause_random,
            100.0 * self.d1_all,
            100.0 * self.d1_drop10_confidence,
            100.0 * self.d1_drop10_random
        )
    }

    pub const MARKDOWN_HEADER: &'static str = "| confidence | pixels | AUSE D1 % (conf / random) | AUSE EPE px (conf / random) | D1 % | D1 % without the least confident 10 % | D1 % without a random 10 % |\n|---|---|---|---|---|---|---|";
}

#[cfg(test)]
mod tests {
    use super::*;

    fn plane(v: &[f32]) -> Plane<f32> {
        Plane::from_vec(v.len(), 1, v.to_vec()).unwrap()
    }

    #[test]
    fn sparsification_by_hand() {
        // gt 10 everywhere; errors 4, 0, 2, 1 (only the 4 is a D1 outlier: > 3 px and > 0.5 px).
        let pred = plane(&[14.0, 10.0, 8.0, 11.0, 3.0]);
        let conf = plane(&[0.1, 0.9, 0.5, 0.2, 0.7]);
        let mut s = Sparsification::default();
        // the last pixel has no ground truth
        let gt5 = plane(&[10.0, 10.0, 10.0, 10.0, 0.0]);
        s.add(&pred, &gt5, &conf).unwrap();
        assert_eq!(s.len(), 4);
        let r = s.report(4, 1);
        assert_eq!(r.epe.fractions, vec![0.0, 0.25, 0.5, 0.75]);
        // removal by confidence: errors 4, 1, 2, 0; oracle: 4, 2, 1, 0.
        assert_eq!(r.epe.model, vec![7.0 / 4.0, 1.0, 1.0, 0.0]);
        assert_eq!(r.epe.oracle, vec![7.0 / 4.0, 1.0, 0.5, 0.0]);
        // differences 0, 0, 0.5, 0 over steps of 0.25: two triangles of 0.25 * 0.5 / 2
        assert!((r.epe.ause - 0.125).abs() < 1e-12);
        // D1: the one outlier goes first in both orders -> zero area.
        assert_eq!(r.d1.model, vec![0.25, 0.0, 0.0, 0.0]);
        assert_eq!(r.d1.oracle, r.d1.model);
        assert_eq!(r.d1.ause, 0.0);
        assert_eq!(r.d1_all, 0.25);
        // 10 % of 4 pixels rounds to none removed
        assert_eq!(r.d1_drop10_confidence, 0.25);
        // an inverted confidence is worse than the model's
        let inv = plane(&[0.9, 0.1, 0.5, 0.8, 0.0]);
        let mut si = Sparsification::default();
        si.add(&pred, &gt5, &inv).unwrap();
        let ri = si.report(4, 1);
        // removal by errors 0, 2, 1, 4 -> remaining means 7/4, 7/3, 5/2, 4
        assert_eq!(ri.epe.model, vec![7.0 / 4.0, 7.0 / 3.0, 2.5, 4.0]);
        // differences to the oracle: 0, 4/3, 2, 4
        let want = 0.25 * ((0.0 + 4.0 / 3.0) + (4.0 / 3.0 + 2.0) + (2.0 + 4.0)) / 2.0;
        assert!(
            (ri.epe.ause - want).abs() < 1e-12,
            "{} vs {want}",
            ri.epe.ause
        );
        assert!(s.add(&pred, &plane(&[1.0]), &conf).is_err());
    }

    #[test]
    fn random_curve_is_a_permutation_and_ten_percent_is_removed() {
        // 100 pixels, errors i / 10, confidence decreasing with the error: the model is the oracle.
        let n = 100;
        let gt = Plane::filled(n, 1, 50.0f32);
        let pred = Plane::from_vec(n, 1, (0..n).map(|i| 50.0 + i as f32 / 10.0).collect()).unwrap();
        let conf =
            Plane::from_vec(n, 1, (0..n).map(|i| 1.0 - i as f32 / n as f32).collect()).unwrap();
        let mut s = Sparsification::default();
        s.add(&pred, &gt, &conf).unwrap();
        let r = s.report(10, 7);
        assert!(r.epe.ause.abs() < 1e-12);
        assert!(r.epe.ause_random > 0.0);
        // at fraction 0 all three agree (the mean of everything)
        assert_eq!(r.epe.random[0], r.epe.model[0]);
        // errors above 3 px and 5 % of 50 (2.5 px): i >= 31 -> 69 outliers; the 10 least
        // confident are outliers.
        assert!((r.d1_all - 0.69).abs() < 1e-12);
        assert!((r.d1_drop10_confidence - 59.0 / 90.0).abs() < 1e-12);
    }

    #[test]
    fn separable_upsampling_equals_stage_to_full() {
        let dev = candle_core::Device::Cpu;
        for (w, h) in [(13usize, 9usize), (40, 16), (1, 1), (70, 37), (8, 3)] {
            for f in [1usize, 2, 8] {
                let (hs, ws) = (h.div_ceil(f), w.div_ceil(f));
                let v: Vec<f32> = (0..2 * hs * ws)
                    .map(|i| ((i * 37) % 11) as f32 * 0.3)
                    .collect();
                let t = candle_core::Tensor::from_vec(v, (2, 1, hs, ws), &dev).unwrap();
                let want: Vec<f32> = crate::ops::stage_to_full(&t, h, w)
                    .unwrap()
                    .narrow(0, 0, 1)
                    .unwrap()
                    .flatten_all()
                    .unwrap()
                    .to_vec1()
                    .unwrap();
                let mut got = vec![7.0; w * h];
                stage_to_full_plane(&t, w, h, &mut got).unwrap();
                assert_eq!(got.len(), want.len());
                for (a, b) in got.iter().zip(&want) {
                    assert!((a - b).abs() < 1e-5, "{w}x{h} f {f}: {a} vs {b}");
                }
            }
        }
        let t = candle_core::Tensor::zeros((1, 1, 3, 3), candle_core::DType::F32, &dev).unwrap();
        assert!(stage_to_full_plane(&t, 50, 50, &mut vec![0.0; 2500]).is_err());
        assert!(stage_to_full_plane(&t, 24, 24, &mut [0.0; 3]).is_err());
    }

    #[test]
    fn confidence_map_upsamples_clamps_and_lowers_occluded_and_refined_pixels() {
        let dev = candle_core::Device::Cpu;
        let t = |v: Vec<f32>, h: usize, w: usize| {
            candle_core::Tensor::from_vec(v, (1, 1, h, w), &dev).unwrap()
        };
        let c = t(vec![0.5f32, 1.5, 0.25, -1.0], 2, 2);
        let flat = Plane::filled(13, 9, 2.0f32);
        let plain = ConfidenceParams::network_only(ConfidenceKind::Mass);
        let m = confidence_map(&c, &[], &flat, &plain).unwrap();
        assert_eq!((m.width, m.height), (13, 9));
        assert!(m.data.iter().all(|v| (0.0..=1.0).contains(v)));
        // Disparity with a step: the far side next to it is occluded in the right view.
        let mut d = Plane::filled(13, 9, 2.0f32);
        for y in 0..9 {
            for x in 6..13 {
                d.set(x, y, 6.0);
            }
        }
        let p = ConfidenceParams {
            occluded_factor: 0.0,
            ..plain
        };
        let ones = t(vec![1.0; 4], 2, 2);
        let mo = confidence_map(&ones, &[], &d, &p).unwrap();
        let mut mask = Mask::new(13, 9);
        occlusion_mask(&d, &OcclusionParams::default(), &mut mask);
        assert!(mask.data.iter().any(|&o| o != 0));
        for (v, &o) in mo.data.iter().zip(&mask.data) {
            assert_eq!(*v, if o != 0 { 0.0 } else { 1.0 });
        }
        assert_eq!(
            confidence_map_with_mask(&ones, &[], &d, Some(&mask), &p).unwrap(),
            mo
        );
        assert!(confidence_map_with_mask(&ones, &[], &d, Some(&Mask::new(2, 2)), &p).is_err());
        let g = confidence_to_gray(&mo);
        assert_eq!(
            g.get_pixel(0, 0).0[0],
            if mask.get(0, 0) != 0 { 0 } else { 255 }
        );
        // Refinement term: the first stage said 2 px everywhere, the prediction 2 or 6 px.
        let stage0 = t(vec![2.0; 4], 2, 2);
        let pr = ConfidenceParams {
            refine_tau_px: Some(4.0),
            ..plain
        };
        let mr = confidence_map(&ones, &[stage0.clone(), stage0], &d, &pr).unwrap();
        for (v, &dd) in mr.data.iter().zip(&d.data) {
            let want = (-(dd - 2.0f32).abs() / 4.0).exp();
            assert!((v - want).abs() < 1e-5, "{v} vs {want}");
        }
        // a size mismatch between confidence and disparity is impossible: the map takes the
        // disparity's size; a single stage (no refinement) leaves the term out
        let single = confidence_map(&ones, &[t(vec![9.0; 4], 2, 2)], &d, &pr).unwrap();
        assert!(single.data.iter().all(|v| *v == 1.0));
    }

    #[test]
    fn the_two_parts_into_caller_buffers_equal_the_map() {
        let dev = candle_core::Device::Cpu;
        let t = |v: Vec<f32>| candle_core::Tensor::from_vec(v, (1, 1, 2, 2), &dev).unwrap();
        let mut d = Plane::filled(13, 9, 2.0f32);
        for y in 0..9 {
            for x in 6..13 {
                d.set(x, y, 6.0);
            }
        }
        let (conf, stage0) = (t(vec![0.9, 0.3, f32::NAN, 1.7]), t(vec![2.0; 4]));
        let stages = [stage0.clone(), stage0];
        let p = ConfidenceParams::default();
        let want = confidence_map(&conf, &stages, &d, &p).unwrap();
        let mut mask = Mask::new(13, 9);
        occlusion_mask(&d, &OcclusionParams::default(), &mut mask);
        let mut got = vec![9.0f32; 13 * 9];
        network_confidence_into(&conf, &stages, &d, &p, &mut got).unwrap();
        lower_occluded(&mut got, &mask.data, p.occluded_factor).unwrap();
        assert_eq!(got, want.data);
        assert!(lower_occluded(&mut got, &mask.data[1..], 0.5).is_err());
        assert!(network_confidence_into(&conf, &stages, &d, &p, &mut got[1..]).is_err());
        let mut bytes = vec![0u8; got.len()];
        confidence_to_u8_into(&got, &mut bytes).unwrap();
        assert_eq!(bytes, confidence_to_gray(&want).into_raw());
        assert_eq!(
            [0.0, 0.5, 1.0, 2.0, -1.0, f32::NAN].map(confidence_to_u8),
            [0, 128, 255, 255, 0, 0]
        );
        assert!(confidence_to_u8_into(&got, &mut bytes[1..]).is_err());
    }

    /// The 8-bit conversion without `round` equals `round(255 clamp(c))` everywhere: a dense
    /// sweep of [0, 1] (every f32 near each half step), values outside it and non-values.
    #[test]
    fn u8_conversion_equals_rounding_the_clamped_value() {
        let reference = |c: f32| (c.clamp(0.0, 1.0) * 255.0).round() as u8;
        let mut values = vec![f32::NAN, f32::INFINITY, f32::NEG_INFINITY, -0.0, 1e-30, 7.0];
        for k in 0..=510u32 {
            // around every half step k / 510: the nearest floats on both sides
            let x = k as f32 / 510.0;
            let mut lo = x;
            let mut hi = x;
            for _ in 0..8 {
                values.extend([lo, hi]);
                lo = f32::from_bits(lo.to_bits().saturating_sub(1));
                hi = f32::from_bits(hi.to_bits() + 1);
            }
        }
        values.extend((0..100_000).map(|i| i as f32 / 100_000.0));
        for c in values {
            assert_eq!(confidence_to_u8(c), reference(c), "c = {c:e}");
        }
    }
}
