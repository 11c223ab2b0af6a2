//! Training and validation data: the synthetic world (rendered on demand, deterministic per index),
//! KITTI 2012/2015 training folders, KITTI raw drives and plain folders of pairs
//! ([`gousm_model::io::datasets`]), plus stereo-safe augmentation and random crops.
//!
//! Stereo-safe augmentation:
//! * photometric jitter (gamma, brightness, contrast, per-channel gain) drawn once and applied to
//!   **both** views, so the brightness-constancy assumption of the reconstruction loss still holds;
//! * horizontal flip only as "swap and mirror": the new left view is the mirrored right view and
//!   vice versa, which is again a rectified pair with positive disparities (mirroring one pair alone
//!   would turn disparities negative). The left ground truth does not describe the new left view,
//!   so a flipped sample carries no GT (it trains unsupervised only), and GOAT keeps separate masks
//!   for the flipped orientation;
//! * random crops at the same window in both views (disparities unchanged).

use std::path::{Path, PathBuf};
use std::sync::Mutex;

use image::RgbImage;
use image::imageops::FilterType;
use serde::{Deserialize, Serialize};

use gousm_model::classical::{self, CensusSgmParams, ProxyFilter};
use gousm_model::error::{ModelError, Result};
use gousm_model::io::{self, datasets::StereoPairPaths};
use gousm_model::plane::{DisparityMap, Mask, Plane};
use gousm_model::rng::Rng;
use gousm_model::synth::{self, SynthConfig};

/// Training and validation target for the synthetic world's sky. The sky is at infinity (true
/// disparity 0), but the world writes 0, which KITTI's convention and our loss read as "no value":
/// with no target there, the network learned nothing about the sky and put near obstacles in it.
/// 1e-3 px passes the loss's `gt > 0` validity rule and is 0 under every metric threshold; its depth
/// is the metrics' 80 m cap. Real datasets keep 0 as "no value".
pub const SKY_DISPARITY_PX: f32 = 1e-3;

/// The synthetic ground truth with the sky (the only 0 the world writes) given its far target.
fn sky_as_far(mut gt: DisparityMap) -> DisparityMap {
    for d in &mut gt.data {
        if *d == 0.0 {
            *d = SKY_DISPARITY_PX;
        }
    }
    gt
}

/// One stereo sample in memory.
#[derive(Clone, Debug)]
pub struct Sample {
    pub left: RgbImage,
    pub right: RgbImage,
    /// Left-view GT disparity (0 = no value), if known.
    pub gt: Option<DisparityMap>,
    /// The ground truth of the swap-and-mirror flipped pair ([`flip_pair`]: its left view is
    /// the mirrored right one), if known: proxy labels of that pair when
    /// [`ProxyLabels::flipped`]; the synthetic world renders no right-view disparity.
    pub gt_flipped: Option<DisparityMap>,
    /// Exact or GT-derived occlusion mask (1 = occluded), for the occ/noc split of the metrics.
    pub occ: Option<Mask>,
    /// (focal px, baseline m) for the depth metrics, if known.
    pub calib: Option<(f32, f32)>,
}

/// Where samples come from.
#[derive(Debug)]
pub enum Source {
    /// `count` scenes of the synthetic world, scene `i` rendered from seed `seed + i`.
    Synthetic {
        cfg: SynthConfig,
        seed: u64,
        count: usize,
        /// Vary focal length (x0.75..1.3) and baseline (x0.6..1.2) per scene, so the network does
        /// not learn one rig's disparity distribution.
        vary_camera: bool,
        /// Image sizes: scene `i` is rendered at `rigs[i % n]`, focal length scaled with the
        /// width (empty = `cfg`'s size).
        rigs: Vec<(usize, usize)>,
    },
    /// Pairs on disk.
    Files(Vec<StereoPairPaths>),
    /// Several datasets one after the other; `index[i]` = (part, sample of that part).
    Concat {
        parts: Vec<Dataset>,
        index: Vec<(usize, usize)>,
    },
}

/// How [`Dataset::with_proxy_labels`] labels unlabelled pairs.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ProxyLabels {
    pub matcher: CensusSgmParams,
    pub filter: ProxyFilter,
    /// Also label the flipped pair, so that a flipped sample keeps a supervised term (a flip
    /// drops the ground truth of its sample otherwise: the synthetic world has no right-view
    /// disparity, but the classical matcher runs on the flipped pair as on any other).
    pub flipped: bool,
}

/// A list of samples with an optional in-memory cache of decoded/rendered samples.
#[derive(Debug)]
pub struct Dataset {
    pub name: String,
    source: Source,
    /// Label pairs on disk that have no ground truth with the classical matcher's
    /// left-right-checked disparities ([`Dataset::with_proxy_labels`]).
    proxy: Option<ProxyLabels>,
    /// Pairs on disk are resized by this factor as they load ([`Dataset::scaled`]).
    scale: f32,
    cache: Vec<Mutex<Option<Sample>>>,
    cache_enabled: bool,
}

impl Dataset {
    pub fn synthetic(cfg: SynthConfig, seed: u64, count: usize, vary_camera: bool) -> Result<Self> {
        Self::synthetic_rigs(cfg, &[], seed, count, vary_camera)
    }

