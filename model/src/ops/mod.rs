//! Operations the network (paper Sec 4.2, Tables 4-5) needs that candle 0.11 lacks or runs slowly
//! on a CPU (its convolutions are im2col + gemm, its element-wise ops single-threaded; the
//! benches measure both), all differentiable but [`batch_norm_act`]:
//! - [`conv2d`] / [`conv3d`] (+ fused bias and activation, [`conv2d_act`] / [`conv3d_act`]):
//!   stride, padding and dilation per axis; one custom op with a backward pass; an f32
//!   micro-kernel with implicit im2col (no buffer the size of the im2col matrix), one source
//!   instantiated for AVX-512F and AVX2 + FMA ([`F32Path`]), and the `gemm` crate everywhere
//!   else (f64, other CPUs).
//! - [`resize_bilinear`]: bilinear resize with a backward (candle's `upsample_bilinear2d` has none).
//! - [`convex_refine`]: a refinement stage's convex upsampling (RAFT's, gated; not in the paper).
//! - [`pad_replicate`] / [`pad_to_multiple`]: replicate padding to the strides' multiple in one
//!   pass (candle's `pad_with_same` copies the tensor once per padded line).
//! - [`gwc_volume`]: the group-wise correlation cost volume of GwcNet.
//! - [`warp_correlation`]: left features against the right ones warped by a disparity, for a
//!   few offsets (a refinement stage's matching evidence).
//! - [`semi_global`]: semi-global matching's path recursion over the score volume, with a
//!   backward for the scores and the penalties ([`semi_global_raw`]: the int8 network's twin).
//! - [`batch_norm_act`]: batch norm by the batch's own statistics, then the activation, for
//!   inference (not differentiable: training runs candle's batch norm).
//! - [`add`] / [`add_relu`]: residual sums on rayon's pool (see [`add`] for why).
//! - [`soft_argmin`] / [`soft_argmax`]: expected disparity under a softmax over the disparity axis
//!   (through `candle_nn::ops::softmax`, which keeps gradients); [`soft_argmax_confidence`], its
//!   fused inference twin, also gives a per-pixel confidence from the same distribution.

mod conv;
mod conv_shape;
mod convex;
mod disp;
mod elementwise;
mod float;
mod gemm;
mod gwc;
pub(crate) mod norm;
mod norm_train;
mod pad;
mod resize;
mod semi_global;
#[cfg(test)]
pub(crate) mod testutil;
mod warp;

pub use conv::{Act, Conv2dCfg, Conv3dCfg, conv2d, conv2d_act, conv3d, conv3d_act};
pub use conv_shape::ConvShape;
pub use convex::{
    CONVEX_CHANNELS, CONVEX_SCALE, coarse_neighbours, convex_refine, convex_refine_infer,
    convex_refine_infer_channels_last, neighbour_index,
};
pub use disp::{
    ConfidenceKind, soft_argmax, soft_argmax_confidence, soft_argmax_raw, soft_argmax_window,
    soft_argmin, window_expectation_raw,
};
pub use elementwise::{add, add_relu};
pub(crate) use float::contiguous_range;
pub use float::{exp_neg, op_input};
pub use gemm::F32Path;
pub use gwc::gwc_volume;
pub use norm::batch_norm_act;
pub use norm_train::batch_norm_act_train;
pub use pad::{pad_replicate, pad_to_multiple};
pub use resize::{
    PlaneResize, resize_bilinear, resize_bilinear_into, resize_plane, resize_to, stage_to_full,
};
pub use semi_global::{SemiGlobalScratch, semi_global, semi_global_raw, semi_global_raw_with};
pub use warp::warp_correlation;
