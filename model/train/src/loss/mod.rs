//! Unsupervised losses (paper Sec 4.3, Eq 9-13) and the supervised L1 of the combined mode (Sec 5.5).
//!
//! All tensors are candle tensors on the training device; images are `(B, 3, H, W)` RGB in `[0, 1]`,
//! disparities `(B, 1, H_s, W_s)` in full-resolution pixels (the network contract).
//!
//! * Reconstruction (Eq 9): the right image is warped to the left view with the predicted left
//!   disparity by horizontal linear sampling ([`warp_horizontal`]: floor and lerp; gradients
//!   to the image and to the disparity; samples beyond the border take the border column).
//!   `C^r = alpha (1 - SSIM) / 2 + (1 - alpha) |I - I~|`, SSIM over 3x3 windows (box filter by
//!   shifted sums, replicate padding, constants `C1 = 0.01^2`, `C2 = 0.03^2` as in Godard et al.),
//!   both terms averaged over the 3 colour channels. The warp and the cost are one candle op each
//!   with its own backward pass (module `fused`: the composed form cost most of a training step in
//!   allocations).
//! * ASW aggregation (Eq 10): see [`asw`] for the exact window, the intensity scale (0..255 luma,
//!   gamma 2) and the exact adjoint rewrite that makes it cheap; weights carry no gradient.
//! * Smoothness (Eq 11): `|dx d| exp(-|dx I|) + |dy d| exp(-|dy I|)` with forward differences, the
//!   image gradient averaged over channels on the 0..1 scale (Godard et al.); the differences of the
//!   last column/row are zero. The disparity is normalised before differencing ([`SmoothNorm`]);
//!   default: divided by the image width, as in Godard et al.'s formulation the paper follows
//!   (their disparities are fractions of the width). Departure from a literal reading (pixels),
//!   because on pixel units `w2 = 0.15` would dominate the photometric term.
//! * Total (Eq 12-13): `C = w1 C^ar + w2 C^s` averaged over the pixels the keep-mask keeps, per image,
//!   then averaged over the batch. Paper: `w1 = 0.85`, `w2 = 0.15`, `alpha = 0.8`, `k = 16`.
//! * Anytime stages: every stage is bilinearly upsampled to full size ([`gousm_model::ops::stage_to_full`]: a
//!   differentiable pair of matmuls with fixed interpolation matrices, half-pixel centres, by the
//!   stage's power-of-two factor, then cropped) and gets the full loss; the
//!   stage losses are summed with `stage_weights` (default all 1; the paper does not give them).
//! * Option `mask_in_aggregation` (default off = the paper): also drop masked pixels from the
//!   support of Eq 10, so occluded costs do not leak into the aggregated cost of kept neighbours.
//! * Supervised term (combined mode, Sec 5.5, and the supervised pretraining of the default
//!   recipe): L1 as in the paper, or the smooth L1 (Huber, threshold 1 px) of PSMNet / GwcNet
//!   (`supervised_kind`), averaged over the pixels with ground truth, on every anytime stage.
//!   [`UnsupervisedLoss::supervised_only`] computes it alone, without the photometric terms
//!   (departure: the paper's combined mode always adds both; pretraining on exact synthetic
//!   ground truth first is cheaper per step and converges much faster than the photometric loss).

pub mod asw;
mod fused;

pub use fused::{reconstruction_cost, smoothness_weights, warp_horizontal};

use candle_core::{D, DType, Device, Tensor};
use serde::{Deserialize, Serialize};

use asw::AswAggregator;
use gousm_model::error::{ModelError, Result};
use gousm_model::ops::stage_to_full;
use gousm_model::plane::{Mask, Plane};

/// How the disparity is normalised in the smoothness term (Eq 11).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum SmoothNorm {
    /// Raw full-resolution pixels.
    Pixels,
    /// Divided by the image width (Godard et al.), the default.
    #[default]
    Width,
    /// Divided by the per-image mean disparity (Monodepth2 style).
    Mean,
}

/// Loss weights and parameters (TOML/serde; missing fields take the paper's values).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct LossConfig {
    /// Weight of the aggregated reconstruction cost (paper 0.85).
    pub w1: f32,
    /// Weight of the smoothness cost (paper 0.15).
    pub w2: f32,
    /// SSIM share of Eq 9 (paper 0.8).
    pub alpha: f32,
    /// ASW half window, window `2k x 2k` (paper 16); 0 = no aggregation.
    pub k: usize,
    /// ASW weight temperature on the 0..255 luma scale (paper 2).
    pub asw_gamma: f32,
    /// Also remove masked pixels from the ASW support (departure; default false = paper).
    pub mask_in_aggregation: bool,
    pub smooth_norm: SmoothNorm,
    /// Weight per anytime stage 0 (1/8) .. 3 (full); missing entries take the last value.
    pub stage_weights: Vec<f32>,
    /// Weight of the supervised L1 term in the combined mode (used only where GT exists).
    pub supervised_weight: f32,
    /// Form of the supervised term: `l1` (paper) or `smooth_l1` (Huber, 1 px).
    pub supervised_kind: SupervisedKind,
}

