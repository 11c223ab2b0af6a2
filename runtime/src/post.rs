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
