//! The stage after the forward pass: occlusion mask (paper Sec 3.1, Eq 7-8) and GOAPP (Alg 2) on
//! the full-resolution disparity, behind a small trait so the pipeline does not depend on how
//! they are computed. Both run on preallocated buffers owned by the stage.

use gousm_model::{DisparityMap, Mask};

/// Occlusion mask + GOAPP refill, in place, no allocation per call.
pub trait Refine: Send {
    /// Writes the occlusion mask of `disparity` into `mask` (1 = occluded / left-exclusive).
    fn mask(&mut self, disparity: &DisparityMap, mask: &mut Mask);
    /// Refills the masked pixels of `disparity` (GOAPP).
    fn fill(&mut self, disparity: &mut DisparityMap, mask: &Mask);
    /// [`Self::mask`] then [`Self::fill`], in one call (an implementation may interleave them);
    /// returns the nanoseconds spent in the mask, as measured on the thread that made the
    /// image's first rows.
    fn refine(&mut self, disparity: &mut DisparityMap, mask: &mut Mask) -> u64 {
        let t = std::time::Instant::now();
        self.mask(disparity, mask);
        let ns = t.elapsed().as_nanos() as u64;
        self.fill(disparity, mask);
        ns
    }
    fn describe(&self) -> String;
}

/// No post-processing: an all-visible mask, the disparity untouched (for measuring the rest).
#[derive(Clone, Copy, Debug, Default)]
pub struct NoRefine;

impl Refine for NoRefine {
    fn mask(&mut self, _disparity: &DisparityMap, mask: &mut Mask) {
        mask.data.fill(0);
    }
    fn fill(&mut self, _disparity: &mut DisparityMap, _mask: &Mask) {}
    fn describe(&self) -> String {
        "none".into()
    }
}

/// The paper's post-processing: occlusion mask (Eq 7-8, `gousm_model::occlusion`) and GOAPP
/// (Alg 2, `gousm_model::goapp`, `N` neighbours, default 10 as in the paper), both with their
/// row buffers allocated here once for the stream's width.
///
/// Both work row by row, so with [`GousmRefine::banded`] (`gousm run --post-threads 2`) an
/// image is cut into two bands of rows that run at once (`rayon::join` on the forward pass's
/// pool, idle between passes), each band's mask and GOAPP on one thread ([`Refine::refine`]);
/// the cut is at a multiple of GOAPP's block of rows, so the result is bit for bit the
/// one-band result (tested). Off by default, measured on the 2-core AMD EPYC (Zen 4),
/// 2026-12-21, nothing else running:
/// - `cargo bench -p gousm-benches --bench geometry -- zzz_none`, 1242x375, wall time (copy
///   subtracted), four runs: one band 1.24 / 2.16 / 1.97 / 2.17 ms, two bands 1.29 / 0.97 /
///   1.03 / 1.05 ms (the one-band figure shares its core with the pool's workers still
///   spinning after the two-band calls; its own thread CPU time was 1.13-1.29 ms);
/// - `gousm demo --seconds 12 --post-threads N`, 1248x384 int8, three alternated runs each:
///   mask + GOAPP p50 2.27-2.32 ms with one band, 1.71-1.72 ms with two, but forward p50
///   50.2 / 57.2 / 59.7 against 57.4 / 61.8 / 61.4 ms and capture-to-publish p99 90.5 / 98.6 /
///   102.0 against 106.4 / 118.8 / 105.3 ms: the pool's workers, woken for the second band,
///   cost the next forward pass more than the band saves.
pub struct GousmRefine {
    bands: [Band; 2],
    banded: bool,
}

/// The buffers of one band of rows.
#[derive(Clone)]
struct Band {
    detector: gousm_model::occlusion::OcclusionDetector,
    goapp: gousm_model::goapp::Goapp,
}

impl Band {
    /// Mask and GOAPP of the band's rows; the nanoseconds of the mask.
    fn refine_band(&mut self, disp: &mut [f32], mask: &mut [u8], w: usize) -> u64 {
        let t = std::time::Instant::now();
        self.detector.detect_rows(disp, mask, w);
        let ns = t.elapsed().as_nanos() as u64;
        self.goapp.apply_band(disp, mask, w);
        ns
    }
}