/// Form of the supervised term.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum SupervisedKind {
    /// `|d - gt|` (paper Sec 5.5).
    #[default]
    L1,
    /// `0.5 e^2` for `|e| < 1`, `|e| - 0.5` beyond (PSMNet, GwcNet).
    SmoothL1,
}

impl SupervisedKind {
    /// Per-pixel penalty of the error `e` (any shape).
    pub fn penalty(self, e: &Tensor) -> candle_core::Result<Tensor> {
        let a = e.abs()?;
        match self {
            Self::L1 => Ok(a),
            Self::SmoothL1 => {
                // 0.5 min(a,1)^2 + max(a-1, 0): equal to the Huber loss, differentiable everywhere
                let m = a.minimum(1f32)?;
                let quad = m.sqr()?.affine(0.5, 0.0)?;
                let lin = (a - 1.0)?.relu()?;
                quad + lin
            }
        }
    }
}

impl Default for LossConfig {
    fn default() -> Self {
        Self {
            w1: 0.85,
            w2: 0.15,
            alpha: 0.8,
            k: 16,
            asw_gamma: 2.0,
            mask_in_aggregation: false,
            smooth_norm: SmoothNorm::Width,
            stage_weights: vec![1.0, 1.0, 1.0, 1.0],
            supervised_weight: 1.0,
            supervised_kind: SupervisedKind::L1,
        }
    }
}

impl LossConfig {
    pub fn stage_weight(&self, s: usize) -> f32 {
        self.stage_weights
            .get(s)
            .or(self.stage_weights.last())
            .copied()
            .unwrap_or(1.0)
    }

    pub fn validate(&self) -> Result<()> {
        let bad = |m: String| Err(ModelError::Invalid(m));
        if !(0.0..=1.0).contains(&self.alpha) {
            return bad(format!("loss.alpha = {} must be in [0, 1]", self.alpha));
        }
        if self.asw_gamma.is_nan() || self.asw_gamma <= 0.0 {
            return bad(format!("loss.asw_gamma = {} must be > 0", self.asw_gamma));
        }
        if self.w1 < 0.0 || self.w2 < 0.0 || !self.w1.is_finite() || !self.w2.is_finite() {
            return bad(format!("loss.w1/w2 = {}/{} must be >= 0", self.w1, self.w2));
        }
        if self
            .stage_weights
            .iter()
            .any(|w| !w.is_finite() || *w < 0.0)
        {
            return bad(format!(
                "loss.stage_weights = {:?} must be >= 0",
                self.stage_weights
            ));
        }
        Ok(())
    }
}

/// Eq 11 per pixel, `(B,1,H,W)`; `disp` `(B,1,H,W)` at image size, `weights` the left image's
/// [`smoothness_weights`].
pub fn smoothness_cost(
    disp: &Tensor,
    weights: &Tensor,
    norm: SmoothNorm,
) -> candle_core::Result<Tensor> {
    fused::smoothness_terms(&normalised(disp, norm)?, weights)
}

/// The disparity as Eq 11 differentiates it ([`SmoothNorm`]).
fn normalised(disp: &Tensor, norm: SmoothNorm) -> candle_core::Result<Tensor> {
    match norm {
        SmoothNorm::Pixels => Ok(disp.clone()),
        SmoothNorm::Width => disp.affine(1.0 / disp.dim(3)? as f64, 0.0),
        SmoothNorm::Mean => {
            let m = disp
                .mean_keepdim(D::Minus1)?
                .mean_keepdim(2)?
                .affine(1.0, 1e-3)?;
            disp.broadcast_div(&m)
        }
    }
}

/// Rec. 601 luma of image `b` of `(B,3,H,W)` on the 0..255 scale (the ASW intensity).
pub fn luma255(left: &Tensor, b: usize) -> Result<Plane<f32>> {
    let (_, c, h, w) = left.dims4()?;
    let img = left
        .get(b)?
        .to_dtype(DType::F32)?
        .flatten_all()?
        .to_vec1::<f32>()?;
    let n = h * w;
    let data = if c >= 3 {
        (0..n)
            .map(|i| 255.0 * (0.299 * img[i] + 0.587 * img[n + i] + 0.114 * img[2 * n + i]))
            .collect()
    } else {
        img[..n].iter().map(|v| 255.0 * v).collect()
    };
    Ok(Plane {
        width: w,
        height: h,
        data,
    })
}

/// Scalar parts of a loss evaluation (for logging).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct LossParts {
    pub reconstruction: f32,
    pub smoothness: f32,
    pub supervised: f32,
    pub total: f32,
}

/// The full GOAT/baseline loss (Eq 9-13) with reusable ASW scratch.
#[derive(Debug, Clone)]
pub struct UnsupervisedLoss {
    pub cfg: LossConfig,
    agg: AswAggregator,
}