    /// [`Dataset::synthetic`] with scene `i` rendered at `rigs[i % rigs.len()]` (`[w, h]`) and the
    /// focal length scaled by `w / cfg.width` (the same field of view); empty `rigs` = `cfg`'s size.
    pub fn synthetic_rigs(
        cfg: SynthConfig,
        rigs: &[[usize; 2]],
        seed: u64,
        count: usize,
        vary_camera: bool,
    ) -> Result<Self> {
        cfg.validate()?;
        for &[w, h] in rigs {
            let c = rig(&cfg, (w, h));
            c.validate().map_err(|e| {
                ModelError::Invalid(format!("data.synth_rigs entry [{w}, {h}]: {e}"))
            })?;
        }
        if count == 0 {
            return Err(ModelError::Invalid(
                "synthetic dataset with 0 scenes".into(),
            ));
        }
        let sizes = if rigs.is_empty() {
            format!("{}x{}", cfg.width, cfg.height)
        } else {
            rigs.iter()
                .map(|[w, h]| format!("{w}x{h}"))
                .collect::<Vec<_>>()
                .join(" + ")
        };
        Ok(Self::with_source(
            format!("synthetic {count} scenes {sizes} seed {seed}"),
            Source::Synthetic {
                cfg,
                seed,
                count,
                vary_camera,
                rigs: rigs.iter().map(|&[w, h]| (w, h)).collect(),
            },
        ))
    }

    /// The datasets `parts` one after the other, each sample of part `k` repeated `parts[k].1`
    /// times per pass (each repetition is its own index, so it gets its own augmentation and GOAT
    /// mask). Samples are cached by their part.
    pub fn concat(parts: Vec<(Dataset, usize)>) -> Self {
        let mut index = Vec::new();
        let mut names = Vec::new();
        let mut datasets = Vec::new();
        for (k, (d, repeat)) in parts.into_iter().enumerate() {
            for _ in 0..repeat.max(1) {
                index.extend((0..d.len()).map(|i| (k, i)));
            }
            names.push(if repeat > 1 {
                format!("{} x{repeat}", d.name)
            } else {
                d.name.clone()
            });
            datasets.push(d);
        }
        let mut d = Self::with_source(
            names.join(" + "),
            Source::Concat {
                parts: datasets,
                index,
            },
        );
        d.cache_enabled = false;
        d
    }

    /// Any layout [`io::datasets::detect`] understands. Empty folders are an error naming the folder.
    pub fn folder(dir: &Path) -> Result<Self> {
        let pairs = io::datasets::detect(dir)?;
        if pairs.is_empty() {
            return Err(ModelError::format(
                dir,
                "no stereo pairs found (expected KITTI image_2/image_3, colored_0/colored_1, \
                 image_02/data + image_03/data, or left/ + right/)",
            ));
        }
        Ok(Self::with_source(
            format!("{} ({} pairs)", dir.display(), pairs.len()),
            Source::Files(pairs),
        ))
    }

    fn with_source(name: String, source: Source) -> Self {
        let n = match &source {
            Source::Synthetic { count, .. } => *count,
            Source::Files(p) => p.len(),
            Source::Concat { index, .. } => index.len(),
        };
        Self {
            name,
            source,
            proxy: None,
            scale: 1.0,
            cache: (0..n).map(|_| Mutex::new(None)).collect(),
            cache_enabled: true,
        }
    }

    /// Pairs on disk without ground truth get proxy labels: the disparities of the classical
    /// matcher ([`gousm_model::classical::left_right_checked`]) where its left and right views
    /// agree, 0 ("no value") elsewhere. Not ground truth, and not the paper: a departure that
    /// gives the supervised term of the combined mode something to hold on to in real images,
    /// where a classical matcher is right on most textured pixels (the proxy supervision of
    /// unsupervised adaptation, Tonioni et al. 2017). Computed once per pair when the
    /// dataset caches; synthetic scenes keep their exact ground truth.
    pub fn with_proxy_labels(mut self, proxy: ProxyLabels) -> Self {
        self.set_proxy_labels(proxy);
        self
    }

    fn set_proxy_labels(&mut self, proxy: ProxyLabels) {
        match &mut self.source {
            Source::Concat { parts, .. } => {
                parts.iter_mut().for_each(|p| p.set_proxy_labels(proxy))
            }
            Source::Files(pairs) => {
                // Only pairs without ground truth get proxy labels (`Dataset::get`).
                if pairs.iter().any(|p| p.gt.is_none()) {
                    self.name.push_str(" with proxy labels");
                }
                self.proxy = Some(proxy);
            }
            Source::Synthetic { .. } => {}
        }
    }

