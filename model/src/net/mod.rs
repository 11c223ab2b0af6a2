//! The GOUSM stereo network (paper Sec 4.2, Tables 4 and 5), in candle, with anytime outputs.
//!
//! ```text
//! left, right (B,3,H,W) in [0,1] -> (x-0.5)/0.25, border-replicate pad to a multiple of 8
//!   Siamese features (both views in one batch):
//!     conv1 5x5/2 -> conv2 5x5/2 -> conv3 5x5/2   (conv-BN-leaky ReLU), 1/2, 1/4, 1/8
//!     res1..resN  (x + cbr(cbr(x)), 3x3)             1/8
//!     conv4 3x3, no BN, no activation                1/8, feat_out channels
//!   group-wise correlation (GwcNet) over max_disp/8 levels: (B, groups, levels, H/8, W/8)
//!   3D conv-BN-leaky ReLU x len(agg_channels), 3D conv -> 1 channel: the score volume
//!   [optional: s + gain * semi-global aggregation of s]
//!   soft-argmax over the levels [optional: those near the best], x8  -> stage 0 (1/8)
//!   3 x refinement (1/4, 1/2, full):
//!     up = bilinear(disp); x = concat(up / max_disp, left features of that scale, left image resized)
//!     conv_in 3x3 (cbr) -> atrous blocks (x + cbr_dilated(x)) -> conv_out 3x3 -> 1 channel
//!     disp = relu(up + residual)                                   -> stages 1, 2, 3
//!     [optional, convex: conv_out -> 11 channels, disp = relu(up + residual
//!      + gate * (softmax-weighted 3x3 coarse neighbours - up))]
//! ```
//! Every stage's disparity is in full-resolution pixels at its own resolution, cropped to
//! `ceil(H/f) x ceil(W/f)` (f = 8, 4, 2, 1). [`Gousm::forward`] stops after `last_stage`.
//!
//! # Departures from Tables 4-5 (and why)
//! - **Concat channels.** Table 4 gives 65 inputs to each atrous block, 35 for `concat3`, and a 32-channel
//!   "billnear" output, which do not add up with any reading of the text (the text says the
//!   *disparity* is upsampled and a 1-channel residual is added to it). We concatenate the
//!   upsampled disparity (1, divided by `max_disp`), the left features of that scale
//!   (conv2's at 1/4, conv1's at 1/2, none at full resolution) and the resized left image (3):
//!   36 / 36 / 4 channels in the `paper` preset.
//! - **Atrous block output.** Table 4 says `atrous1` outputs 1 channel, `atrous2/3` 32 plus a final
//!   `conv5` 32->1; Table 5 ends in conv2 32->32 + ReLU. We end every stage the same way: a 3x3
//!   convolution to one channel (the residual), added to the upsampled disparity, then ReLU (the
//!   paper's `relu1`) at every stage so every anytime output is a valid, non-negative disparity.
//!   Table 5's trailing 32->32 conv2 is dropped (it sits between the last block and the 1-channel
//!   output with no stated purpose).
//! - **Residual blocks.** Table 4 lists res1..res6 as single 3x3 rows; we use two 3x3 conv-BN-leaky
//!   ReLU per block (a ResNet basic block, as StereoNet), added to the identity without a
//!   post-activation. Table 5's atrous blocks have one dilated conv-BN-leaky ReLU each (one row per
//!   block), also added to the identity.
//! - **Batch norm / activations in the feature extractor** are not stated; conv1..3 and the residual
//!   blocks use BN + leaky ReLU (slope 0.2, StereoNet's), conv4 has neither (as the text says).
//! - **Cost volume groups.** Not stated; `paper` uses 32 groups so that the volume has the 32 channels
//!   Table 4's 3dconv1 expects (one feature channel per group).
//! - **Soft-argmax** (softmax over the aggregated score, GwcNet's disparity regression) rather than a
//!   soft-argmin over a cost; the two differ only by the sign the last 3D convolution learns.
//! - **Input normalisation** `(x - 0.5) / 0.25` inside the network; inputs stay RGB in [0, 1].
//! - **Padding**: inputs are border-replicated to a multiple of 8 and every output cropped back.
//! - **Local correlation in the refinement** (optional, `RefineCfg::corr_radius`; the
//!   `wide-corr` preset): the paper's refinement sees the left image, the left features and the
//!   upsampled disparity only, so it can sharpen edges but cannot tell a wrong match from a right
//!   one. With `corr_radius = r` a stage also reads `2r + 1` channels: the correlation of the
//!   left and right features of its scale (the same taps; the images at full resolution) with
//!   the right view sampled at the upsampled disparity plus offsets `-r..=r` pixels of that
//!   scale ([`crate::ops::warp_correlation`]), appended last to its concatenation.
//!   [`load_weights_grown`] starts such a network from one without it (the new input channels
//!   at zero weight: the same outputs until training gives them a use).
//!
//! - **Semi-global aggregation of the score volume** (optional, `GousmConfig::semi_global`;
//!   the `wide-sgm` preset): Table 4's five 32-channel 3-D layers see a few levels and pixels
//!   around each cell, the presets' one or two layers fewer still, so on a textureless wall or
//!   road, and in occlusions, the scores carry no evidence. SGM's path recursion
//!   (Hirschmüller 2008, [`crate::ops::semi_global`], four paths) brings the evidence of the
//!   whole row and column: the scores become `s + gain * A(s; P1, P2)` before the soft-argmax,
//!   the three scalars learned ([`spec::SemiGlobalParams`]). At gain 0 the network is the one
//!   without it; [`load_weights_grown`] starts it from such weights at the initial gain 1,
//!   which untrained already lowered D1 on the selection scenes.
//! - **Batch norm statistics at inference** (`GousmConfig::norm_stats`, every preset): each batch
//!   norm normalises by the statistics of the batch being run, as in training, instead of the
//!   running ones ([`NormStats`] says why: training runs one pair per step, and the running
//!   average over synthetic and real pairs fits neither). Inference at batch 1 then normalises
//!   each frame by its own statistics (the feature extractor over both views, as in training).
//!   Weights files written before the field existed keep the running statistics.
//! - **Refinement without batch norm** (optional, `RefineCfg::no_batch_norm`): a stage's
//!   `conv_in` and atrous convolutions carry a bias in place of the batch norm. Normalised by
//!   the frame's own statistics, the refinement reads its disparity input relative to the
//!   frame's spread and, on real frames unlike the synthetic ones, draws biased residuals (on
//!   held-out real pairs the first refinement stage cost 5.4 points of D1 against stage 0; the
//!   same weights with the refinement's batch norms frozen at their running statistics, 2.7).
//!   Without batch norm the stage computes the same function in training and at inference.
//!   [`load_weights_grown`] starts it from weights with the batch norms, folded by their
//!   running statistics.
//! - **A window for the soft-argmax** (optional, `GousmConfig::soft_argmax_radius`): the
//!   expectation over the levels within `r` of each pixel's best level only
//!   ([`crate::ops::soft_argmax_window`]). A 1/8 cell across a depth edge scores both
//!   surfaces; the full expectation lands between them, on neither. An inference rule with no
//!   weights of its own, so any weights can take it (with radius 1 `wide-flip3`'s held-out
//!   synthetic D1-all fell by 0.9 points untrained); training with it keeps the gradient
//!   within the window, and the default weights since `wide-win7` were trained so.
//! - **Convex upsampling in a refinement stage** (optional, `RefineCfg::convex_upsample`):
//!   bilinear upsampling blends the two sides of a depth edge over a coarse cell, and a
//!   residual of a few pixels cannot undo a blend of tens. The stage's `conv_out` also gives a
//!   gate and 9 logits over the coarse neighbours, so a pixel can take the value of its own
//!   side ([`crate::ops::convex_refine`], RAFT's upsampling, gated). [`load_weights_grown`]
//!   starts it from a bilinear stage (the new outputs zero: the same function until trained).
//!   The default weights `wide-convex6` carry it in their first two stages: trained in all
//!   three, the full-resolution stage's pass was cut afterwards
//!   (`model/weights/tools/drop_convex.py`), as it cost 5.5 ms of int8 forward at 1248x384 for
//!   no measurable gain.
//!
//! # The `edge` preset (runtime default)
//! Same architecture, lighter, chosen for the latency budget (<= 100 ms at 1248x384 and <= 30 ms
//! at 640x192, f32, 2 cores):
//! - cost volume at 1/8 with `max_disp / 8 = 24` levels (as `paper`): the 3D part is what scales
//!   with levels x pixels, so it stays at 1/8 with few channels;
//! - features 8 / 16 / 16 channels (5x5 stride-2 convs), 2 residual blocks (paper 6), conv4 16;
//! - 4 correlation groups (4 channels each), one 3D layer of 8 channels before the 1-channel one
//!   (paper: four of 32);
//! - refinement widths 8 / 8 / 4 with 4 / 2 / 1 atrous blocks (dilations 1,2,4,1 / 1,2 / 1;
//!   paper 32 wide with 1,2,4,8,1,1 at every scale): the full-resolution stage is most of the
//!   paper's cost (27 of 61 GMAC), so it is the thinnest.
//!
//! Cost from [`macs`] at 1248x384 (batch 1): `edge` 1.32 GMAC (features, both views, 0.60;
//! 3D aggregation 0.19; refinement 0.11 / 0.25 / 0.16), `paper` 61.4 GMAC (4.29; 20.0;
//! 1.98 / 7.90 / 27.2). At 640x192: `edge` 0.34 GMAC.
//!
//! Measured (`cargo bench -p gousm-benches --bench forward`, 2-core AVX-512 machine shared with
//! other builds, load average 8-10, 2026-12-13 23:58 UTC; p50/p99 of the full forward, random
//! weights, eval): `edge` 1248x384 125/226 ms (2 threads), 108/209 ms (1 thread), 73-88 ms of CPU
//! per forward; 640x192 26/40 ms (2 threads), 18 ms CPU. `paper` 1248x384 3.7 s, 640x192 0.7 s.
//! On a loaded machine the wall times include waiting for a core; the CPU time is the better
//! estimate of an idle machine's latency: 640x192 meets 30 ms; 1248x384 is at about 100 ms, and
//! needs either the int8 path (model::quant) or one refinement stage less (stop after stage 2,
//! [`Gousm::forward`]'s `last_stage`) for margin.
//!
//! # Weights
//! [`build`] (deterministic init), [`save`] (safetensors + `W.json` config beside it),
//! [`load_weights`] (exact name/shape check against the configuration), [`load_weights_grown`]
//! (a configuration with a local correlation, the semi-global aggregation, a refinement without
//! batch norm or convex upsampling added, see above), [`trainable_vars`]
//! (everything but BN running statistics). Tensor names are stable: `feature.conv1.weight`,
//! `feature.conv1.bn.{weight,bias,running_mean,running_var}`, `feature.res1.conv1.*`,
//! `feature.conv4.{weight,bias}`, `aggregation.conv1.*`, `aggregation.out.*`,
//! `refine{1,2,3}.{conv_in,atrous1..,conv_out}.*`, `aggregation.semi_global.{gain,penalties}`.

mod config;
mod convert;
mod layers;
mod model;
mod source;
pub mod spec;
mod stereo;
mod weights;

pub use config::{GousmConfig, NormStats, RefineCfg};
pub use convert::{rgb_to_tensor, tensor_to_disparity};
pub(crate) use layers::BN_EPS;
pub use model::{Gousm, STAGES, stage_factor};
pub(crate) use model::{check_inputs, crop_to_stage, stage_correlation};
pub use source::{WeightsSource, embedded};
pub use spec::NetSpec;
pub use stereo::{Precision, StereoNet};
pub(crate) use weights::folded_batch_norm;
pub use weights::{
    MacCount, build, config_path, load_config, load_weights, load_weights_bytes,
    load_weights_grown, macs, parse_config, save, tensor_names, trainable_vars,
};

#[cfg(test)]
pub(crate) mod tests;