/// Per-image weights: `g = A^T o` for the reconstruction term, `o` for the smoothness term.
struct PixelWeights {
    recon: Tensor,
    smooth: Tensor,
}

impl UnsupervisedLoss {
    pub fn new(cfg: LossConfig) -> Result<Self> {
        cfg.validate()?;
        let agg = AswAggregator::new(cfg.k, cfg.asw_gamma);
        Ok(Self { cfg, agg })
    }

    /// `occluded`: one mask per batch image at full size (1 = occluded/excluded), or `None` for
    /// "train on all pixels" (GOAT epoch 1 and the baseline).
    fn pixel_weights(&mut self, left: &Tensor, occluded: Option<&[Mask]>) -> Result<PixelWeights> {
        let (b, _, h, w) = left.dims4()?;
        if let Some(m) = occluded
            && (m.len() != b || m.iter().any(|m| m.width != w || m.height != h))
        {
            return Err(ModelError::Shape(format!(
                "{} occlusion masks for a batch of {b} images of {w}x{h}",
                m.len()
            )));
        }
        let mut g_all = Vec::with_capacity(b * h * w);
        let mut o_all = Vec::with_capacity(b * h * w);
        let mut outer = Plane::<f32>::new(w, h);
        let mut support = Plane::<f32>::new(w, h);
        let mut g = Plane::<f32>::new(w, h);
        for i in 0..b {
            let kept = occluded.map(|m| &m[i]);
            let nkept = kept.map_or(h * w, |m| m.data.iter().filter(|v| **v == 0).count());
            let norm = if nkept > 0 {
                1.0 / (nkept as f32 * b as f32)
            } else {
                0.0
            };
            for (j, o) in outer.data.iter_mut().enumerate() {
                let keep = kept.is_none_or(|m| m.data[j] == 0);
                *o = if keep { norm } else { 0.0 };
                support.data[j] = if keep { 1.0 } else { 0.0 };
            }
            let intensity = luma255(left, i)?;
            let sup = (self.cfg.mask_in_aggregation && kept.is_some()).then_some(&support);
            self.agg.adjoint(&intensity, &outer, sup, &mut g);
            g_all.extend_from_slice(&g.data);
            o_all.extend_from_slice(&outer.data);
        }
        let dev = left.device();
        Ok(PixelWeights {
            recon: Tensor::from_vec(g_all, (b, 1, h, w), dev)?,
            smooth: Tensor::from_vec(o_all, (b, 1, h, w), dev)?,
        })
    }

    /// The supervised term alone (pretraining): `supervised_weight` x the stage-weighted mean
    /// penalty over the pixels with ground truth (`gt > 0`). `None` when no pixel has a value.
    pub fn supervised_only(
        &self,
        stages: &[Tensor],
        gt: &Tensor,
    ) -> Result<Option<(Tensor, LossParts)>> {
        let (_, _, h, w) = gt.dims4()?;
        let valid = gt.gt(0f32)?.to_dtype(DType::F32)?;
        let n = valid.sum_all()?.to_scalar::<f32>()?;
        if n <= 0.0 || stages.is_empty() {
            return Ok(None);
        }
        let mut sup = Tensor::zeros((), DType::F32, gt.device())?;
        for (s, d) in stages.iter().enumerate() {
            let lw = self.cfg.stage_weight(s) as f64;
            if lw == 0.0 {
                continue;
            }
            let d = stage_to_full(d, h, w)?;
            let e = self.cfg.supervised_kind.penalty(&d.sub(gt)?)?;
            let l = e.mul(&valid)?.sum_all()?;
            sup = (sup + l.affine(lw / n as f64, 0.0)?)?;
        }
        let total = sup.affine(self.cfg.supervised_weight as f64, 0.0)?;
        let parts = LossParts {
            reconstruction: 0.0,
            smoothness: 0.0,
            supervised: sup.to_scalar::<f32>()?,
            total: total.to_scalar::<f32>()?,
        };
        Ok(Some((total, parts)))
    }