    /// The pairs of this folder resized by `factor` as they load: both views (bilinear), their
    /// ground truth and occlusion mask (nearest neighbour, disparities times `factor`) and
    /// focal length; proxy labels are computed on the resized pair. Not in the paper: real
    /// pairs at the disparities of larger images, so that a dozen pairs of one camera do not
    /// teach the network one range of disparities (a stereo-consistent scale augmentation,
    /// done once per pair rather than per step). Only for folders.
    pub fn scaled(mut self, factor: f32) -> Result<Self> {
        if !(factor.is_finite() && (0.25..=4.0).contains(&factor)) {
            return Err(ModelError::Invalid(format!(
                "{}: scale {factor}: must be between 0.25 and 4",
                self.name
            )));
        }
        if !matches!(self.source, Source::Files(_)) {
            return Err(ModelError::Invalid(format!(
                "{}: only folders of pairs can be scaled",
                self.name
            )));
        }
        if factor != 1.0 {
            self.scale = factor;
            self.name.push_str(&format!(" at x{factor}"));
        }
        Ok(self)
    }

    /// Keep decoded samples in memory (default on; turn off for large folders).
    pub fn set_cache(&mut self, on: bool) {
        match &mut self.source {
            // the parts cache their own samples (a repeated sample is stored once)
            Source::Concat { parts, .. } => parts.iter_mut().for_each(|p| p.set_cache(on)),
            _ => self.cache_enabled = on,
        }
    }

    pub fn len(&self) -> usize {
        self.cache.len()
    }

    pub fn is_empty(&self) -> bool {
        self.cache.is_empty()
    }

    pub fn has_gt(&self) -> bool {
        match &self.source {
            Source::Synthetic { .. } => true,
            Source::Files(p) => self.proxy.is_some() || p.iter().any(|p| p.gt.is_some()),
            Source::Concat { parts, .. } => parts.iter().any(Dataset::has_gt),
        }
    }

    /// Whether sample `i` comes with ground truth (known without loading it).
    pub fn may_have_gt(&self, i: usize) -> bool {
        match &self.source {
            Source::Synthetic { .. } => true,
            Source::Files(p) => self.proxy.is_some() || p[i].gt.is_some() || p[i].gt_noc.is_some(),
            Source::Concat { parts, index } => {
                let (k, j) = index[i];
                parts[k].may_have_gt(j)
            }
        }
    }

    /// The first index of the sample that index `i` repeats: `i` itself, except in a
    /// [`Dataset::concat`] whose parts repeat (every repetition of a pair is its own index, with
    /// its own augmentation, but the same images and so the same prediction and GOAT mask).
    pub fn first_of(&self, i: usize) -> usize {
        match &self.source {
            Source::Concat { parts, index } => {
                let (k, j) = index[i];
                let j = parts[k].first_of(j);
                // repetitions of part k follow each other in blocks of parts[k].len()
                let start = index.iter().position(|&(kk, _)| kk == k).unwrap_or(0);
                start + j
            }
            _ => i,
        }
    }

    /// Sample `i` (rendered or read; cached when enabled).
    pub fn get(&self, i: usize) -> Result<Sample> {
        if self.cache_enabled
            && let Ok(g) = self.cache[i].lock()
            && let Some(s) = g.as_ref()
        {
            return Ok(s.clone());
        }
        let s = self.load(i)?;
        if self.cache_enabled
            && let Ok(mut g) = self.cache[i].lock()
        {
            *g = Some(s.clone());
        }
        Ok(s)
    }

    fn load(&self, i: usize) -> Result<Sample> {
        match &self.source {
            Source::Synthetic {
                cfg,
                seed,
                vary_camera,
                rigs,
                ..
            } => {
                let scene_seed = seed.wrapping_add(i as u64);
                let base = if rigs.is_empty() {
                    cfg.clone()
                } else {
                    rig(cfg, rigs[i % rigs.len()])
                };
                let cfg = &base;
                let mut c = cfg.clone();
                if *vary_camera {
                    let mut r = Rng::new(scene_seed).fork(0xCA3E4A);
                    c.focal_px *= r.range(0.75, 1.3);
                    c.baseline_m *= r.range(0.6, 1.2);
                    if c.validate().is_err() {
                        c = cfg.clone();
                    }
                }
                let s = synth::render_pair(&c, scene_seed);
                Ok(Sample {
                    left: s.left,
                    right: s.right,
                    gt: Some(sky_as_far(s.disparity)),
                    gt_flipped: None,
                    occ: Some(s.occlusion),
                    calib: Some((s.focal_px, s.baseline_m)),
                })
            }
            Source::Files(pairs) => {
                let mut s = load_pair(&pairs[i])?;
                if self.scale != 1.0 {
                    s = resize_sample(&s, self.scale);
                }
                if let (None, Some(p)) = (&s.gt, &self.proxy) {
                    let label = |l: &RgbImage, r: &RgbImage| {
                        classical::left_right_checked(l, r, &p.matcher, &p.filter).map_err(|e| {
                            ModelError::Invalid(format!(
                                "{}: proxy labels: {e}",
                                pairs[i].left.display()
                            ))
                        })
                    };
                    s.gt = Some(label(&s.left, &s.right)?);
                    if p.flipped {
                        let (l, r) = flip_pair(&s.left, &s.right);
                        s.gt_flipped = Some(label(&l, &r)?);
                    }
                }
                Ok(s)
            }
            Source::Concat { parts, index } => {
                let (k, j) = index[i];
                parts[k].get(j)
            }
        }
    }
}

