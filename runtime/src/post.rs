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
pub struct GousmRefine {
    detector: gousm_model::occlusion::OcclusionDetector,
    goapp: gousm_model::goapp::Goapp,
}

impl GousmRefine {
    pub fn new(
        width: usize,
        params: gousm_model::occlusion::OcclusionParams,
        neighbours: usize,
    ) -> Self {
        Self {
            detector: gousm_model::occlusion::OcclusionDetector::new(width, params),
            goapp: gousm_model::goapp::Goapp::new(width, neighbours),
        }
    }
}

impl Refine for GousmRefine {
    fn mask(&mut self, disparity: &DisparityMap, mask: &mut Mask) {
        self.detector.detect(disparity, mask);
    }
    fn fill(&mut self, disparity: &mut DisparityMap, mask: &Mask) {
        self.goapp.apply(disparity, mask);
    }
    fn describe(&self) -> String {
        format!(
            "occlusion mask {:?} + GOAPP (N = {})",
            self.detector.params(),
            self.goapp.neighbours()
        )
    }
}