    /// Eq 9-13 summed over the anytime stages, plus (combined mode) the supervised L1 against
    /// `gt` `(B,1,H,W)` where `gt > 0` (0 = no value). Returns the scalar loss tensor and its parts.
    pub fn compute(
        &mut self,
        left: &Tensor,
        right: &Tensor,
        stages: &[Tensor],
        occluded: Option<&[Mask]>,
        gt: Option<&Tensor>,
    ) -> Result<(Tensor, LossParts)> {
        let (_, _, h, w) = left.dims4()?;
        if stages.is_empty() {
            return Err(ModelError::Invalid("loss over zero anytime stages".into()));
        }
        let pw = self.pixel_weights(left, occluded)?;
        let smooth_weights = smoothness_weights(left)?;
        let dev = left.device();
        let mut recon = Tensor::zeros((), DType::F32, dev)?;
        let mut smooth = Tensor::zeros((), DType::F32, dev)?;
        let mut sup = Tensor::zeros((), DType::F32, dev)?;
        let gt_valid = match gt {
            Some(g) => {
                let valid = g.gt(0f32)?.to_dtype(DType::F32)?;
                let n = valid.sum_all()?.to_scalar::<f32>()?;
                (n > 0.0).then_some((g.clone(), valid, n))
            }
            None => None,
        };
        for (s, d) in stages.iter().enumerate() {
            let lw = self.cfg.stage_weight(s) as f64;
            if lw == 0.0 {
                continue;
            }
            let d = stage_to_full(d, h, w)?;
            let warped = warp_horizontal(right, &d)?;
            let cr = reconstruction_cost(left, &warped, self.cfg.alpha)?;
            recon = (recon + cr.mul(&pw.recon)?.sum_all()?.affine(lw, 0.0)?)?;
            let cs = smoothness_cost(&d, &smooth_weights, self.cfg.smooth_norm)?;
            smooth = (smooth + cs.mul(&pw.smooth)?.sum_all()?.affine(lw, 0.0)?)?;
            if let Some((g, valid, n)) = &gt_valid {
                let l1 = self
                    .cfg
                    .supervised_kind
                    .penalty(&d.sub(g)?)?
                    .mul(valid)?
                    .sum_all()?;
                sup = (sup + l1.affine(lw / *n as f64, 0.0)?)?;
            }
        }
        let total =
            (recon.affine(self.cfg.w1 as f64, 0.0)? + smooth.affine(self.cfg.w2 as f64, 0.0)?)?;
        let total = if gt_valid.is_some() {
            (total + sup.affine(self.cfg.supervised_weight as f64, 0.0)?)?
        } else {
            total
        };
        let parts = LossParts {
            reconstruction: recon.to_scalar::<f32>()?,
            smoothness: smooth.to_scalar::<f32>()?,
            supervised: sup.to_scalar::<f32>()?,
            total: total.to_scalar::<f32>()?,
        };
        Ok((total, parts))
    }
}

/// Converts a disparity plane to a `(1,1,H,W)` tensor.
pub fn plane_to_tensor(p: &Plane<f32>, dev: &Device) -> Result<Tensor> {
    Ok(Tensor::from_vec(
        p.data.clone(),
        (1, 1, p.height, p.width),
        dev,
    )?)
}

/// The photometric terms written with candle's element-wise ops, as they were before [`fused`]:
/// the reference its ops are tested against (values, and gradients from candle's autograd).
#[cfg(test)]
pub(crate) mod composed {
    use super::SmoothNorm;
    use candle_core::{DType, Tensor};

    /// Eq 11 per pixel, `(B,1,H,W)`; `disp` `(B,1,H,W)` at image size.
    pub(super) fn smoothness_cost(
        disp: &Tensor,
        left: &Tensor,
        norm: SmoothNorm,
    ) -> candle_core::Result<Tensor> {
        let (_, _, h, w) = disp.dims4()?;
        let d = super::normalised(disp, norm)?;
        let grad = |t: &Tensor, dim: usize, n: usize| -> candle_core::Result<Tensor> {
            t.narrow(dim, 1, n - 1)?.sub(&t.narrow(dim, 0, n - 1)?)
        };
        let term = |dim: usize, n: usize| -> candle_core::Result<Tensor> {
            if n < 2 {
                return d.zeros_like();
            }
            let dd = grad(&d, dim, n)?.abs()?;
            let di = grad(left, dim, n)?.abs()?.mean_keepdim(1)?;
            let e = di.neg()?.exp()?.detach();
            dd.mul(&e)?.pad_with_zeros(dim, 0, 1)
        };
        term(3, w)? + term(2, h)?
    }

    /// Horizontal linear sampling: `out[b,c,y,x] = img[b,c,y, x - disp[b,0,y,x]]`, linear between the
    /// two neighbouring columns, clamped to the border. Gradients flow to `img` (through gather) and to
    /// `disp` (through the interpolation weight). `img` `(B,C,H,W)`, `disp` `(B,1,H,W)`, `W >= 2`.
    pub(super) fn warp_horizontal(img: &Tensor, disp: &Tensor) -> candle_core::Result<Tensor> {
        let (b, c, h, w) = img.dims4()?;
        let (db, dc, dh, dw) = disp.dims4()?;
        if (db, dc, dh, dw) != (b, 1, h, w) || w < 2 {
            candle_core::bail!(
                "warp_horizontal: image {:?} and disparity {:?} do not match (need W >= 2)",
                img.dims(),
                disp.dims()
            );
        }
        let xs = Tensor::arange(0f32, w as f32, img.device())?.reshape((1, 1, 1, w))?;
        let src = xs.broadcast_sub(disp)?.clamp(0f32, (w - 1) as f32)?;
        let x0 = src.detach().floor()?.minimum((w - 2) as f32)?;
        let frac = src.sub(&x0)?;
        let i0 = x0.to_dtype(DType::U32)?;
        let i1 = (&x0 + 1.0)?.to_dtype(DType::U32)?;
        let i0 = i0.broadcast_as((b, c, h, w))?.contiguous()?;
        let i1 = i1.broadcast_as((b, c, h, w))?.contiguous()?;
        let img = img.contiguous()?;
        let r0 = img.gather(&i0, 3)?;
        let r1 = img.gather(&i1, 3)?;
        r0.add(&r1.sub(&r0)?.broadcast_mul(&frac)?)
    }

