//! The stereo network as the runtime, the trainer's evaluation and the tools see it (paper
//! Sec 4.2): [`StereoNet`], implemented by the f32 [`Gousm`] and the int8
//! [`crate::quant::QuantGousm`], and the [`Precision`] that picks one.

use super::model::Gousm;
use crate::ops::ConfidenceKind;
use candle_core::Tensor;

/// Precision of a forward pass.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum Precision {
    #[default]
    F32,
    Int8,
}

gousm_geom::from_str_by_name!(Precision, |s| format!("precision '{s}': expected f32 or int8"), {
    "f32" => Precision::F32,
    "int8" => Precision::Int8,
});

/// A stereo network the runtime can run: `Gousm` (f32) or `QuantGousm` (int8).
pub trait StereoNet: Send + Sync {
    /// Disparities of stages `0..=last_stage` (see [`Gousm::forward`]), inference only.
    fn infer(
        &self,
        left: &Tensor,
        right: &Tensor,
        last_stage: usize,
    ) -> candle_core::Result<Vec<Tensor>>;

    /// [`Self::infer`] and a per-pixel confidence in [0, 1] of the first stage: the sharpness
    /// (`kind`) of the soft-argmax distribution over the disparity levels of the 1/8 cost
    /// volume, `(B, 1, ceil(H/8), ceil(W/8))` (the first stage's size; bring it to full
    /// resolution with [`crate::confidence::confidence_map`]). The disparities equal
    /// [`Self::infer`]'s. Extra cost: one pass over the 1/8 score volume that the forward has
    /// already made (f32: the fused soft-argmax of the int8 pass, about 0.3 ms at 1248x384; int8:
    /// a few operations per pixel inside its fused soft-argmax) and one 1/8-sized output.
    fn infer_with_confidence(
        &self,
        left: &Tensor,
        right: &Tensor,
        last_stage: usize,
        kind: ConfidenceKind,
    ) -> candle_core::Result<(Vec<Tensor>, Tensor)>;

    /// The worker threads a pass uses, where the network can change them between passes
    /// (the int8 network's convolutions); `None` where the count is fixed for the process
    /// (the f32 network: candle's pool).
    fn threads(&self) -> Option<usize> {
        None
    }

    /// Sets the worker threads of the next passes; false (nothing changed) where the count is
    /// fixed.
    fn set_threads(&mut self, _threads: usize) -> bool {
        false
    }
}

/// [`StereoNet`] by the inherent `forward` (in inference mode: the f32 network's takes
/// `train = false` after the stage) and `forward_with_confidence`, which the f32 and the int8
/// network both have, with the same contract.
macro_rules! stereo_net_by_forward {
    ($net:ty $(, train: $train:expr)? $(, threads: $get:ident, $set:ident)?) => {
        impl StereoNet for $net {
            fn infer(
                &self,
                l: &Tensor,
                r: &Tensor,
                last: usize,
            ) -> candle_core::Result<Vec<Tensor>> {
                self.forward(l, r, last $(, $train)?)
            }
            fn infer_with_confidence(
                &self,
                l: &Tensor,
                r: &Tensor,
                last: usize,
                kind: ConfidenceKind,
            ) -> candle_core::Result<(Vec<Tensor>, Tensor)> {
                self.forward_with_confidence(l, r, last, kind)
            }
            $(
                fn threads(&self) -> Option<usize> {
                    Some(self.$get())
                }
                fn set_threads(&mut self, threads: usize) -> bool {
                    self.$set(threads);
                    true
                }
            )?
        }
    };
}
stereo_net_by_forward!(Gousm, train: false);
stereo_net_by_forward!(crate::quant::QuantGousm, threads: threads, set_threads);