/// `cfg` at image size `(w, h)` with the same field of view (focal length scaled with the width).
fn rig(cfg: &SynthConfig, (w, h): (usize, usize)) -> SynthConfig {
    let mut c = cfg.clone();
    c.focal_px = cfg.focal_px * w as f32 / cfg.width as f32;
    c.width = w;
    c.height = h;
    c
}

/// `s` with both views resized by `factor` (bilinear), its ground truth and occlusion mask by
/// nearest neighbour (a disparity with no value stays without one), disparities and focal length
/// times `factor`.
fn resize_sample(s: &Sample, factor: f32) -> Sample {
    let (w, h) = (s.left.width(), s.left.height());
    let (sw, sh) = (
        ((w as f32 * factor).round() as u32).max(1),
        ((h as f32 * factor).round() as u32).max(1),
    );
    let view = |v: &RgbImage| image::imageops::resize(v, sw, sh, FilterType::Triangle);
    let (sw, sh) = (sw as usize, sh as usize);
    Sample {
        left: view(&s.left),
        right: view(&s.right),
        gt: s
            .gt
            .as_ref()
            .map(|g| nearest_resized(g, sw, sh, |d| d * factor)),
        gt_flipped: s
            .gt_flipped
            .as_ref()
            .map(|g| nearest_resized(g, sw, sh, |d| d * factor)),
        occ: s.occ.as_ref().map(|m| nearest_resized(m, sw, sh, |o| o)),
        calib: s.calib.map(|(f, b)| (f * factor, b)),
    }
}

/// `p` resampled to `w` x `h` by nearest neighbour (pixel centres), each value through `map`.
fn nearest_resized<T: Copy>(p: &Plane<T>, w: usize, h: usize, map: impl Fn(T) -> T) -> Plane<T> {
    let source = |x: usize, n: usize, of: usize| {
        (((x as f64 + 0.5) * of as f64 / n as f64) as usize).min(of - 1)
    };
    let mut data = Vec::with_capacity(w * h);
    for y in 0..h {
        let row = p.row(source(y, h, p.height));
        data.extend((0..w).map(|x| map(row[source(x, w, p.width)])));
    }
    Plane {
        width: w,
        height: h,
        data,
    }
}

fn load_pair(p: &StereoPairPaths) -> Result<Sample> {
    let left = io::read_rgb(&p.left)?;
    let right = io::read_rgb(&p.right)?;
    if left.dimensions() != right.dimensions() {
        return Err(ModelError::format(
            &p.right,
            format!(
                "right view is {}x{}, left view {} is {}x{}",
                right.width(),
                right.height(),
                p.left.display(),
                left.width(),
                left.height()
            ),
        ));
    }
    let (w, h) = (left.width() as usize, left.height() as usize);
    // A ground-truth disparity map, when the pair has one, of the images' size.
    let read_gt = |path: &Option<PathBuf>| -> Result<Option<DisparityMap>> {
        let Some(path) = path else {
            return Ok(None);
        };
        let d = io::read_disparity(path)?;
        if d.width != w || d.height != h {
            return Err(ModelError::format(
                path,
                format!("disparity is {}x{}, the images {w}x{h}", d.width, d.height),
            ));
        }
        Ok(Some(d))
    };
    let gt = read_gt(&p.gt)?;
    let noc = read_gt(&p.gt_noc)?;
    let occ = if let Some(o) = &p.occ {
        let m = io::read_mask_png(o)?;
        if m.width != w || m.height != h {
            return Err(ModelError::format(
                o,
                format!("mask is {}x{}, the images {w}x{h}", m.width, m.height),
            ));
        }
        Some(m)
    } else if let (Some(all), Some(noc)) = (&gt, &noc) {
        // KITTI: occluded = has a value in disp_occ but none in disp_noc
        let data = all
            .data
            .iter()
            .zip(&noc.data)
            .map(|(a, n)| u8::from(*a > 0.0 && (n.is_nan() || *n <= 0.0)))
            .collect();
        Plane::from_vec(w, h, data)
    } else {
        gt.as_ref().map(|g| {
            let mut m = Mask::new(w, h);
            gousm_model::occlusion::occlusion_mask(g, &Default::default(), &mut m);
            m
        })
    };
    let gt = gt.or(noc);
    Ok(Sample {
        left,
        right,
        gt,
        gt_flipped: None,
        occ,
        calib: None,
    })
}

/// Augmentation settings.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct AugmentConfig {
    /// Probability of a swap-and-mirror flip.
    pub flip: f32,
    /// Apply photometric jitter (same to both views).
    pub photometric: bool,
    /// Gamma range (multiplicative, log-uniform around 1): [1/g, g].
    pub gamma: f32,
    /// Brightness shift range [-b, b] on the 0..1 scale.
    pub brightness: f32,
    /// Contrast factor range [1-c, 1+c].
    pub contrast: f32,
    /// Per-channel gain range [1-g, 1+g].
    pub color: f32,
    /// Probability of turning both views grey (luma in all three channels): many vehicle and
    /// robot stereo cameras are monochrome.
    pub grey: f32,
}

impl Default for AugmentConfig {
    fn default() -> Self {
        Self {
            flip: 0.5,
            photometric: true,
            gamma: 1.25,
            brightness: 0.1,
            contrast: 0.2,
            color: 0.1,
            grey: 0.0,
        }
    }
}