    /// 3x3 box mean with replicate padding, by shifted sums (differentiable).
    pub(super) fn box3(x: &Tensor) -> candle_core::Result<Tensor> {
        let (_, _, h, w) = x.dims4()?;
        let p = x.pad_with_same(3, 1, 1)?;
        let sx = (p.narrow(3, 0, w)? + p.narrow(3, 1, w)?)?.add(&p.narrow(3, 2, w)?)?;
        let p = sx.pad_with_same(2, 1, 1)?;
        let s = (p.narrow(2, 0, h)? + p.narrow(2, 1, h)?)?.add(&p.narrow(2, 2, h)?)?;
        s.affine(1.0 / 9.0, 0.0)
    }

    /// SSIM over 3x3 windows, per pixel and channel, `(B,C,H,W)` in [-1, 1] (1 for identical images).
    pub(super) fn ssim3(x: &Tensor, y: &Tensor) -> candle_core::Result<Tensor> {
        const C1: f64 = 0.01 * 0.01;
        const C2: f64 = 0.03 * 0.03;
        let mx = box3(x)?;
        let my = box3(y)?;
        let sxx = box3(&x.sqr()?)?.sub(&mx.sqr()?)?;
        let syy = box3(&y.sqr()?)?.sub(&my.sqr()?)?;
        let sxy = box3(&x.mul(y)?)?.sub(&mx.mul(&my)?)?;
        let num = (mx.mul(&my)?.affine(2.0, C1)?).mul(&sxy.affine(2.0, C2)?)?;
        let den = (mx.sqr()? + my.sqr()?)?
            .affine(1.0, C1)?
            .mul(&(sxx + syy)?.affine(1.0, C2)?)?;
        num.div(&den)
    }

    /// Eq 9 per pixel: `alpha (1 - SSIM)/2 + (1 - alpha) |I - I~|`, channel mean, `(B,1,H,W)`.
    pub(super) fn reconstruction_cost(
        left: &Tensor,
        recon: &Tensor,
        alpha: f32,
    ) -> candle_core::Result<Tensor> {
        let ssim = ssim3(left, recon)?.mean_keepdim(1)?;
        let l1 = left.sub(recon)?.abs()?.mean_keepdim(1)?;
        let s = ssim.affine(-0.5 * alpha as f64, 0.5 * alpha as f64)?;
        s.add(&l1.affine((1.0 - alpha) as f64, 0.0)?)
    }
}

#[cfg(test)]
mod tests {

    #[test]
    fn smooth_l1_is_the_huber_loss() {
        let e = [-3.0f32, -1.0, -0.5, 0.0, 0.25, 1.0, 2.5];
        let t = Tensor::new(&e[..], &Device::Cpu).unwrap();
        let p = SupervisedKind::SmoothL1
            .penalty(&t)
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        let l1 = SupervisedKind::L1
            .penalty(&t)
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        for ((x, got), a) in e.iter().zip(p).zip(l1) {
            let want = if x.abs() < 1.0 {
                0.5 * x * x
            } else {
                x.abs() - 0.5
            };
            assert!((got - want).abs() < 1e-6, "{x}: {got} vs {want}");
            assert_eq!(a, x.abs());
        }
    }

    use super::composed::ssim3;
    use super::*;
    use gousm_model::rng::Rng;

    fn rand_t(shape: (usize, usize, usize, usize), lo: f32, hi: f32, rng: &mut Rng) -> Tensor {
        let n = shape.0 * shape.1 * shape.2 * shape.3;
        let v: Vec<f32> = (0..n).map(|_| rng.range(lo, hi)).collect();
        Tensor::from_vec(v, shape, &Device::Cpu).unwrap()
    }

    fn smooth_image(b: usize, h: usize, w: usize, seed: u64) -> Tensor {
        // band-limited texture so that finite differences see a smooth function
        let mut r = Rng::new(seed);
        let ph: Vec<f32> = (0..9)
            .map(|_| r.range(0.0, std::f32::consts::TAU))
            .collect();
        let mut v = Vec::with_capacity(b * 3 * h * w);
        for bi in 0..b {
            for c in 0..3 {
                for y in 0..h {
                    for x in 0..w {
                        let (xf, yf) = (x as f32, y as f32);
                        let s = 0.5
                            + 0.2 * (0.7 * xf + ph[c] + bi as f32).sin()
                            + 0.15 * (0.31 * xf + 0.5 * yf + ph[3 + c]).cos()
                            + 0.1 * (1.3 * xf - 0.2 * yf + ph[6 + c]).sin();
                        v.push(s);
                    }
                }
            }
        }
        Tensor::from_vec(v, (b, 3, h, w), &Device::Cpu).unwrap()
    }