impl GousmRefine {
    /// One band: the whole image on the calling thread.
    pub fn new(
        width: usize,
        params: gousm_model::occlusion::OcclusionParams,
        neighbours: usize,
    ) -> Self {
        let band = Band {
            detector: gousm_model::occlusion::OcclusionDetector::new(width, params),
            goapp: gousm_model::goapp::Goapp::new(width, neighbours),
        };
        Self {
            bands: [band.clone(), band],
            banded: false,
        }
    }

    /// Two bands on two threads where the image has rows enough (at least two of GOAPP's
    /// blocks).
    pub fn banded(mut self, on: bool) -> Self {
        self.banded = on;
        self
    }

    /// The first row of the second band, or `None` for one band.
    fn cut(&self, height: usize) -> Option<usize> {
        let block = gousm_model::goapp::BAND_ROWS;
        let cut = (height / 2).div_ceil(block) * block;
        (self.banded && cut > 0 && cut < height).then_some(cut)
    }
}

impl Refine for GousmRefine {
    /// The whole image on the calling thread (the pipeline calls [`Refine::refine`], which
    /// runs the bands).
    fn mask(&mut self, disparity: &DisparityMap, mask: &mut Mask) {
        self.bands[0].detector.detect(disparity, mask);
    }
    fn fill(&mut self, disparity: &mut DisparityMap, mask: &Mask) {
        self.bands[0].goapp.apply(disparity, mask);
    }
    /// Each band makes its mask and fills it on its own thread: one join instead of two, and
    /// a band's rows are still in that core's cache when GOAPP reads them.
    fn refine(&mut self, disparity: &mut DisparityMap, mask: &mut Mask) -> u64 {
        let cut = self.cut(disparity.height);
        let [a, b] = &mut self.bands;
        match cut {
            Some(cut) if mask.same_size(disparity) => {
                let w = disparity.width;
                let (d0, d1) = disparity.data.split_at_mut(cut * w);
                let (m0, m1) = mask.data.split_at_mut(cut * w);
                rayon::join(|| a.refine_band(d0, m0, w), || b.refine_band(d1, m1, w)).0
            }
            _ => {
                let t = std::time::Instant::now();
                a.detector.detect(disparity, mask);
                let ns = t.elapsed().as_nanos() as u64;
                a.goapp.apply(disparity, mask);
                ns
            }
        }
    }
    fn describe(&self) -> String {
        let b = &self.bands[0];
        format!(
            "occlusion mask {:?} + GOAPP (N = {}){}",
            b.detector.params(),
            b.goapp.neighbours(),
            if self.banded { ", two bands" } else { "" }
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use gousm_model::occlusion::OcclusionParams;

    #[test]
    fn two_bands_give_the_one_band_result_bit_for_bit() {
        // A disparity with depth edges everywhere (occlusions in every row), heights that cut
        // inside and outside a block and one too short to cut.
        for (w, h) in [(97, 130), (64, 64), (50, 33), (40, 20)] {
            let mut d = DisparityMap::new(w, h);
            for y in 0..h {
                for x in 0..w {
                    let step = ((x * 7 + y * 3) / 11) % 5;
                    d.data[y * w + x] = 2.0 + 6.0 * step as f32 + 0.1 * (x % 3) as f32;
                }
            }
            let run = |banded: bool, fused: bool| {
                let mut r = GousmRefine::new(w, OcclusionParams::default(), 10).banded(banded);
                let (mut disp, mut mask) = (d.clone(), Mask::new(w, h));
                if fused {
                    r.refine(&mut disp, &mut mask);
                } else {
                    r.mask(&disp, &mut mask);
                    r.fill(&mut disp, &mask);
                }
                (disp, mask)
            };
            let one = run(false, false);
            assert!(
                one.1.data.iter().any(|&m| m != 0),
                "{w}x{h}: something occluded"
            );
            let bits = |m: &DisparityMap| m.data.iter().map(|v| v.to_bits()).collect::<Vec<_>>();
            for (banded, fused) in [(true, false), (true, true), (false, true)] {
                let two = run(banded, fused);
                assert_eq!(one.1.data, two.1.data, "{w}x{h} mask {banded} {fused}");
                assert_eq!(
                    bits(&one.0),
                    bits(&two.0),
                    "{w}x{h} disparity {banded} {fused}"
                );
            }
        }
    }
}