/// A training view of one sample after augmentation: images, optional GT, crop window and flip
/// (so GOAT can cut the matching part of a stored full-size mask).
#[derive(Clone, Debug)]
pub struct Prepared {
    pub left: RgbImage,
    pub right: RgbImage,
    pub gt: Option<DisparityMap>,
    pub flipped: bool,
    /// (x0, y0, w, h) in the (possibly flipped) full image.
    pub window: (usize, usize, usize, usize),
}

pub fn mirror(img: &RgbImage) -> RgbImage {
    image::imageops::flip_horizontal(img)
}

/// Swap-and-mirror flip of a pair.
pub fn flip_pair(left: &RgbImage, right: &RgbImage) -> (RgbImage, RgbImage) {
    (mirror(right), mirror(left))
}

pub fn crop_rgb(img: &RgbImage, (x0, y0, w, h): (usize, usize, usize, usize)) -> RgbImage {
    image::imageops::crop_imm(img, x0 as u32, y0 as u32, w as u32, h as u32).to_image()
}

pub fn crop_plane<T: Copy>(p: &Plane<T>, (x0, y0, w, h): (usize, usize, usize, usize)) -> Plane<T> {
    let mut data = Vec::with_capacity(w * h);
    for y in y0..y0 + h {
        data.extend_from_slice(&p.row(y)[x0..x0 + w]);
    }
    Plane {
        width: w,
        height: h,
        data,
    }
}

/// Rec. 601 luma into all three channels.
fn to_grey(img: &mut RgbImage) {
    for p in img.pixels_mut() {
        let [r, g, b] = p.0.map(u32::from);
        let y = ((299 * r + 587 * g + 114 * b + 500) / 1000) as u8;
        p.0 = [y, y, y];
    }
}

fn jitter(img: &mut RgbImage, lut: &[[u8; 256]; 3]) {
    for p in img.pixels_mut() {
        for c in 0..3 {
            p.0[c] = lut[c][p.0[c] as usize];
        }
    }
}