    fn vec4(t: &Tensor) -> Vec<f32> {
        t.flatten_all().unwrap().to_vec1::<f32>().unwrap()
    }

    fn with_value(t: &Tensor, i: usize, delta: f32) -> Tensor {
        let mut v = vec4(t);
        v[i] += delta;
        Tensor::from_vec(v, t.dims(), &Device::Cpu).unwrap()
    }

    #[test]
    fn warp_gradients_match_finite_differences() {
        let mut rng = Rng::new(11);
        let (h, w) = (3, 9);
        let img = candle_core::Var::from_tensor(&rand_t((1, 2, h, w), 0.0, 1.0, &mut rng)).unwrap();
        // non-integer disparities away from integer boundaries (the map is piecewise linear)
        let dv: Vec<f32> = (0..h * w)
            .map(|_| rng.below(4) as f32 + rng.range(0.2, 0.8))
            .collect();
        let disp = candle_core::Var::from_tensor(
            &Tensor::from_vec(dv, (1, 1, h, w), &Device::Cpu).unwrap(),
        )
        .unwrap();
        let r = rand_t((1, 2, h, w), -1.0, 1.0, &mut rng);
        let f = |im: &Tensor, d: &Tensor| -> f32 {
            warp_horizontal(im, d)
                .unwrap()
                .mul(&r)
                .unwrap()
                .sum_all()
                .unwrap()
                .to_scalar()
                .unwrap()
        };
        let loss = warp_horizontal(img.as_tensor(), disp.as_tensor())
            .unwrap()
            .mul(&r)
            .unwrap()
            .sum_all()
            .unwrap();
        let g = loss.backward().unwrap();
        let gd = vec4(g.get(disp.as_tensor()).unwrap());
        let gi = vec4(g.get(img.as_tensor()).unwrap());
        let eps = 0.05;
        for (i, gdi) in gd.iter().enumerate() {
            let fd = (f(img.as_tensor(), &with_value(disp.as_tensor(), i, eps))
                - f(img.as_tensor(), &with_value(disp.as_tensor(), i, -eps)))
                / (2.0 * eps);
            assert!((fd - gdi).abs() < 1e-3, "disp {i}: fd {fd} vs {gdi}");
        }
        for (i, gii) in gi.iter().enumerate() {
            let fd = (f(&with_value(img.as_tensor(), i, eps), disp.as_tensor())
                - f(&with_value(img.as_tensor(), i, -eps), disp.as_tensor()))
                / (2.0 * eps);
            assert!((fd - gii).abs() < 1e-3, "img {i}: fd {fd} vs {gii}");
        }
    }

    #[test]
    fn warp_with_true_disparity_reconstructs_visible_pixels() {
        // left(x) = right(x - d) for a fronto-parallel plane at integer and fractional shifts
        let (h, w) = (4, 24);
        let mut rng = Rng::new(2);
        let right = rand_t((1, 3, h, w), 0.0, 1.0, &mut rng);
        let rv = vec4(&right);
        for d in [3.0f32, 5.5] {
            let disp = Tensor::full(d, (1, 1, h, w), &Device::Cpu).unwrap();
            let warped = vec4(&warp_horizontal(&right, &disp).unwrap());
            for c in 0..3 {
                for y in 0..h {
                    for x in 0..w {
                        let s = x as f32 - d;
                        if s < 0.0 {
                            continue; // left-exclusive
                        }
                        let (x0, f) = (s.floor() as usize, s - s.floor());
                        let at = |xx: usize| rv[(c * h + y) * w + xx.min(w - 1)];
                        let e = at(x0) * (1.0 - f) + at(x0 + 1) * f;
                        let got = warped[(c * h + y) * w + x];
                        assert!((got - e).abs() < 1e-6, "d {d} x {x}: {got} vs {e}");
                    }
                }
            }
        }
    }

    #[test]
    fn ssim_of_identical_images_is_one() {
        let mut rng = Rng::new(4);
        let x = rand_t((2, 3, 5, 7), 0.0, 1.0, &mut rng);
        let s = vec4(&ssim3(&x, &x).unwrap());
        assert!(s.iter().all(|v| (v - 1.0).abs() < 1e-4), "{s:?}");
        let y = rand_t((2, 3, 5, 7), 0.0, 1.0, &mut rng);
        let s = vec4(&ssim3(&x, &y).unwrap());
        assert!(s.iter().all(|v| *v < 0.999 && *v >= -1.0));
        let c = vec4(&reconstruction_cost(&x, &x, 0.8).unwrap());
        assert!(c.iter().all(|v| v.abs() < 1e-4));
    }

    #[test]
    fn ssim_matches_direct_formula_inside() {
        let mut rng = Rng::new(8);
        let (h, w) = (5, 6);
        let x = rand_t((1, 1, h, w), 0.0, 1.0, &mut rng);
        let y = rand_t((1, 1, h, w), 0.0, 1.0, &mut rng);
        let s = vec4(&ssim3(&x, &y).unwrap());
        let (xv, yv) = (vec4(&x), vec4(&y));
        let (py, px) = (2usize, 3usize);
        let mut n = [0f64; 5];
        for yy in py - 1..=py + 1 {
            for xx in px - 1..=px + 1 {
                let (a, b) = (xv[yy * w + xx] as f64, yv[yy * w + xx] as f64);
                n[0] += a;
                n[1] += b;
                n[2] += a * a;
                n[3] += b * b;
                n[4] += a * b;
            }
        }
        let n: Vec<f64> = n.iter().map(|v| v / 9.0).collect();
        let (mx, my) = (n[0], n[1]);
        let (vx, vy, cxy) = (n[2] - mx * mx, n[3] - my * my, n[4] - mx * my);
        let (c1, c2) = (1e-4, 9e-4);
        let e =
            (2.0 * mx * my + c1) * (2.0 * cxy + c2) / ((mx * mx + my * my + c1) * (vx + vy + c2));
        assert!(
            (s[py * w + px] as f64 - e).abs() < 1e-4,
            "{} vs {e}",
            s[py * w + px]
        );
    }

    fn small_cfg(k: usize) -> LossConfig {
        LossConfig {
            k,
            stage_weights: vec![0.5, 1.0],
            ..Default::default()
        }
    }

    #[test]
    fn loss_gradient_matches_finite_differences() {
        let (h, w) = (6, 12);
        let left = smooth_image(1, h, w, 1);
        let right = smooth_image(1, h, w, 2);
        let mut rng = Rng::new(3);
        let mut mask = Mask::new(w, h);
        mask.set(2, 2, 1);
        mask.set(9, 4, 1);
        let masks = [mask];
        for norm in [SmoothNorm::Width, SmoothNorm::Pixels] {
            let mut cfg = small_cfg(2);
            cfg.smooth_norm = norm;
            let mut loss = UnsupervisedLoss::new(cfg).unwrap();
            let d_half = rand_t((1, 1, h / 2, w / 2), 1.2, 2.8, &mut rng);
            let d_full = rand_t((1, 1, h, w), 1.2, 2.8, &mut rng);
            let v = candle_core::Var::from_tensor(&d_full).unwrap();
            let (total, _) = loss
                .compute(
                    &left,
                    &right,
                    &[d_half.clone(), v.as_tensor().clone()],
                    Some(&masks),
                    None,
                )
                .unwrap();
            let g = vec4(total.backward().unwrap().get(v.as_tensor()).unwrap());
            let mut f = |d: &Tensor| -> f64 {
                let (t, _) = loss
                    .compute(
                        &left,
                        &right,
                        &[d_half.clone(), d.clone()],
                        Some(&masks),
                        None,
                    )
                    .unwrap();
                t.to_scalar::<f32>().unwrap() as f64
            };
            let eps = 2e-3;
            let mut checked = 0;
            for i in (0..h * w).step_by(5) {
                let fd = (f(&with_value(&d_full, i, eps)) - f(&with_value(&d_full, i, -eps)))
                    / (2.0 * eps as f64);
                let tol = 2e-4 + 0.05 * fd.abs();
                assert!(
                    (fd - g[i] as f64).abs() < tol,
                    "{norm:?} px {i}: fd {fd} vs {}",
                    g[i]
                );
                checked += 1;
            }
            assert!(checked > 10);
        }
    }