/// Augments one sample: flip (maybe), one crop of `crop` (w, h) (the whole image when it is
/// smaller), photometric jitter identical on both views.
pub fn prepare(
    s: &Sample,
    crop: Option<(usize, usize)>,
    aug: &AugmentConfig,
    rng: &mut Rng,
) -> Prepared {
    let flipped = aug.flip > 0.0 && rng.bool(aug.flip);
    let (mut left, mut right) = if flipped {
        flip_pair(&s.left, &s.right)
    } else {
        (s.left.clone(), s.right.clone())
    };
    let gt = if flipped {
        s.gt_flipped.clone()
    } else {
        s.gt.clone()
    };
    let (w, h) = (left.width() as usize, left.height() as usize);
    let (cw, ch) = crop.map_or((w, h), |(cw, ch)| (cw.min(w), ch.min(h)));
    let x0 = rng.below(w - cw + 1);
    let y0 = rng.below(h - ch + 1);
    let window = (x0, y0, cw, ch);
    if (cw, ch) != (w, h) {
        left = crop_rgb(&left, window);
        right = crop_rgb(&right, window);
    }
    let gt = gt.map(|g| {
        if (cw, ch) != (w, h) {
            crop_plane(&g, window)
        } else {
            g
        }
    });
    if aug.photometric {
        let gamma = (rng.range(-1.0, 1.0) * aug.gamma.max(1.0).ln()).exp();
        let bright = rng.range(-aug.brightness, aug.brightness);
        let contrast = 1.0 + rng.range(-aug.contrast, aug.contrast);
        let mut lut = [[0u8; 256]; 3];
        for (c, l) in lut.iter_mut().enumerate() {
            let gain = 1.0 + rng.range(-aug.color, aug.color);
            let _ = c;
            for (v, o) in l.iter_mut().enumerate() {
                let x = (v as f32 / 255.0).powf(gamma);
                let x = ((x - 0.5) * contrast + 0.5 + bright) * gain;
                *o = (x.clamp(0.0, 1.0) * 255.0).round() as u8;
            }
        }
        jitter(&mut left, &lut);
        jitter(&mut right, &lut);
    }
    // drawn only when enabled, so recipes without it keep their random sequence
    if aug.grey > 0.0 && rng.bool(aug.grey) {
        to_grey(&mut left);
        to_grey(&mut right);
    }
    Prepared {
        left,
        right,
        gt,
        flipped,
        window,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn pair(w: u32, h: u32) -> Sample {
        let left = RgbImage::from_fn(w, h, |x, y| {
            image::Rgb([(x * 7 % 256) as u8, (y * 13 % 256) as u8, 9])
        });
        let right = RgbImage::from_fn(w, h, |x, y| {
            image::Rgb([(x * 3 % 256) as u8, (y * 5 % 256) as u8, 200])
        });
        let gt = Plane::from_vec(
            w as usize,
            h as usize,
            (0..w * h).map(|i| (i % 17) as f32).collect(),
        );
        Sample {
            left,
            right,
            gt,
            gt_flipped: None,
            occ: None,
            calib: None,
        }
    }

    /// Augmentation without photometric jitter, flipping with probability `flip`.
    fn no_photometric(flip: f32) -> AugmentConfig {
        AugmentConfig {
            flip,
            photometric: false,
            ..Default::default()
        }
    }

    #[test]
    fn flip_swaps_and_mirrors_and_takes_the_flipped_pairs_labels() {
        let s = pair(10, 4);
        let aug = no_photometric(1.0);
        let p = prepare(&s, None, &aug, &mut Rng::new(1));
        assert!(p.flipped && p.gt.is_none());
        for y in 0..4 {
            for x in 0..10 {
                assert_eq!(p.left.get_pixel(x, y), s.right.get_pixel(9 - x, y));
                assert_eq!(p.right.get_pixel(x, y), s.left.get_pixel(9 - x, y));
            }
        }
        // With labels of the flipped pair, the flipped sample carries them, cropped with it.
        let mut s = s;
        let flipped_gt = Plane::from_vec(10, 4, (0..40).map(|i| (i % 9) as f32).collect());
        s.gt_flipped = flipped_gt.clone();
        let p = prepare(&s, Some((6, 3)), &aug, &mut Rng::new(1));
        assert!(p.flipped);
        assert_eq!(
            p.gt.unwrap().data,
            crop_plane(&flipped_gt.unwrap(), p.window).data
        );
    }

    #[test]
    fn crop_is_the_same_window_in_both_views_and_gt() {
        let s = pair(20, 9);
        let aug = no_photometric(0.0);
        let p = prepare(&s, Some((8, 5)), &aug, &mut Rng::new(3));
        let (x0, y0, w, h) = p.window;
        assert_eq!((w, h), (8, 5));
        let g = p.gt.as_ref().unwrap();
        for y in 0..h {
            for x in 0..w {
                assert_eq!(
                    p.left.get_pixel(x as u32, y as u32),
                    s.left.get_pixel((x + x0) as u32, (y + y0) as u32)
                );
                assert_eq!(
                    p.right.get_pixel(x as u32, y as u32),
                    s.right.get_pixel((x + x0) as u32, (y + y0) as u32)
                );
                assert_eq!(g.get(x, y), s.gt.as_ref().unwrap().get(x + x0, y + y0));
            }
        }
    }

    #[test]
    fn photometric_jitter_is_identical_on_both_views() {
        let mut s = pair(16, 6);
        s.right = s.left.clone();
        let p = prepare(
            &s,
            None,
            &AugmentConfig {
                flip: 0.0,
                ..Default::default()
            },
            &mut Rng::new(5),
        );
        assert_eq!(p.left, p.right);
        assert_ne!(p.left, s.left);
    }

    #[test]
    fn grey_turns_both_views_into_the_same_luma() {
        let s = pair(12, 5);
        let aug = AugmentConfig {
            grey: 1.0,
            ..no_photometric(0.0)
        };
        let p = prepare(&s, None, &aug, &mut Rng::new(2));
        for (a, b) in [(&p.left, &s.left), (&p.right, &s.right)] {
            for (q, o) in a.pixels().zip(b.pixels()) {
                let [r, g, bl] = o.0.map(f64::from);
                let y = 0.299 * r + 0.587 * g + 0.114 * bl;
                assert!(q.0[0] == q.0[1] && q.0[1] == q.0[2]);
                assert!((q.0[0] as f64 - y).abs() <= 0.5 + 1e-9, "{q:?} vs {y}");
            }
        }
    }

    /// A temporary `left/` + `right/` folder holding one pair, `a.png`.
    /// Proxy labels of the classical matcher over `0..max_disp`, the default filter, one
    /// orientation.
    fn proxy_up_to(max_disp: usize) -> ProxyLabels {
        ProxyLabels {
            matcher: CensusSgmParams {
                max_disp,
                ..Default::default()
            },
            filter: ProxyFilter::default(),
            flipped: false,
        }
    }

    fn pair_folder(tag: &str, left: &RgbImage, right: &RgbImage) -> PathBuf {
        let d = std::env::temp_dir().join(format!("gousm-{tag}-{}", std::process::id()));
        for (side, img) in [("left", left), ("right", right)] {
            std::fs::create_dir_all(d.join(side)).unwrap();
            img.save(d.join(side).join("a.png")).unwrap();
        }
        d
    }

    #[test]
    fn concat_repeats_parts_and_reports_gt_per_sample() {
        let synth = SynthConfig {
            width: 32,
            height: 16,
            clutter: 1,
            ..Default::default()
        };
        let a = Dataset::synthetic(synth.clone(), 5, 2, false).unwrap();
        let black = RgbImage::new(32, 16);
        let d = pair_folder("concat", &black, &black);
        let b = Dataset::folder(&d).unwrap();
        let c = Dataset::concat(vec![(a, 1), (b, 3)]);
        assert_eq!(c.len(), 5);
        let gt: Vec<bool> = (0..5).map(|i| c.may_have_gt(i)).collect();
        assert_eq!(gt, [true, true, false, false, false]);
        // the repetitions of the folder's one pair all lead back to its first index
        let first: Vec<usize> = (0..5).map(|i| c.first_of(i)).collect();
        assert_eq!(first, [0, 1, 2, 2, 2]);
        let nested = Dataset::concat(vec![
            (Dataset::synthetic(synth.clone(), 5, 1, false).unwrap(), 2),
            (c, 2),
        ]);
        let first: Vec<usize> = (0..12).map(|i| nested.first_of(i)).collect();
        assert_eq!(first, [0, 0, 2, 3, 4, 4, 4, 2, 3, 4, 4, 4]);
        let c = Dataset::concat(vec![
            (Dataset::synthetic(synth.clone(), 5, 2, false).unwrap(), 1),
            (Dataset::folder(&d).unwrap(), 3),
        ]);
        let direct = synth::render_pair(&synth, 6);
        assert_eq!(c.get(1).unwrap().left, direct.left);
        assert!(c.get(4).unwrap().gt.is_none());
        std::fs::remove_dir_all(&d).ok();
    }

    #[test]
    fn proxy_labels_are_the_classical_matchers_checked_disparities() {
        // A synthetic pair written as an unlabelled folder, inside a concat: with proxy labels
        // its sample gets exactly the classical matcher's left-right-checked map, and the
        // synthetic part keeps its exact ground truth.
        let synth = SynthConfig {
            width: 96,
            height: 48,
            max_disp: 16.0,
            ..Default::default()
        };
        let scene = synth::render_pair(&synth, 21);
        let d = pair_folder("proxy", &scene.left, &scene.right);
        let proxy = proxy_up_to(24);
        let a = Dataset::synthetic(synth.clone(), 5, 1, false).unwrap();
        let c = Dataset::concat(vec![(a, 1), (Dataset::folder(&d).unwrap(), 2)])
            .with_proxy_labels(proxy);
        assert!((0..3).all(|i| c.may_have_gt(i)));
        let want =
            classical::left_right_checked(&scene.left, &scene.right, &proxy.matcher, &proxy.filter)
                .unwrap();
        let sample = c.get(2).unwrap();
        assert!(
            sample.gt_flipped.is_none(),
            "the flipped pair labelled unasked"
        );
        let got = sample.gt.expect("proxy labels");
        assert_eq!(got.data, want.data);
        assert!(got.data.iter().any(|&v| v > 0.0), "some pixels labelled");
        // Asked to, the flipped pair gets the matcher's labels of that pair.
        let both = ProxyLabels {
            flipped: true,
            ..proxy
        };
        let f = Dataset::folder(&d)
            .unwrap()
            .with_proxy_labels(both)
            .get(0)
            .unwrap();
        let (fl, fr) = flip_pair(&scene.left, &scene.right);
        let want_flipped =
            classical::left_right_checked(&fl, &fr, &proxy.matcher, &proxy.filter).unwrap();
        assert_eq!(f.gt.unwrap().data, want.data);
        assert_eq!(f.gt_flipped.unwrap().data, want_flipped.data);
        assert_ne!(want_flipped.data, want.data);
        let exact = sky_as_far(synth::render_pair(&synth, 5).disparity);
        assert_eq!(c.get(0).unwrap().gt.unwrap().data, exact.data);
        std::fs::remove_dir_all(&d).ok();
    }

    #[test]
    fn only_folders_without_ground_truth_are_named_proxy_labelled() {
        // A KITTI-style folder carries its own disparities: proxy labels leave it alone, and
        // its name says nothing of them; an unlabelled folder's name does.
        let img = RgbImage::from_pixel(8, 4, image::Rgb([90, 120, 150]));
        let unlabelled = pair_folder("proxy-name", &img, &img);
        let kitti =
            std::env::temp_dir().join(format!("gousm-labelled-kitti-{}", std::process::id()));
        for (sub, kind) in [("image_2", 0), ("image_3", 0), ("disp_occ_0", 1)] {
            std::fs::create_dir_all(kitti.join(sub)).unwrap();
            let path = kitti.join(sub).join("000000_10.png");
            if kind == 0 {
                img.save(path).unwrap();
            } else {
                image::ImageBuffer::<image::Luma<u16>, _>::from_pixel(8, 4, image::Luma([512]))
                    .save(path)
                    .unwrap();
            }
        }
        let proxy = proxy_up_to(4);
        let named = |d: &std::path::Path| Dataset::folder(d).unwrap().with_proxy_labels(proxy).name;
        assert!(named(&unlabelled).ends_with(" with proxy labels"));
        assert!(
            !named(&kitti).ends_with(" with proxy labels"),
            "{}",
            named(&kitti)
        );
        std::fs::remove_dir_all(&unlabelled).ok();
        std::fs::remove_dir_all(&kitti).ok();
    }

    #[test]
    fn a_scaled_folder_resizes_views_labels_and_disparities() {
        // A KITTI-style pair with a disparity map, loaded at x2: views of twice the size (the
        // image crate's bilinear resize), every disparity doubled and repeated over its 2x2
        // block, "no value" kept; an unlabelled pair's proxy labels are the classical matcher's
        // on the resized views.
        let (w, h) = (24u32, 12u32);
        let left = RgbImage::from_fn(w, h, |x, y| image::Rgb([(x * 10) as u8, (y * 20) as u8, 7]));
        let right = RgbImage::from_fn(w, h, |x, y| image::Rgb([(x * 9) as u8, (y * 21) as u8, 9]));
        let kitti = std::env::temp_dir().join(format!("gousm-scaled-kitti-{}", std::process::id()));
        for sub in ["image_2", "image_3", "disp_occ_0"] {
            std::fs::create_dir_all(kitti.join(sub)).unwrap();
        }
        left.save(kitti.join("image_2/000000_10.png")).unwrap();
        right.save(kitti.join("image_3/000000_10.png")).unwrap();
        let gt = Plane::from_vec(
            w as usize,
            h as usize,
            (0..w * h)
                .map(|i| {
                    if i % 5 == 0 {
                        0.0
                    } else {
                        (i % 7) as f32 + 0.5
                    }
                })
                .collect(),
        )
        .unwrap();
        io::write_disparity_png(kitti.join("disp_occ_0/000000_10.png"), &gt).unwrap();
        let s = Dataset::folder(&kitti).unwrap().scaled(2.0).unwrap();
        assert!(s.name.ends_with(" at x2"), "{}", s.name);
        let got = s.get(0).unwrap();
        assert_eq!(got.left.dimensions(), (2 * w, 2 * h));
        assert_eq!(
            got.left,
            image::imageops::resize(&left, 2 * w, 2 * h, FilterType::Triangle)
        );
        assert_eq!(
            got.right,
            image::imageops::resize(&right, 2 * w, 2 * h, FilterType::Triangle)
        );
        let g = got.gt.unwrap();
        for (y, x) in (0..2 * h as usize).flat_map(|y| (0..2 * w as usize).map(move |x| (y, x))) {
            assert_eq!(g.get(x, y), 2.0 * gt.get(x / 2, y / 2), "({x}, {y})");
        }
        assert_eq!(got.occ.unwrap().width, 2 * w as usize);

        let d = pair_folder("scaled", &left, &right);
        let proxy = proxy_up_to(16);
        let s = Dataset::folder(&d)
            .unwrap()
            .scaled(1.5)
            .unwrap()
            .with_proxy_labels(proxy);
        let got = s.get(0).unwrap();
        assert_eq!(got.left.dimensions(), (36, 18));
        let want =
            classical::left_right_checked(&got.left, &got.right, &proxy.matcher, &proxy.filter)
                .unwrap();
        assert_eq!(got.gt.unwrap().data, want.data);

        // Out of range, or not a folder: one error naming the set.
        let e = Dataset::folder(&d)
            .unwrap()
            .scaled(0.1)
            .unwrap_err()
            .to_string();
        assert!(e.contains("scale 0.1"), "{e}");
        let synth = SynthConfig::sized(32, 16);
        let e = Dataset::synthetic(synth, 1, 1, false)
            .unwrap()
            .scaled(2.0)
            .unwrap_err();
        assert!(e.to_string().contains("only folders"), "{e}");
        std::fs::remove_dir_all(&d).ok();
        std::fs::remove_dir_all(&kitti).ok();
    }

    #[test]
    fn rigs_render_each_size_with_the_same_field_of_view() {
        let cfg = SynthConfig {
            width: 64,
            height: 24,
            clutter: 2,
            ..Default::default()
        };
        let d = Dataset::synthetic_rigs(cfg.clone(), &[[64, 24], [128, 48]], 9, 4, false).unwrap();
        for i in 0..4 {
            let s = d.get(i).unwrap();
            let (w, h) = if i % 2 == 0 { (64, 24) } else { (128, 48) };
            assert_eq!(s.left.dimensions(), (w, h));
            let (f, _) = s.calib.unwrap();
            assert!((f - cfg.focal_px * w as f32 / 64.0).abs() < 1e-3, "{f}");
        }
        assert!(Dataset::synthetic_rigs(cfg, &[[0, 24]], 9, 4, false).is_err());
    }

    #[test]
    fn synthetic_sky_gets_the_far_target_and_everything_else_its_exact_disparity() {
        let cfg = SynthConfig {
            width: 64,
            height: 32,
            clutter: 2,
            ..Default::default()
        };
        let d = Dataset::synthetic_rigs(cfg.clone(), &[], 5, 8, false).unwrap();
        let mut sky = 0;
        for i in 0..8 {
            let gt = d.get(i).unwrap().gt.unwrap();
            let exact = synth::render_pair(&cfg, 5 + i as u64).disparity;
            sky += exact.data.iter().filter(|&&v| v == 0.0).count();
            for (g, e) in gt.data.iter().zip(&exact.data) {
                let want = if *e == 0.0 { SKY_DISPARITY_PX } else { *e };
                assert_eq!(*g, want);
            }
        }
        assert!(sky > 0, "some of the scenes should show sky");
    }

    #[test]
    fn empty_folder_is_a_clear_error() {
        let d = std::env::temp_dir().join(format!("gousm-train-empty-{}", std::process::id()));
        std::fs::create_dir_all(d.join("left")).unwrap();
        std::fs::create_dir_all(d.join("right")).unwrap();
        let e = Dataset::folder(&d).err().unwrap().to_string();
        assert!(e.contains(&d.display().to_string()), "{e}");
        std::fs::remove_dir_all(&d).ok();
    }
}