    #[test]
    fn reconstruction_term_equals_masked_mean_of_aggregated_cost() {
        // End-to-end check of the adjoint rewrite: parts.reconstruction must equal the masked mean
        // of Eq 10 applied to Eq 9 (computed the direct way with the brute-force-tested forward).
        let (h, w, k) = (10, 14, 3);
        let left = smooth_image(2, h, w, 5);
        let right = smooth_image(2, h, w, 6);
        let mut rng = Rng::new(1);
        let disp = rand_t((2, 1, h, w), 0.5, 3.0, &mut rng);
        let masks: Vec<Mask> = (0..2)
            .map(|_| {
                Mask::from_vec(
                    w,
                    h,
                    (0..w * h).map(|_| rng.below(3).min(1) as u8 ^ 1).collect(),
                )
                .unwrap()
            })
            .collect();
        for in_agg in [false, true] {
            let cfg = LossConfig {
                k,
                stage_weights: vec![1.0],
                mask_in_aggregation: in_agg,
                ..Default::default()
            };
            let mut loss = UnsupervisedLoss::new(cfg).unwrap();
            let (_, parts) = loss
                .compute(
                    &left,
                    &right,
                    std::slice::from_ref(&disp),
                    Some(&masks),
                    None,
                )
                .unwrap();
            let cr =
                reconstruction_cost(&left, &warp_horizontal(&right, &disp).unwrap(), 0.8).unwrap();
            let mut agg = AswAggregator::new(k, 2.0);
            let mut expect = 0.0f64;
            for (b, mask) in masks.iter().enumerate() {
                let c = Plane::from_vec(w, h, vec4(&cr.get(b).unwrap())).unwrap();
                let sup = Plane::from_vec(
                    w,
                    h,
                    mask.data
                        .iter()
                        .map(|m| if *m == 0 { 1.0 } else { 0.0 })
                        .collect(),
                )
                .unwrap();
                let mut out = Plane::new(w, h);
                agg.aggregate(
                    &luma255(&left, b).unwrap(),
                    &c,
                    in_agg.then_some(&sup),
                    &mut out,
                );
                let (mut s, mut n) = (0.0f64, 0usize);
                for (v, m) in out.data.iter().zip(&mask.data) {
                    if *m == 0 {
                        s += *v as f64;
                        n += 1;
                    }
                }
                expect += s / n as f64 / 2.0;
            }
            assert!(
                (parts.reconstruction as f64 - expect).abs() < 1e-5,
                "{in_agg}: {} vs {expect}",
                parts.reconstruction
            );
        }
    }

    #[test]
    fn masked_pixels_do_not_contribute() {
        // Mask the right part (columns >= 8); disparities there further than k + 1 from kept
        // pixels (columns >= 8 + k + 1) may change freely without changing the loss, and they get no
        // gradient. Without the mask they do.
        let (h, w, k) = (6, 20, 2);
        let left = smooth_image(1, h, w, 7);
        let right = smooth_image(1, h, w, 8);
        let mut mask = Mask::new(w, h);
        for y in 0..h {
            for x in 8..w {
                mask.set(x, y, 1);
            }
        }
        let masks = [mask];
        let mut loss = UnsupervisedLoss::new(LossConfig {
            k,
            stage_weights: vec![1.0],
            ..Default::default()
        })
        .unwrap();
        let mut rng = Rng::new(6);
        let d = rand_t((1, 1, h, w), 1.0, 3.0, &mut rng);
        let v = candle_core::Var::from_tensor(&d).unwrap();
        let (t, _) = loss
            .compute(&left, &right, &[v.as_tensor().clone()], Some(&masks), None)
            .unwrap();
        let g = vec4(t.backward().unwrap().get(v.as_tensor()).unwrap());
        for y in 0..h {
            for x in 8 + k + 1..w {
                assert_eq!(g[y * w + x], 0.0, "({x},{y})");
            }
        }
        let mut dv = vec4(&d);
        for y in 0..h {
            for x in 12..w {
                dv[y * w + x] += 5.0;
            }
        }
        let d2 = Tensor::from_vec(dv, (1, 1, h, w), &Device::Cpu).unwrap();
        let (a, _) = loss
            .compute(&left, &right, std::slice::from_ref(&d), Some(&masks), None)
            .unwrap();
        let (b, _) = loss
            .compute(&left, &right, std::slice::from_ref(&d2), Some(&masks), None)
            .unwrap();
        assert_eq!(a.to_scalar::<f32>().unwrap(), b.to_scalar::<f32>().unwrap());
        let (a, _) = loss
            .compute(&left, &right, std::slice::from_ref(&d), None, None)
            .unwrap();
        let (b, _) = loss
            .compute(&left, &right, std::slice::from_ref(&d2), None, None)
            .unwrap();
        assert_ne!(a.to_scalar::<f32>().unwrap(), b.to_scalar::<f32>().unwrap());
    }

    #[test]
    fn supervised_term_is_masked_l1() {
        let (h, w) = (4, 6);
        let left = smooth_image(1, h, w, 1);
        let right = smooth_image(1, h, w, 2);
        let d = Tensor::full(2.0f32, (1, 1, h, w), &Device::Cpu).unwrap();
        let mut gv = vec![3.0f32; h * w];
        gv[0] = 0.0; // no value
        gv[1] = 10.0;
        let gt = Tensor::from_vec(gv, (1, 1, h, w), &Device::Cpu).unwrap();
        let mut loss = UnsupervisedLoss::new(LossConfig {
            stage_weights: vec![1.0],
            ..Default::default()
        })
        .unwrap();
        let (_, p) = loss.compute(&left, &right, &[d], None, Some(&gt)).unwrap();
        let n = (h * w - 1) as f32;
        let e = (8.0 + (n - 1.0) * 1.0) / n;
        assert!((p.supervised - e).abs() < 1e-5, "{} vs {e}", p.supervised);
        assert!(
            (p.total - (0.85 * p.reconstruction + 0.15 * p.smoothness + p.supervised)).abs() < 1e-5
        );
    }
}
