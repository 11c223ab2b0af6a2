//! The quantised GOUSM forward pass (post-training quantisation of [`crate::net::Gousm`]).
//!
//! Same graph as [`crate::net`] (its module doc lists the architecture), rebuilt from the f32
//! tensors by their stable names so that every convolution can run through [`QConv`]:
//!
//! * batch norm folded into each convolution (running statistics, eps 1e-5, as `Gousm` in eval),
//!   or, with [`NormStats::Batch`], applied after it by the batch's own statistics (as `Gousm`
//!   in eval): inside the int8 convolution ([`BatchStatsNorm`], `super::norm`), which writes
//!   its f32 values channels-last to a scratch, takes their statistics, then normalises, adds
//!   the residual and requantises to u8 in one pass, so that the consumers still read u8. Cost,
//!   `wide-real` at 1248x384 on 2 cores, whole int8 forward (`forward wide-sgm quick profile`,
//!   "mixed"), the same weights with running statistics beside it in the same run:
//!   - 2026-12-24, AMD EPYC Zen 5 (AVX-512 VNNI), `avx512-rows`: running 15.4 ms; batch
//!     statistics 23.2 ms with a channels-first scratch (a scatter per stored vector, the sums
//!     and a transposition to u8), 16.4-17.0 ms with the channels-last one;
//!   - 2026-12-23, AMD EPYC Zen 3 (AVX2 only), `avx2-rows`, channels-first scratch: 59-63 ->
//!     77-88 ms in alternated runs on a noisy machine (the channels-last scratch not measured
//!     there yet). The first version, normalising in f32 and leaving the consumers f32 inputs,
//!     made the whole forward 1.65-1.8x slower;
//! * weights symmetric int8 per output channel; activations u8 with one scale / zero point per
//!   tensor, from the range of a calibration run ([`QuantGousm::calibrate`]) of the f32 mirror of
//!   the graph ([`QuantGousm::forward_f32`], which equals `Gousm::forward` in eval up to float
//!   rounding), leaving out the extreme [`CALIB_CLIP`] = 3e-3 of each tensor's values on either
//!   side (clipped at run time). With the `wide` preset (16 calibration pairs at 1248x384, the
//!   40 synthetic scenes of the selection set of `model/weights/README.md`, int8 - f32 D1-all,
//!   2026-12-20): GOAT epoch 18 +0.45 / +0.21 / +0.11 points for a clip of 1e-4 / 1e-3 / 3e-3;
//!   the rooms run's epoch 2 (selection set with rooms) +0.51 / +0.04 / -0.37 points, and -0.68
//!   at 1e-2. Before, with the `edge` preset (checkpoint of the
//!   running training, 01:40 UTC), 4 calibration / 16 held-out synthetic pairs at 1248x384:
//!   int8 - f32 EPE all / noc / occ +0.090 / +0.092 / +0.067 px, D1-all +0.28 pt with plain
//!   min/max; +0.037 / +0.042 / -0.031 px, +0.14 pt with 1e-4 (3e-5 and 3e-4 were worse on 4
//!   pairs: +0.26 and +0.18 px, so the optimum is narrow and the figures noisy). With the final
//!   default weights (02:24 UTC), 16 pairs: min/max +0.43 pt, +0.044 / +0.046 / +0.010 px;
//!   1e-4 +0.25 pt, +0.012 / +0.017 / -0.053 px.
//! * **what stays f32**: the input normalisation is folded into the first conv's quantisation
//!   (the raw images are quantised straight into its padded input, no normalised copy, no cat);
//!   the group-wise correlation cost volume (its input, conv4, outputs f32); the soft-argmax
//!   (one fused pass, `soft_argmax_fused`: candle's softmax over a non-last dim cost 8 ms);
//!   the bilinear resizes; every residual addition (`x + block(x)` in f32 inside the conv
//!   epilogue, then requantised once) and the disparity update `relu(up + residual)`, fused
//!   into conv_out with an f32 output, so the disparity is never quantised. Each refinement
//!   stage's conv_in reads its parts (disparity / max_disp, the u8 features, the resized raw
//!   left image) and quantises them into its padded input ([`QConv::forward_parts`]): no
//!   dequantised copy of the features and no concatenation. Layers whose consumers all run f32
//!   write f32 directly (no u8 round trip).
//! * **buffers kept between frames**: an inference keeps each layer's u8 output, the f32
//!   outputs that stay inside the pass (the features the cost volume reads, the score volume),
//!   the resized refinement inputs and the semi-global aggregation's buffers, and the next
//!   inference of the same size writes them in place (candle's in-place custom op; `OutSlot`,
//!   `Kept`); only what the pass returns is allocated anew. Runtime bench, default weights,
//!   1248x384, 2-core AMD EPYC Zen 5, 2026-12-24: 48.7 -> 7.1 MB allocated per frame, for about
//!   12 MB of resident memory (the chains of equal-sized blocks share slots, `shared_slots`).
//!   A second thread's inference on the same model while one is
//!   running allocates instead of waiting. Tested: repeated inferences (other content, another
//!   size, the same frame twice) give the bits of a fresh model on every int8 path.
//! * **per-layer precision**: every 2-D and 3-D convolution runs int8 by default (a measured
//!   choice: with the row kernels of [`super::kernel`] each layer is faster in int8 than the
//!   project's f32 conv, table below, and keeping any single layer in f32 did not bring int8
//!   closer to f32 beyond the noise (`forward edge sensitivity`, older edge weights, min/max
//!   calibration, 4 pairs: all-int8 EPE +0.079 px; 26 of the 30 layers kept f32 one at a time
//!   within +-0.03 px of that, the front feature convs conv1, conv2, conv3, res1.conv2 moving it
//!   by -0.037, -0.031, +0.057, +0.031 px, in both directions).
//!   [`QuantGousm::set_f32_layers`] keeps named layers in f32 (saved with the model as
//!   `NAME.weight_f32`).
//!
//! # Measured
//! 2-core machine (Xeon, AVX-512 VNNI), 2026-12-14, 1248x384, all 4 stages, p50 of 9 passes
//! (paper: 3), both precisions in one run: `GOUSM_WEIGHTS=W cargo bench -p gousm-benches --bench
//! quant -- forward edge` (W absolute; `paper quick` for paper, random weights: no trained paper
//! weights exist); "tuned malloc" adds `tuned-malloc` ([`super::tune_allocator`], for the
//! runtime to call at start-up). Rows of 02:30 UTC: the training had ended, each run started on
//! an idle machine (`vmstat` idle >= 95 %; other sessions run jobs now and then), medians of 3
//! runs (range); rows of 01:58 UTC: the training paused, one run:
//!
//! | weights | f32 | int8 | speed-up | f32, tuned malloc | int8, tuned malloc |
//! |---|---|---|---|---|---|
//! | edge, default `model/weights/edge.safetensors` of 02:24 UTC (current preset), 02:30 | 69.8 ms (66.0-72.4) | 14.7 ms (14.2-15.9) | 4.7x | 56.9 ms (52.1-62.5) | 14.2 ms (13.7-15.0) |
//! | edge, training checkpoint of 01:40 (same preset), 01:58 | 66.1 ms | 19.6 ms | 3.4x | 51.2 ms | 17.2 ms |
//! | edge, the older default weights (heavier config, its `edge.json`), 02:32 | 94.7 ms | 19.6 ms | 4.8x | | |
//! | paper, random weights, 02:31 | 964 ms | 181 ms | 5.3x | | |
//!
//! Stage 0 only (1/8 resolution, the anytime early exit), final edge weights: f32 21-35 ms,
//! int8 6.4-8.2 ms. When another job shares the machine the same runs give edge int8 22-25 ms
//! and f32 79-117 ms. Accuracy on held-out synthetic pairs (4 unless marked; seeds disjoint from
//! calibration; 16 with `GOUSM_EVAL_PAIRS=16`), int8 - f32 (the forward bench's last rows):
//!
//! | weights | D1 all | D1 noc | D1 occ | EPE all | EPE noc | EPE occ |
//! |---|---|---|---|---|---|---|
//! | default edge weights of 02:24 UTC, 16 pairs (f32 vs GT: D1-all 40.6 %, EPE 7.08 px) | +0.25 pt | +0.27 pt | +0.02 pt | +0.012 | +0.017 | -0.053 |
//! | same, 4 pairs (f32 vs GT: 42.9 %, 7.53 px) | +0.15 pt | +0.16 pt | -0.04 pt | +0.001 | +0.018 | -0.236 |
//! | edge checkpoint (f32 vs GT: D1-all 56.8 %, EPE 11.08 px) | +0.04 pt | +0.05 pt | -0.02 pt | +0.022 | +0.021 | +0.038 |
//! | edge checkpoint, 16 pairs | +0.14 pt | +0.14 pt | +0.02 pt | +0.037 | +0.042 | -0.031 |
//! | older edge weights (f32 vs GT: 62.4 %, 13.31 px) | +0.11 pt | +0.13 pt | -0.15 pt | +0.097 | +0.103 | +0.005 |
//! | older edge weights, 16 pairs (f32 vs GT: 59.2 %, 11.59 px) | +0.07 pt | +0.08 pt | -0.05 pt | +0.020 | +0.026 | -0.062 |
//! | paper, random weights, 2 pairs | -0.00 pt | +0.02 pt | -0.32 pt | -0.278 | -0.238 | -0.822 |
//!
//! Per layer (`-- forward edge profile`, 01:58 UTC, training paused, checkpoint weights, before
//! the last three kernel commits (no full memset of the padded input and the outputs, the
//! correlation volume computed inside aggregation.conv1); ms per forward, each layer's median;
//! "int8" includes quantising an f32 input and the fused epilogue):
//!
//! | layer | cin->cout | f32 | int8 | | layer | cin->cout | f32 | int8 |
//! |---|---|---|---|---|---|---|---|---|
//! | feature.conv1 5x5/2 | 3->8 | 9.62 | 3.33 | | refine1.conv_in | 20->8 | 0.61 | 0.50 |
//! | feature.conv2 5x5/2 | 8->16 | 3.61 | 1.15 | | refine1.atrous1-4 | 8->8 | 0.46-0.54 | 0.19-0.23 |
//! | feature.conv3 5x5/2 | 16->16 | 1.90 | 0.45 | | refine1.conv_out | 8->1 | 0.20 | 0.09 |
//! | feature.res1-2 (4 convs) | 16->16 | 0.52-0.65 | 0.23-0.30 | | refine2.conv_in | 12->8 | 1.70 | 1.24 |
//! | feature.conv4 | 16->16 | 0.54 | 0.36 | | refine2.atrous1-2 | 8->8 | 1.63-1.70 | 0.70-0.76 |
//! | aggregation.conv1 3-D | 4->8 | 2.14 | 1.57 | | refine2.conv_out | 8->1 | 0.62 | 0.28 |
//! | aggregation.out 3-D | 8->1 | 1.71 | 0.74 | | refine3.conv_in | 4->4 | 3.52 | 2.30 |
//! | all convs | | 39.8 | 18.0 | | refine3.atrous1 | 4->4 | 4.47 | 1.99 |
//! | input normalisation + cat | | 12.0 | 0 (folded) | | refine3.conv_out | 4->1 | 1.52 | 0.68 |
//! | soft-argmax | | 1.84 | 0.45 | | refine inputs (resize, cat) | | 4.08 | 2.64 |
//!
//! (In that profile the cost volume line reads 0.5 ms f32 and 11 ms int8: an allocator effect of
//! running the f32 pass just before in the same loop, fresh pages for its 2.9 MB output; 0.7-1.2
//! ms with `tuned-malloc` or in the plain forward above.)
//!
//! Quantised weights are saved in one safetensors file ([`QuantGousm::save`]): per layer
//! `NAME.weight_q` (I8, the conv's shape), `NAME.weight_scale` (F32 per output channel),
//! `NAME.bias` (F32, BN folded), and the metadata key `gousm_quant` holding JSON with the network
//! configuration and every activation's scale / zero point. [`QuantGousm::load`] needs nothing
//! else.

use std::collections::HashMap;
use std::path::Path;

use candle_core::{DType, Device, Tensor};
use serde::{Deserialize, Serialize};

use super::ops::{
    BatchStatsNorm, ChannelsLast, OutKind, OutSlot, Part, QAct, QConv, QParams, QuantizedWeights,
    Residual as QResidual, dequantize_cl_to_cf_into, kept_tensor, with_values,
};
use crate::error::{ModelError, Result};
use crate::net::spec::{ConvSpec, Dims, Layout, NetSpec, Norm, Residual, SemiGlobalParams};
use crate::net::{BN_EPS, GousmConfig, NormStats, STAGES, stage_factor};
pub use crate::net::{Precision, StereoNet};
use crate::ops::{self as fops, Act, Conv2dCfg, Conv3dCfg};

const INPUT_MEAN: f64 = 0.5;
const INPUT_STD: f64 = 0.25;

/// Metadata of one layer as saved.
#[derive(Clone, Debug, Serialize, Deserialize)]
struct LayerMeta {
    name: String,
    /// Activation range of an f32 input (quantised inside the op), as (scale, zp).
    input: Option<(f32, u8)>,
    /// Range of a u8 output, as (scale, zp); None when the layer outputs f32.
    output: Option<(f32, u8)>,
    /// Kept in f32 in the int8 forward (its folded f32 weights are saved as `NAME.weight_f32`).
    #[serde(default)]
    f32: bool,
}

#[derive(Clone, Debug, Serialize, Deserialize)]
struct FileMeta {
    config: GousmConfig,
    layers: Vec<LayerMeta>,
    /// The semi-global aggregation's values (used, not stored), when the config has it.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    semi_global: Option<SemiGlobalParams>,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Input {
    /// f32 channels-first (quantised in the op with calibrated parameters).
    F32,
    /// u8 from the previous layer.
    U8,
}

#[derive(Clone, Debug)]
struct Layer {
    /// The convolution, as the network's description has it.
    spec: ConvSpec,
    input: Input,
    /// Whether the int8 version outputs u8 (else f32).
    out_u8: bool,
    /// Folded f32 weight and bias (absent when loaded from a quantised file); with
    /// `batch_norm`, the convolution's own weight and a zero bias.
    wf: Option<(Tensor, Tensor)>,
    /// The batch norm's (gamma, beta) when it normalises by the batch's statistics
    /// ([`NormStats::Batch`]): in f32 after the convolution ([`Graph::conv_f32`]), inside the
    /// int8 convolution ([`Layer::int8_norm`]).
    batch_norm: Option<(Tensor, Tensor)>,
    /// Observed ranges (min, max) of the input and of the output.
    range_in: (f32, f32),
    range_out: (f32, f32),
    q: Option<QConv>,
    /// Runs in f32 inside the int8 forward (all int8 unless [`QuantGousm::set_f32_layers`]
    /// named it; see the module doc for the measured choice).
    keep_f32: bool,
    /// Layers that read this layer's output (as input or residual).
    consumers: Vec<usize>,
}

impl Layer {
    /// Conv `spec` with its folded f32 weights from `tensors` (None: loaded from an int8 file).
    /// Its input and output precisions and consumers are set by [`build_layers`].
    fn new(spec: &ConvSpec, tensors: Option<&HashMap<String, Tensor>>) -> Result<Self> {
        let batch_stats = spec.norm == Norm::BatchNorm(NormStats::Batch);
        let mut batch_norm = None;
        let wf = match tensors {
            Some(t) => {
                let (w, b) = if batch_stats {
                    batch_norm = Some(affine(t, &spec.name)?);
                    unnormalised(t, &spec.name)?
                } else {
                    folded(t, &spec.name, matches!(spec.norm, Norm::BatchNorm(_)))?
                };
                let want = spec.weight_shape();
                if w.dims() != want.as_slice() {
                    return Err(ModelError::Shape(format!(
                        "{}.weight is {:?}, the config needs {want:?}",
                        spec.name,
                        w.dims()
                    )));
                }
                Some((w, b))
            }
            None => None,
        };
        Ok(Self {
            spec: spec.clone(),
            input: Input::U8,
            out_u8: true,
            wf,
            batch_norm,
            range_in: (0.0, 0.0),
            range_out: (0.0, 0.0),
            q: None,
            keep_f32: false,
            consumers: Vec::new(),
        })
    }
    fn is3d(&self) -> bool {
        self.spec.dims == Dims::D3
    }
    fn kernel(&self) -> Vec<usize> {
        self.spec.kernel_dims()
    }
    /// Int8 weights `wq` (symmetric per output channel, scales `scales`) and `bias` as loaded
    /// from an int8 file, for the spec's sizes.
    fn loaded_weights(&self, wq: Vec<i8>, scales: Vec<f32>, bias: Vec<f32>) -> QuantizedWeights {
        let k = self.spec.kernel;
        QuantizedWeights {
            wq,
            scales,
            bias,
            cin: self.spec.cin,
            cout: self.spec.cout,
            kernel: if self.is3d() { [k; 3] } else { [1, k, k] },
            is3d: self.is3d(),
        }
    }

    /// The layer's int8 convolution of `weights`: the spec's geometry and activations, its
    /// batch-statistics norm.
    fn int8_conv(
        &self,
        weights: QuantizedWeights,
        input_q: QParams,
        out: OutKind,
    ) -> candle_core::Result<QConv> {
        let mut q = QConv::new(
            weights,
            self.spec.stride,
            self.spec.padding(),
            self.spec.dilation,
            input_q,
            self.conv_act(),
            out,
        )?;
        q.post_act = self.conv_post();
        q.norm = self.int8_norm()?;
        Ok(q)
    }

    /// The activation fused into the convolution: none when a batch norm by the batch's
    /// statistics follows it (the activation comes after the normalisation).
    fn conv_act(&self) -> Act {
        if self.uses_batch_stats() {
            Act::None
        } else {
            self.spec.act
        }
    }
    fn uses_batch_stats(&self) -> bool {
        self.spec.norm == Norm::BatchNorm(NormStats::Batch)
    }
    /// The normalisation by the batch's statistics that follows the int8 convolution
    /// ([`NormStats::Batch`]), with the layer's activation and post activation.
    fn int8_norm(&self) -> candle_core::Result<Option<std::sync::Arc<BatchStatsNorm>>> {
        let Some((g, b)) = &self.batch_norm else {
            return Ok(None);
        };
        let vec = |t: &Tensor| -> candle_core::Result<Vec<f64>> {
            t.to_dtype(DType::F64)?.flatten_all()?.to_vec1()
        };
        Ok(Some(std::sync::Arc::new(BatchStatsNorm {
            gamma: vec(g)?,
            beta: vec(b)?,
            eps: BN_EPS,
            act: self.spec.act,
            post: self.post(),
        })))
    }
    /// The post activation fused into the int8 convolution: none when a normalisation follows
    /// it (the norm applies it).
    fn conv_post(&self) -> Act {
        if self.uses_batch_stats() {
            Act::None
        } else {
            self.post()
        }
    }
    /// Applied after the residual addition: the ReLU of `relu(up + residual)`.
    fn post(&self) -> Act {
        match self.spec.residual {
            Residual::DisparityRelu => Act::Relu,
            Residual::None | Residual::BlockInput => Act::None,
        }
    }
    /// Widens `r` to the range of `t`, its extreme `calib_clip()` fractions on either side left
    /// out (clipped at run time): a few outliers would otherwise coarsen the step of all values.
    fn observe(r: &mut (f32, f32), t: &Tensor) -> candle_core::Result<()> {
        let mut v: Vec<f32> = t.flatten_all()?.to_dtype(DType::F32)?.to_vec1()?;
        if v.is_empty() {
            return Ok(());
        }
        let n = v.len();
        let k = ((n as f64 * calib_clip()) as usize).min(n / 2);
        let (lo, hi) = if k == 0 {
            v.iter()
                .fold((f32::INFINITY, f32::NEG_INFINITY), |(a, b), &x| {
                    (a.min(x), b.max(x))
                })
        } else {
            let lo = *v.select_nth_unstable_by(k, f32::total_cmp).1;
            let hi = *v.select_nth_unstable_by(n - 1 - k, f32::total_cmp).1;
            (lo, hi)
        };
        r.0 = r.0.min(lo);
        r.1 = r.1.max(hi);
        Ok(())
    }
}

/// A value flowing through the graph: f32 channels-first or quantised.
#[derive(Clone, Debug)]
enum V {
    F(Tensor),
    Q(QAct),
}

impl V {
    fn f32(&self) -> candle_core::Result<Tensor> {
        match self {
            V::F(t) => Ok(t.clone()),
            V::Q(q) => q.dequantize(),
        }
    }
    /// The first `b` items of the batch.
    fn narrow_batch(&self, start: usize, b: usize) -> candle_core::Result<V> {
        Ok(match self {
            V::F(t) => V::F(t.narrow(0, start, b)?),
            V::Q(q) => V::Q(QAct {
                t: q.t.narrow(0, start, b)?,
                q: q.q,
                c: q.c,
            }),
        })
    }
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Mode {
    F32,
    Calibrate,
    Int8,
}

/// Layer indices of the graph (into `QuantGousm::layers`), laid out as the network's
/// description ([`NetSpec`]).
type Plan = Layout<usize>;

/// The quantised GOUSM network (same inputs and outputs as [`crate::net::Gousm::forward`]).
#[derive(Clone, Debug)]
pub struct QuantGousm {
    pub(crate) net: Net,
    layers: Vec<Layer>,
    /// Each layer's u8 output, kept from one int8 inference to the next and written in place
    /// (no allocation per frame for the activations).
    slots: ActSlots,
}

/// Layer -> the slot its kept output lives in: its own, except in the chains of equal-sized
/// blocks, where layers whose outputs are never alive at once share one (what
/// [`graph_forward`] reads when): the residual blocks at 1/8 (every first conv's output is read
/// by its block's second conv only: one slot; every second conv's output by the next block,
/// input and residual: two slots, alternating) and each refinement stage (conv_in and its
/// blocks, each output read by the next block alone: two slots, alternating).
fn shared_slots(plan: &Plan, layers: usize) -> Vec<usize> {
    let mut slot: Vec<usize> = (0..layers).collect();
    let res = &plan.features.res;
    for (k, &[c1, c2]) in res.iter().enumerate() {
        slot[c1] = res[0][0];
        slot[c2] = res[k % 2][1];
    }
    for r in &plan.refine {
        let chain: Vec<usize> = std::iter::once(r.conv_in)
            .chain(r.blocks.iter().copied())
            .collect();
        for (k, &l) in chain.iter().enumerate() {
            slot[l] = chain[k % 2];
        }
    }
    slot
}

/// The values an int8 inference keeps for the next one ([`Kept`]), held by one inference at a
/// time: a call that finds them taken (another thread's inference in progress) allocates its
/// values instead of waiting. A clone starts with none.
#[derive(Default)]
struct ActSlots(std::sync::Mutex<KeptValues>);

#[derive(Default)]
struct KeptValues {
    /// The layers' outputs, by [`shared_slots`]'s index.
    layers: Vec<OutSlot>,
    /// Layer -> its index in `layers`.
    slot_of: Vec<usize>,
    /// The f32 values of [`Kept`].
    values: [OutSlot; Kept::COUNT],
    /// The semi-global aggregation's buffers.
    semi_global: fops::SemiGlobalScratch,
}

/// The f32 values of an int8 pass kept for the next pass and written in place: none of them
/// leaves the pass (the outputs it returns are new tensors).
#[derive(Clone, Copy)]
enum Kept {
    /// Refinement stage `s`'s upsampled disparity (1..=3).
    Up(usize),
    /// Refinement stage `s`'s resized left image (1..=3).
    Image(usize),
    /// The score volume after the semi-global aggregation.
    SemiGlobal,
    /// The 1/8 features of both views, dequantised for the cost volume.
    Features,
}

impl Kept {
    const COUNT: usize = 8;

    fn index(self) -> usize {
        match self {
            Kept::Up(s) => s - 1,
            Kept::Image(s) => 2 + s,
            Kept::SemiGlobal => 6,
            Kept::Features => 7,
        }
    }
}

impl Clone for ActSlots {
    fn clone(&self) -> Self {
        Self::default()
    }
}

impl std::fmt::Debug for ActSlots {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("ActSlots")
    }
}

/// What the graph is, apart from its layers' weights: the configuration, the layer indices and
/// the semi-global aggregation's values, which [`graph_forward`] reads beside the layers.
#[derive(Clone, Debug)]
pub(crate) struct Net {
    cfg: GousmConfig,
    plan: Plan,
    /// The semi-global aggregation's values, when the config has it (run in f32).
    pub(crate) semi_global: Option<SemiGlobalParams>,
}

/// A layer's calibrated activation ranges: (name, input (min, max), output (min, max)).
pub type LayerRange = (String, (f32, f32), (f32, f32));

fn get<'a>(t: &'a HashMap<String, Tensor>, name: &str) -> Result<&'a Tensor> {
    t.get(name)
        .ok_or_else(|| ModelError::Invalid(format!("weights: missing tensor {name}")))
}

/// Folded (weight, bias) of conv `name` (with `name.bn.*` when `bn`).
fn folded(t: &HashMap<String, Tensor>, name: &str, bn: bool) -> Result<(Tensor, Tensor)> {
    if bn {
        return crate::net::folded_batch_norm(t, name);
    }
    let w = get(t, &format!("{name}.weight"))?.to_dtype(DType::F32)?;
    let b = get(t, &format!("{name}.bias"))?.to_dtype(DType::F32)?;
    Ok((w, b))
}

/// The conv weight of `name` as trained and a zero bias (the batch norm applied after it).
fn unnormalised(t: &HashMap<String, Tensor>, name: &str) -> Result<(Tensor, Tensor)> {
    let w = get(t, &format!("{name}.weight"))?.to_dtype(DType::F32)?;
    let b = Tensor::zeros(w.dim(0)?, DType::F32, w.device())?;
    Ok((w, b))
}

/// The batch norm's (gamma, beta) of conv `name`.
fn affine(t: &HashMap<String, Tensor>, name: &str) -> Result<(Tensor, Tensor)> {
    let g = get(t, &format!("{name}.bn.weight"))?.to_dtype(DType::F32)?;
    let b = get(t, &format!("{name}.bn.bias"))?.to_dtype(DType::F32)?;
    Ok((g, b))
}

/// Builds the layer list of `cfg` in forward order, from its description ([`NetSpec`]).
fn build_layers(
    cfg: &GousmConfig,
    tensors: Option<&HashMap<String, Tensor>>,
) -> Result<(Vec<Layer>, Plan)> {
    cfg.validate().map_err(ModelError::Invalid)?;
    let mut layers = Vec::new();
    let plan = NetSpec::new(cfg).try_map(|spec| -> Result<usize> {
        layers.push(Layer::new(spec, tensors)?);
        Ok(layers.len() - 1)
    })?;
    // Each chain's first layer reads f32 (the images, the cost volume, the refinement's parts),
    // its last one writes f32 (to the correlation, the soft-argmax, the disparity); inside a
    // chain each layer reads its predecessor.
    for chain in plan.chains() {
        if let (Some(&&first), Some(&&last)) = (chain.first(), chain.last()) {
            layers[first].input = Input::F32;
            layers[last].out_u8 = false;
        }
        for w in chain.windows(2) {
            layers[*w[0]].consumers.push(*w[1]);
        }
    }
    // A feature residual block's input is also its second conv's residual operand.
    let mut block_in = plan.features.down[2];
    for &[_, second] in &plan.features.res {
        layers[block_in].consumers.push(second);
        block_in = second;
    }
    Ok((layers, plan))
}

impl QuantGousm {
    /// From the f32 tensors of a [`crate::net::Gousm`] (names as `crate::net::tensor_names`).
    /// Not usable in int8 until [`Self::calibrate`] has run.
    pub fn from_f32(cfg: &GousmConfig, tensors: &HashMap<String, Tensor>) -> Result<Self> {
        let (layers, plan) = build_layers(cfg, Some(tensors))?;
        let semi_global = if cfg.semi_global {
            let scalars = |name: &str| -> Result<Vec<f32>> {
                Ok(get(tensors, name)?.to_dtype(DType::F32)?.to_vec1::<f32>()?)
            };
            let (g, p) = (
                scalars(SemiGlobalParams::GAIN)?,
                scalars(SemiGlobalParams::PENALTIES)?,
            );
            match (g.as_slice(), p.as_slice()) {
                (&[g], &[p1, p2]) => Some(SemiGlobalParams::from_stored(g, [p1, p2])),
                _ => {
                    return Err(ModelError::Invalid(
                        "semi-global aggregation: gain [1] and penalties [2] expected".into(),
                    ));
                }
            }
        } else {
            None
        };
        Ok(Self {
            net: Net {
                cfg: cfg.clone(),
                plan,
                semi_global,
            },
            layers,
            slots: ActSlots::default(),
        })
    }

    /// From the variables of a `VarMap` (as built by `crate::net::build` / `load_weights`).
    pub fn from_varmap(cfg: &GousmConfig, vm: &candle_nn::VarMap) -> Result<Self> {
        let data = vm.data().lock().unwrap_or_else(|e| e.into_inner());
        let tensors: HashMap<String, Tensor> = data
            .iter()
            .map(|(k, v)| (k.clone(), v.as_tensor().detach()))
            .collect();
        drop(data);
        Self::from_f32(cfg, &tensors)
    }

    pub fn config(&self) -> &GousmConfig {
        &self.net.cfg
    }

    /// Whether the int8 layers exist (calibrated or loaded).
    pub fn is_quantized(&self) -> bool {
        self.layers.iter().all(|l| l.q.is_some())
    }

    /// Observes activation ranges over `pairs` ((1 or B, 3, H, W) left/right in [0, 1]) with the
    /// f32 graph (all stages), then quantises every layer.
    pub fn calibrate(&mut self, pairs: &[(Tensor, Tensor)]) -> Result<()> {
        if pairs.is_empty() {
            return Err(ModelError::Invalid(
                "calibration needs at least one pair".into(),
            ));
        }
        if self.layers.iter().any(|l| l.wf.is_none()) {
            return Err(ModelError::Invalid(
                "calibration needs the f32 weights (model loaded from a quantised file)".into(),
            ));
        }
        for l in &mut self.layers {
            l.range_in = (0.0, 0.0);
            l.range_out = (0.0, 0.0);
        }
        // Observation needs &mut layers; run on a clone of the plan.
        for (left, right) in pairs {
            self.run(left, right, STAGES - 1, Mode::Calibrate)?;
        }
        self.quantize_layers()
    }

    fn quantize_layers(&mut self) -> Result<()> {
        for l in &mut self.layers {
            let (w, b) = l
                .wf
                .as_ref()
                .ok_or_else(|| ModelError::Invalid(format!("{}: no f32 weights", l.spec.name)))?;
            // Quantises an f32 input (the first layers, or a producer kept in f32); a u8 input
            // brings its producer's parameters.
            let input_q = QParams::from_range(l.range_in.0, l.range_in.1);
            let out = if l.out_u8 {
                OutKind::U8(QParams::from_range(l.range_out.0, l.range_out.1))
            } else {
                OutKind::F32
            };
            l.q = Some(l.int8_conv(QuantizedWeights::from_f32(w, Some(b))?, input_q, out)?);
        }
        // Every layer int8 by default (the measured choice, see the module doc);
        // `set_f32_layers` overrides.
        for l in &mut self.layers {
            l.keep_f32 = false;
        }
        Ok(())
    }

    /// The int8 forward pass; the contract of [`crate::net::Gousm::forward`] in inference (there
    /// is no training through quantised ops).
    pub fn forward(
        &self,
        left: &Tensor,
        right: &Tensor,
        last_stage: usize,
    ) -> candle_core::Result<Vec<Tensor>> {
        if !self.is_quantized() {
            candle_core::bail!("QuantGousm: not calibrated");
        }
        Ok(self.run_ref(left, right, last_stage, Mode::Int8, None)?.0)
    }

    /// [`Self::forward`] (inference) and the confidence of the 1/8 soft-argmax distribution
    /// (see [`crate::net::StereoNet::infer_with_confidence`]).
    pub fn forward_with_confidence(
        &self,
        left: &Tensor,
        right: &Tensor,
        last_stage: usize,
        kind: fops::ConfidenceKind,
    ) -> candle_core::Result<(Vec<Tensor>, Tensor)> {
        if !self.is_quantized() {
            candle_core::bail!("QuantGousm: not calibrated");
        }
        let (out, conf) = self.run_ref(left, right, last_stage, Mode::Int8, Some(kind))?;
        let conf = conf.ok_or_else(|| candle_core::Error::Msg("no confidence".into()))?;
        Ok((out, conf))
    }

    /// The same graph in f32 (folded BN): equals `Gousm::forward(.., train = false)`.
    pub fn forward_f32(
        &self,
        left: &Tensor,
        right: &Tensor,
        last_stage: usize,
    ) -> candle_core::Result<Vec<Tensor>> {
        if self.layers.iter().any(|l| l.wf.is_none()) {
            candle_core::bail!(
                "QuantGousm: f32 weights not present (loaded from a quantised file)"
            );
        }
        Ok(self.run_ref(left, right, last_stage, Mode::F32, None)?.0)
    }

    fn run_ref(
        &self,
        left: &Tensor,
        right: &Tensor,
        last_stage: usize,
        mode: Mode,
        conf: Option<fops::ConfidenceKind>,
    ) -> candle_core::Result<(Vec<Tensor>, Option<Tensor>)> {
        // Calibrate is the only mode that writes; the graph code is shared through `Graph`.
        let mut g = Graph::new(LayersRef::Shared(&self.layers), mode);
        let mut slots = self.slots.0.try_lock().ok();
        if let Some(s) = slots.as_deref_mut() {
            if s.slot_of.len() != self.layers.len() {
                s.slot_of = shared_slots(&self.net.plan, self.layers.len());
                s.layers = vec![None; self.layers.len()];
            }
            g.slots = Some(s);
        }
        graph_forward(&self.net, &mut g, left, right, last_stage, conf)
    }

    fn run(&mut self, left: &Tensor, right: &Tensor, last_stage: usize, mode: Mode) -> Result<()> {
        let mut g = Graph::new(LayersRef::Mut(&mut self.layers), mode);
        graph_forward(&self.net, &mut g, left, right, last_stage, None)?;
        Ok(())
    }

    /// Writes the quantised model (see the module doc): loadable by [`Self::load`] alone.
    pub fn save(&self, path: &Path) -> Result<()> {
        use safetensors::tensor::{Dtype, TensorView};
        let mut bufs: Vec<(String, Dtype, Vec<usize>, Vec<u8>)> = Vec::new();
        let mut metas = Vec::new();
        for l in &self.layers {
            let q =
                l.q.as_ref()
                    .ok_or_else(|| ModelError::Invalid("save: model not calibrated".into()))?;
            let mut shape = vec![l.spec.cout, l.spec.cin];
            shape.extend_from_slice(&l.kernel());
            let wq = unpack_i8(q);
            bufs.push((
                format!("{}.weight_q", l.spec.name),
                Dtype::I8,
                shape,
                wq.iter().map(|&v| v as u8).collect(),
            ));
            bufs.push((
                format!("{}.weight_scale", l.spec.name),
                Dtype::F32,
                vec![l.spec.cout],
                f32_bytes(&q.w_scale),
            ));
            bufs.push((
                format!("{}.bias", l.spec.name),
                Dtype::F32,
                vec![l.spec.cout],
                f32_bytes(&q.bias),
            ));
            if let Some((g, b)) = &l.batch_norm {
                for (suffix, t) in [("bn.weight", g), ("bn.bias", b)] {
                    bufs.push((
                        format!("{}.{suffix}", l.spec.name),
                        Dtype::F32,
                        vec![l.spec.cout],
                        f32_bytes(&t.to_vec1::<f32>()?),
                    ));
                }
            }
            metas.push(LayerMeta {
                name: l.spec.name.clone(),
                input: Some((q.input_q.scale, q.input_q.zp)),
                output: match q.out {
                    OutKind::U8(p) => Some((p.scale, p.zp)),
                    OutKind::F32 | OutKind::F32Cl => None,
                },
                f32: l.keep_f32,
            });
            if l.keep_f32 {
                let (w, _) = l.wf.as_ref().ok_or_else(|| {
                    ModelError::Invalid(format!("save: {} has no f32 weights", l.spec.name))
                })?;
                let wv: Vec<f32> = w.flatten_all()?.to_vec1()?;
                bufs.push((
                    format!("{}.weight_f32", l.spec.name),
                    Dtype::F32,
                    w.dims().to_vec(),
                    f32_bytes(&wv),
                ));
            }
        }
        let meta = FileMeta {
            config: self.net.cfg.clone(),
            layers: metas,
            semi_global: self.net.semi_global,
        };
        let meta_json = serde_json::to_string(&meta)
            .map_err(|e| ModelError::Invalid(format!("quant metadata: {e}")))?;
        let views: Vec<(String, TensorView)> = bufs
            .iter()
            .map(|(n, d, s, b)| {
                TensorView::new(*d, s.clone(), b)
                    .map(|v| (n.clone(), v))
                    .map_err(|e| ModelError::Invalid(format!("{n}: {e}")))
            })
            .collect::<Result<_>>()?;
        let mut md = HashMap::new();
        md.insert("gousm_quant".to_string(), meta_json);
        if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
            std::fs::create_dir_all(dir).map_err(|e| ModelError::io(dir, e))?;
        }
        safetensors::serialize_to_file(views, Some(md), path)
            .map_err(|e| ModelError::format(path, format!("writing safetensors: {e}")))?;
        Ok(())
    }

    /// Reads a file written by [`Self::save`] (no f32 weights needed).
    pub fn load(path: &Path) -> Result<Self> {
        let bytes = std::fs::read(path).map_err(|e| ModelError::io(path, e))?;
        Self::load_bytes(&bytes, path)
    }

    /// [`Self::load`] from the bytes of such a file; `path` names them in errors.
    pub fn load_bytes(bytes: &[u8], path: &Path) -> Result<Self> {
        use safetensors::SafeTensors;
        use safetensors::tensor::Dtype;
        let (_, header) = SafeTensors::read_metadata(bytes)
            .map_err(|e| ModelError::format(path, format!("not a safetensors file: {e}")))?;
        let meta_json = header
            .metadata()
            .as_ref()
            .and_then(|m| m.get("gousm_quant"))
            .ok_or_else(|| {
                ModelError::format(path, "no gousm_quant metadata: not a quantised GOUSM model")
            })?;
        let meta: FileMeta = serde_json::from_str(meta_json)
            .map_err(|e| ModelError::format(path, format!("gousm_quant metadata: {e}")))?;
        let st = SafeTensors::deserialize(bytes)
            .map_err(|e| ModelError::format(path, format!("not a safetensors file: {e}")))?;
        let (mut layers, plan) = build_layers(&meta.config, None)?;
        if layers.len() != meta.layers.len() {
            return Err(ModelError::format(
                path,
                format!(
                    "{} layers, the config has {}",
                    meta.layers.len(),
                    layers.len()
                ),
            ));
        }
        let mut prev_out: Option<QParams> = None;
        for (l, m) in layers.iter_mut().zip(&meta.layers) {
            if l.spec.name != m.name {
                return Err(ModelError::format(
                    path,
                    format!("layer {} where {} was expected", m.name, l.spec.name),
                ));
            }
            let tensor = |suffix: &str, dt: Dtype, len: usize| -> Result<Vec<u8>> {
                let n = format!("{}.{suffix}", l.spec.name);
                let t = st
                    .tensor(&n)
                    .map_err(|e| ModelError::format(path, format!("{n}: {e}")))?;
                if t.dtype() != dt || t.data().len() != len * dt.bitsize() / 8 {
                    return Err(ModelError::format(
                        path,
                        format!("{n}: wrong dtype or size"),
                    ));
                }
                Ok(t.data().to_vec())
            };
            let taps: usize = l.kernel().iter().product();
            let wq: Vec<i8> = tensor("weight_q", Dtype::I8, l.spec.cout * l.spec.cin * taps)?
                .into_iter()
                .map(|v| v as i8)
                .collect();
            let ws = bytes_f32(&tensor("weight_scale", Dtype::F32, l.spec.cout)?);
            let bias = bytes_f32(&tensor("bias", Dtype::F32, l.spec.cout)?);
            if l.uses_batch_stats() {
                let affine = |suffix: &str| -> Result<Tensor> {
                    let v = bytes_f32(&tensor(suffix, Dtype::F32, l.spec.cout)?);
                    Ok(Tensor::from_vec(v, l.spec.cout, &Device::Cpu)?)
                };
                l.batch_norm = Some((affine("bn.weight")?, affine("bn.bias")?));
            }
            let input_q = match (l.input, m.input) {
                (_, Some((scale, zp))) => QParams { scale, zp },
                (Input::U8, None) => prev_out.unwrap_or(QParams { scale: 1.0, zp: 0 }),
                (Input::F32, None) => {
                    return Err(ModelError::format(
                        path,
                        format!("{}: no input range", l.spec.name),
                    ));
                }
            };
            let out = match (l.out_u8, m.output) {
                (true, Some((scale, zp))) => OutKind::U8(QParams { scale, zp }),
                (false, _) => OutKind::F32,
                (true, None) => {
                    return Err(ModelError::format(
                        path,
                        format!("{}: no output range", l.spec.name),
                    ));
                }
            };
            let q = l.int8_conv(l.loaded_weights(wq, ws, bias), input_q, out)?;
            if m.f32 {
                let mut shape = vec![l.spec.cout, l.spec.cin];
                shape.extend_from_slice(&l.kernel());
                let wv = bytes_f32(&tensor(
                    "weight_f32",
                    Dtype::F32,
                    l.spec.cout * l.spec.cin * taps,
                )?);
                let w = Tensor::from_vec(wv, shape, &Device::Cpu)?;
                let b = Tensor::from_vec(q.bias.clone(), l.spec.cout, &Device::Cpu)?;
                l.wf = Some((w, b));
                l.keep_f32 = true;
            }
            prev_out = match out {
                OutKind::U8(p) => Some(p),
                OutKind::F32 | OutKind::F32Cl => None,
            };
            l.q = Some(q);
        }
        if meta.config.semi_global != meta.semi_global.is_some() {
            return Err(ModelError::format(
                path,
                "the config and the semi-global aggregation's values disagree",
            ));
        }
        Ok(Self {
            net: Net {
                cfg: meta.config,
                plan,
                semi_global: meta.semi_global,
            },
            layers,
            slots: ActSlots::default(),
        })
    }

    /// Names of the layers that run in f32 inside the int8 forward.
    pub fn f32_layers(&self) -> Vec<String> {
        self.layers
            .iter()
            .filter(|l| l.keep_f32)
            .map(|l| l.spec.name.clone())
            .collect()
    }

    /// Chooses which layers run in f32 in the int8 forward: exactly those named (all other
    /// layers int8). Fails on an unknown name, or when a named layer has no f32 weights (model
    /// loaded from a file where it was int8).
    pub fn set_f32_layers(&mut self, names: &[&str]) -> Result<()> {
        for n in names {
            let l = self
                .layers
                .iter()
                .find(|l| l.spec.name == *n)
                .ok_or_else(|| ModelError::Invalid(format!("no layer named {n}")))?;
            if l.wf.is_none() {
                return Err(ModelError::Invalid(format!("{n}: no f32 weights")));
            }
        }
        for l in &mut self.layers {
            l.keep_f32 = names.contains(&l.spec.name.as_str());
        }
        Ok(())
    }

    /// Times every conv layer in f32 and in int8 (all layers int8, whatever the choice) over
    /// `reps` forward passes (all stages) and returns the medians, plus the medians of the whole
    /// forward in f32, all-int8 and the chosen mix. The three kinds of pass alternate, each
    /// timed pass right after an untimed one of its own kind.
    pub fn profile(&self, left: &Tensor, right: &Tensor, reps: usize) -> Result<Profile> {
        let reps = reps.max(1);
        let n = self.layers.len();
        let mut per: Vec<[Vec<f64>; 2]> = vec![[Vec::new(), Vec::new()]; n];
        let mut totals: [Vec<f64>; 3] = [Vec::new(), Vec::new(), Vec::new()];
        let mut segs: Vec<(&'static str, [Vec<f64>; 2])> = Vec::new();
        for _ in 0..reps {
            for (k, (mode, all)) in [(Mode::F32, false), (Mode::Int8, true), (Mode::Int8, false)]
                .into_iter()
                .enumerate()
            {
                let pass = || -> Result<(Graph, f64)> {
                    let mut g = Graph::new(LayersRef::Shared(&self.layers), mode);
                    g.all_int8 = all;
                    g.prof = Profiler::new(k < 2);
                    let t0 = std::time::Instant::now();
                    graph_forward(&self.net, &mut g, left, right, STAGES - 1, None)?;
                    Ok((g, t0.elapsed().as_secs_f64() * 1e3))
                };
                // An untimed pass of the same mode first (the warm-up): the timed one then
                // finds its threads, caches and allocator as a stream of frames leaves them,
                // not as the previous mode's pass did (which had charged the first layer).
                pass()?;
                let (g, ms) = pass()?;
                totals[k].push(ms);
                if k < 2 {
                    // Sum per label over this pass.
                    let mut sums: Vec<(&'static str, f64)> = Vec::new();
                    for &(label, t) in &g.prof.sections {
                        match sums.iter_mut().find(|(l, _)| *l == label) {
                            Some(e) => e.1 += t,
                            None => sums.push((label, t)),
                        }
                    }
                    for (label, t) in sums {
                        match segs.iter_mut().find(|(l, _)| *l == label) {
                            Some(e) => e.1[k].push(t),
                            None => {
                                let mut v = [Vec::new(), Vec::new()];
                                v[k].push(t);
                                segs.push((label, v));
                            }
                        }
                    }
                }
                for &(i, t) in &g.prof.convs {
                    per[i][k].push(t);
                }
            }
        }
        let layers = self
            .layers
            .iter()
            .zip(&per)
            .map(|(l, [f, q])| LayerTiming {
                name: l.spec.name.clone(),
                cin: l.spec.cin,
                cout: l.spec.cout,
                kernel: l.kernel(),
                dilation: l.spec.dilation,
                f32_ms: median(f),
                int8_ms: median(q),
                keep_f32: l.keep_f32,
            })
            .collect();
        Ok(Profile {
            layers,
            between: segs
                .into_iter()
                .map(|(l, [f, q])| (l.to_string(), median(&f), median(&q)))
                .collect(),
            f32_ms: median(&totals[0]),
            int8_all_ms: median(&totals[1]),
            mixed_ms: median(&totals[2]),
        })
    }

    /// The worker threads of the int8 layers (the first one's: [`Self::set_threads`] sets them
    /// all alike; 1 without int8 layers).
    pub fn threads(&self) -> usize {
        self.layers
            .iter()
            .find_map(|l| l.q.as_ref().map(|q| q.threads))
            .unwrap_or(1)
    }

    /// Sets the worker threads of every int8 layer.
    pub fn set_threads(&mut self, threads: usize) {
        for l in &mut self.layers {
            if let Some(q) = &mut l.q {
                q.threads = threads.max(1);
            }
        }
    }

    /// Runs every int8 layer on kernel path `path` (tests compare the paths on one model; the
    /// default is the best path of this CPU, or `GOUSM_QUANT_PATH`).
    #[cfg(test)]
    pub(crate) fn set_path(&mut self, path: crate::quant::Path) {
        for l in &mut self.layers {
            if let Some(q) = &mut l.q {
                q.path = path;
            }
        }
    }

    /// How many layers hold a kept u8 output ([`OutSlot`]).
    #[cfg(test)]
    pub(crate) fn kept_outputs(&self) -> usize {
        self.slots
            .0
            .lock()
            .map_or(0, |s| s.layers.iter().flatten().count())
    }

    /// Activation ranges observed in calibration: (layer, input (min, max), output (min, max)).
    pub fn ranges(&self) -> Vec<LayerRange> {
        self.layers
            .iter()
            .map(|l| (l.spec.name.clone(), l.range_in, l.range_out))
            .collect()
    }
}

/// Per-layer timings of [`QuantGousm::profile`].
#[derive(Clone, Debug)]
pub struct LayerTiming {
    pub name: String,
    pub cin: usize,
    pub cout: usize,
    pub kernel: Vec<usize>,
    pub dilation: usize,
    /// Median over the passes of the layer's total time per forward (ms).
    pub f32_ms: f64,
    pub int8_ms: f64,
    /// Whether the current choice runs it in f32.
    pub keep_f32: bool,
}

/// Result of [`QuantGousm::profile`].
#[derive(Clone, Debug)]
pub struct Profile {
    pub layers: Vec<LayerTiming>,
    /// The code between the convs: (segment, f32 ms, all-int8 ms), medians.
    pub between: Vec<(String, f64, f64)>,
    /// Whole forward (all stages), medians: f32, every layer int8, the chosen mix.
    pub f32_ms: f64,
    pub int8_all_ms: f64,
    pub mixed_ms: f64,
}

fn median(v: &[f64]) -> f64 {
    if v.is_empty() {
        return 0.0;
    }
    let mut v = v.to_vec();
    v.sort_by(|a, b| a.total_cmp(b));
    v[v.len() / 2]
}

/// Fraction of each activation's values left out on either side of its calibrated range:
/// `GOUSM_CALIB_CLIP` (e.g. `0` for plain min/max), default [`CALIB_CLIP`].
fn calib_clip() -> f64 {
    std::env::var("GOUSM_CALIB_CLIP")
        .ok()
        .and_then(|s| s.parse::<f64>().ok())
        .filter(|c| (0.0..0.5).contains(c))
        .unwrap_or(CALIB_CLIP)
}

/// Default of `calib_clip` (measured, see the module doc).
pub const CALIB_CLIP: f64 = 3e-3;

fn f32_bytes(v: &[f32]) -> Vec<u8> {
    v.iter().flat_map(|x| x.to_le_bytes()).collect()
}

fn bytes_f32(b: &[u8]) -> Vec<f32> {
    b.chunks_exact(4)
        .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
        .collect()
}

/// The i8 weights of a conv in `[cout][cin][taps]` order (inverse of the packing).
fn unpack_i8(q: &QConv) -> Vec<i8> {
    let w = &q.w;
    let taps: usize = w.kernel.iter().product();
    let cg = w.cin.div_ceil(4);
    let mut out = vec![0i8; w.cout * w.cin * taps];
    for n in 0..w.cout {
        for c in 0..w.cin {
            for t in 0..taps {
                out[(n * w.cin + c) * taps + t] =
                    w.data[((n / 16 * taps + t) * cg + c / 4) * 64 + (n % 16) * 4 + c % 4];
            }
        }
    }
    out
}

enum LayersRef<'a> {
    Shared(&'a [Layer]),
    Mut(&'a mut [Layer]),
}

/// Timings of one pass when enabled ([`QuantGousm::profile`]); a no-op otherwise.
#[derive(Default)]
struct Profiler {
    on: bool,
    /// (layer, milliseconds) of every conv call.
    convs: Vec<(usize, f64)>,
    /// (section, milliseconds) of the code between the convs.
    sections: Vec<(&'static str, f64)>,
}

impl Profiler {
    fn new(on: bool) -> Self {
        Self {
            on,
            ..Self::default()
        }
    }

    /// Runs `f`, charging its time to `label`.
    fn section<T>(
        &mut self,
        label: &'static str,
        f: impl FnOnce() -> candle_core::Result<T>,
    ) -> candle_core::Result<T> {
        if !self.on {
            return f();
        }
        let t0 = std::time::Instant::now();
        let y = f();
        self.sections
            .push((label, t0.elapsed().as_secs_f64() * 1e3));
        y
    }

    /// The start of a conv call (when enabled), for [`Self::conv_done`].
    fn start(&self) -> Option<std::time::Instant> {
        self.on.then(std::time::Instant::now)
    }

    fn conv_done(&mut self, layer: usize, t0: Option<std::time::Instant>) {
        if let Some(t0) = t0 {
            self.convs.push((layer, t0.elapsed().as_secs_f64() * 1e3));
        }
    }
}

struct Graph<'a> {
    layers: LayersRef<'a>,
    mode: Mode,
    /// In `Mode::Int8`: ignore `keep_f32` (every layer int8; profiling).
    all_int8: bool,
    prof: Profiler,
    /// The values of the previous pass, written in place when present ([`KeptValues`]).
    slots: Option<&'a mut KeptValues>,
}

impl<'a> Graph<'a> {
    fn new(layers: LayersRef<'a>, mode: Mode) -> Self {
        Self {
            layers,
            mode,
            all_int8: false,
            prof: Profiler::default(),
            slots: None,
        }
    }

    fn layer(&self, i: usize) -> &Layer {
        match &self.layers {
            LayersRef::Shared(l) => &l[i],
            LayersRef::Mut(l) => &l[i],
        }
    }

    /// Whether layer `i` runs int8 in this pass.
    fn is_int8(&self, i: usize) -> bool {
        self.mode == Mode::Int8 && (self.all_int8 || !self.layer(i).keep_f32)
    }

    /// Layer `i` on the concatenation of `parts` (see [`QConv::forward_parts`]) when it runs
    /// int8 by the row kernels; `None` otherwise (the caller concatenates and calls `conv`).
    fn conv_parts(
        &mut self,
        i: usize,
        parts: &[Part],
        along_batch: bool,
    ) -> candle_core::Result<Option<V>> {
        if !self.is_int8(i) {
            return Ok(None);
        }
        let t0 = self.prof.start();
        let mut slot = self.take_slot(i, false)?;
        let (q, out) = self.int8_conv_of(i)?;
        let cout = q.cout;
        let y = q.forward_parts_in(parts, along_batch, out, slot.as_mut());
        self.put_slot(i, slot);
        let Some(y) = y? else {
            return Ok(None);
        };
        let v = graph_value(y, out, cout)?;
        self.prof.conv_done(i, t0);
        Ok(Some(v))
    }

    /// Layer `i` on `x`, adding `res` (f32 or quantised) before the layer's post activation.
    fn conv(&mut self, i: usize, x: &V, res: Option<&V>) -> candle_core::Result<V> {
        self.conv_keeping(i, x, res, false)
    }

    /// [`Self::conv`] of a layer whose output stays inside the pass even when it is f32 (the
    /// features the cost volume reads, the score volume): kept for the next pass like the u8
    /// activations. Never for a value the pass returns.
    fn conv_internal(&mut self, i: usize, x: &V, res: Option<&V>) -> candle_core::Result<V> {
        self.conv_keeping(i, x, res, true)
    }

    fn conv_keeping(
        &mut self,
        i: usize,
        x: &V,
        res: Option<&V>,
        keep_f32: bool,
    ) -> candle_core::Result<V> {
        let t0 = self.prof.start();
        let y = if self.is_int8(i) {
            let mut slot = self.take_slot(i, keep_f32)?;
            let y = self.conv_int8_in(i, x, res, slot.as_mut());
            self.put_slot(i, slot);
            y?
        } else {
            self.conv_f32(i, x, res)?
        };
        self.prof.conv_done(i, t0);
        Ok(y)
    }

    fn conv_f32(&mut self, i: usize, x: &V, res: Option<&V>) -> candle_core::Result<V> {
        let l = self.layer(i);
        let (w, b) = l
            .wf
            .as_ref()
            .ok_or_else(|| candle_core::Error::Msg(format!("{}: no f32 weights", l.spec.name)))?;
        let xf = x.f32()?;
        let act = l.conv_act();
        let mut y = if l.is3d() {
            let cfg = Conv3dCfg {
                stride: [l.spec.stride; 3],
                padding: [l.spec.padding(); 3],
                dilation: [l.spec.dilation; 3],
            };
            fops::conv3d_act(&xf, w, Some(b), cfg, act)?
        } else {
            let cfg = Conv2dCfg {
                stride: (l.spec.stride, l.spec.stride),
                padding: (l.spec.padding(), l.spec.padding()),
                dilation: (l.spec.dilation, l.spec.dilation),
            };
            fops::conv2d_act(&xf, w, Some(b), cfg, act)?
        };
        if let Some((g, b)) = &l.batch_norm {
            y = fops::batch_norm_act(y, g, b, BN_EPS, l.spec.act)?;
        }
        let y = add_residual(y, res, l.post())?;
        if let LayersRef::Mut(ls) = &mut self.layers {
            let l = &mut ls[i];
            Layer::observe(&mut l.range_in, &xf)?;
            Layer::observe(&mut l.range_out, &y)?;
        }
        Ok(V::F(y))
    }

    /// Layer `i`'s int8 convolution and what it should write: u8 only when some consumer reads
    /// int8 (else straight to f32, no round trip).
    fn int8_conv_of(&self, i: usize) -> candle_core::Result<(&QConv, OutKind)> {
        let l = self.layer(i);
        let q = l
            .q
            .as_ref()
            .ok_or_else(|| candle_core::Error::Msg(format!("{}: not quantised", l.spec.name)))?;
        let out = match q.out {
            OutKind::U8(p) if l.consumers.iter().any(|&c| self.is_int8(c)) => OutKind::U8(p),
            _ => OutKind::F32,
        };
        Ok((q, out))
    }

    /// Layer `i`'s output slot, taken out of the graph while the layer runs: for a u8 output
    /// (always the pass's own), and for an f32 one only with `keep_f32` (see `conv_internal`).
    fn take_slot(&mut self, i: usize, keep_f32: bool) -> candle_core::Result<Option<OutSlot>> {
        let keep = keep_f32 || matches!(self.int8_conv_of(i)?.1, OutKind::U8(_));
        Ok(self
            .slots
            .as_deref_mut()
            .filter(|_| keep)
            .map(|s| std::mem::take(&mut s.layers[s.slot_of[i]])))
    }

    fn put_slot(&mut self, i: usize, slot: Option<OutSlot>) {
        if let (Some(s), Some(v)) = (self.slots.as_deref_mut(), slot) {
            s.layers[s.slot_of[i]] = v;
        }
    }

    /// An f32 tensor of `dims` that `fill` writes, kept for the next pass as `key`; its time
    /// charged to `label`.
    fn kept_f32(
        &mut self,
        label: &'static str,
        key: Kept,
        dims: &[usize],
        fill: impl FnOnce(&mut [f32]) -> candle_core::Result<()>,
    ) -> candle_core::Result<Tensor> {
        let mut slot = self
            .slots
            .as_deref_mut()
            .map(|s| std::mem::take(&mut s.values[key.index()]));
        let t = self
            .prof
            .section(label, || kept_tensor(slot.as_mut(), dims, fill));
        if let (Some(s), Some(v)) = (self.slots.as_deref_mut(), slot) {
            s.values[key.index()] = v;
        }
        t
    }

    /// `x` (B, C, H, W) resized to `oh x ow` as `fops::resize_bilinear` does, kept as `key`
    /// (`x` itself at its own size).
    fn resized(
        &mut self,
        label: &'static str,
        key: Kept,
        x: &Tensor,
        oh: usize,
        ow: usize,
    ) -> candle_core::Result<Tensor> {
        let (b, c, h, w) = x.dims4()?;
        if (h, w) == (oh, ow) {
            return Ok(x.clone());
        }
        self.kept_f32(label, key, &[b, c, oh, ow], |d| {
            fops::resize_bilinear_into(x, oh, ow, d)
        })
    }

    /// `v` as f32 channels-first: an f32 value as it is, a quantised one dequantised into the
    /// tensor kept as `key`.
    fn dequantized(
        &mut self,
        label: &'static str,
        key: Kept,
        v: &V,
    ) -> candle_core::Result<Tensor> {
        let a = match v {
            V::F(t) => return Ok(t.clone()),
            V::Q(a) => a,
        };
        let cl = ChannelsLast::of(a.t.dims(), a.c);
        self.kept_f32(label, key, &cl.cf_dims, |out| {
            with_values(&a.t, |x: &[u8]| {
                dequantize_cl_to_cf_into(x, &cl, a.q, out);
                Ok(())
            })
        })
    }

    fn conv_int8_in(
        &self,
        i: usize,
        x: &V,
        res: Option<&V>,
        slot: Option<&mut OutSlot>,
    ) -> candle_core::Result<V> {
        let (q, out) = self.int8_conv_of(i)?;
        let residual = match res {
            None => None,
            Some(V::F(t)) => Some(QResidual::F32(t.clone())),
            Some(V::Q(a)) => Some(QResidual::U8(a.clone())),
        };
        let (x, input_q) = self.int8_input(i, q, x)?;
        let y = q.forward_ex_in(x, input_q, residual.as_ref(), out, slot)?;
        graph_value(y, out, q.cout)
    }

    /// Layer `i`'s int8 input: an f32 tensor (quantised by the conv with its own parameters)
    /// or a u8 activation with the channels the conv reads.
    fn int8_input<'x>(
        &self,
        i: usize,
        q: &QConv,
        x: &'x V,
    ) -> candle_core::Result<(&'x Tensor, QParams)> {
        match x {
            V::F(t) => Ok((t, q.input_q)),
            V::Q(a) if a.c != q.cin => candle_core::bail!(
                "{}: input has {} channels, want {}",
                self.layer(i).spec.name,
                a.c,
                q.cin
            ),
            V::Q(a) => Ok((&a.t, a.q)),
        }
    }

    /// Layer `i` (no residual) as f32 channels-last `(B, H, W, ld)`, `ld >= cout`: what the
    /// convex upsampling reads. Its int8 conv stores a position's channels as one vector where
    /// channels-first scatters them (at 11 channels the scatter was most of the layer's time);
    /// a layer kept in f32 is transposed.
    fn conv_channels_last(&mut self, i: usize, x: &V) -> candle_core::Result<Tensor> {
        let t0 = self.prof.start();
        let y = if self.is_int8(i) {
            // Kept for the next pass in the layer's own slot (no allocation per frame): the
            // convex pass reads it and drops it within the stage.
            let mut slot = self.take_slot(i, true)?;
            let y = self.int8_channels_last(i, x, slot.as_mut());
            self.put_slot(i, slot);
            y?
        } else {
            self.conv_f32(i, x, None)?
                .f32()?
                .permute((0, 2, 3, 1))?
                .contiguous()?
        };
        self.prof.conv_done(i, t0);
        Ok(y)
    }

    /// Layer `i`'s int8 conv (no residual) with a channels-last f32 output, in `slot` if given.
    fn int8_channels_last(
        &self,
        i: usize,
        x: &V,
        slot: Option<&mut OutSlot>,
    ) -> candle_core::Result<Tensor> {
        let (q, _) = self.int8_conv_of(i)?;
        let (x, input_q) = self.int8_input(i, q, x)?;
        q.forward_ex_in(x, input_q, None, OutKind::F32Cl, slot)
    }
}

/// A conv's output as a graph value: u8 channels-last with its parameters, or f32
/// channels-first (a channels-last f32 output is no graph value, see
/// [`Graph::conv_channels_last`]).
fn graph_value(y: Tensor, out: OutKind, cout: usize) -> candle_core::Result<V> {
    match out {
        OutKind::U8(q) => Ok(V::Q(QAct { t: y, q, c: cout })),
        OutKind::F32 => Ok(V::F(y)),
        OutKind::F32Cl => candle_core::bail!("a channels-last f32 output is not a graph value"),
    }
}

/// `post(y + res)` in f32 (`y` without a residual).
fn add_residual(mut y: Tensor, res: Option<&V>, mut post: Act) -> candle_core::Result<Tensor> {
    if let Some(r) = res {
        let r = r.f32()?;
        y = if post == Act::Relu {
            post = Act::None;
            fops::add_relu(&y, &r)?
        } else {
            fops::add(&y, &r)?
        };
    }
    match post {
        Act::None => Ok(y),
        Act::Relu => y.relu(),
        Act::Leaky(s) => candle_nn::ops::leaky_relu(&y, s as f64),
    }
}

/// `fops::soft_argmax` (expected level x `scale` under a softmax over dim 1 of `(B, D, H, W)`)
/// in one vectorisable pass, for the int8 forward: candle's softmax over a non-last dim costs
/// 8 ms at 1/8 of 1248x384 on this machine, this about 0.3 ms. With `kind`, also the confidence
/// of the same distribution (see [`fops::soft_argmax_confidence`], which this is).
pub(crate) fn soft_argmax_fused(
    score: &Tensor,
    scale: f32,
    kind: Option<fops::ConfidenceKind>,
    radius: Option<usize>,
) -> candle_core::Result<(Tensor, Option<Tensor>)> {
    fops::soft_argmax_confidence(score, scale, kind, radius)
}

/// Label of the semi-global aggregation in [`QuantGousm::profile`].
const SEMI_GLOBAL: &str = "semi-global aggregation";

/// Label of the refinement's input preparation in [`QuantGousm::profile`].
const REFINE_INPUTS: &str = "refine inputs (resize, dequantise, cat)";
/// Label of a convex stage's upsampling in [`QuantGousm::profile`].
const CONVEX: &str = "refine convex upsampling";
/// Label of the refinement's local correlation in [`QuantGousm::profile`].
const REFINE_CORR: &str = "refine local correlation";

/// The GOUSM graph (mirrors `crate::net::Gousm::forward`, eval mode) over the layers of `plan`.
fn graph_forward(
    net: &Net,
    g: &mut Graph,
    left: &Tensor,
    right: &Tensor,
    last_stage: usize,
    conf_kind: Option<fops::ConfidenceKind>,
) -> candle_core::Result<(Vec<Tensor>, Option<Tensor>)> {
    let (cfg, plan) = (&net.cfg, &net.plan);
    let (b, h, w) = crate::net::check_inputs(left, right, last_stage)?;
    let (hp, wp) = (h.div_ceil(8) * 8, w.div_ceil(8) * 8);
    // Replicate padding commutes with the (element-wise affine) normalisation: the int8 pass
    // pads the raw images and folds the normalisation into the first conv's quantisation.
    let norm = |x: &Tensor| (x - INPUT_MEAN)? * (1.0 / INPUT_STD);
    let pad = |x: &Tensor| crate::ops::pad_replicate(x, hp, wp);
    let (nm, na) = ((1.0 / INPUT_STD) as f32, (-INPUT_MEAN / INPUT_STD) as f32);
    let fused = g.mode == Mode::Int8;
    let fe = &plan.features;

    // Features. conv1 reads both raw images (int8: normalised inside its quantisation), else
    // their normalised, padded concatenation.
    let input = "input normalisation + cat";
    let (lraw, rraw) = g.prof.section(input, || {
        Ok(if fused {
            (pad(left)?, pad(right)?)
        } else {
            (left.clone(), right.clone())
        })
    })?;
    let parts = [
        Part::F32 {
            t: &lraw,
            mul: nm,
            add: na,
        },
        Part::F32 {
            t: &rraw,
            mul: nm,
            add: na,
        },
    ];
    let f1 = match g.conv_parts(fe.down[0], &parts, true)? {
        Some(v) => v,
        None => {
            let both = g.prof.section(input, || {
                let (l, r) = if fused {
                    (norm(&lraw)?, norm(&rraw)?)
                } else {
                    (pad(&norm(left)?)?, pad(&norm(right)?)?)
                };
                Ok(V::F(Tensor::cat(&[&l, &r], 0)?))
            })?;
            g.conv(fe.down[0], &both, None)?
        }
    };
    // The normalised left image (f32 modes; the int8 pass resizes the raw one), and the right
    // one where a full-resolution stage correlates the images.
    let l = g
        .prof
        .section(input, || (!fused).then(|| pad(&norm(left)?)).transpose())?;
    let image_corr = plan
        .refine
        .iter()
        .any(|r| r.tap.is_none() && r.corr_radius > 0);
    let rn = g.prof.section(input, || {
        (!fused && image_corr)
            .then(|| pad(&norm(right)?))
            .transpose()
    })?;
    let f2 = g.conv(fe.down[1], &f1, None)?;
    let f3 = g.conv(fe.down[2], &f2, None)?;
    let mut f = f3.clone();
    // The outputs a refinement stage taps, kept to the end; the others dropped now.
    let tapped = |i| plan.refine.iter().any(|r| r.tap == Some(i));
    let down: Vec<Option<V>> = [f1, f2, f3]
        .into_iter()
        .enumerate()
        .map(|(i, v)| tapped(i).then_some(v))
        .collect();
    for &[c1, c2] in &fe.res {
        let y = g.conv(c1, &f, None)?;
        f = g.conv(c2, &y, Some(&f))?;
    }
    let f = g.conv_internal(fe.out, &f, None)?;
    let f = g.dequantized("features to f32", Kept::Features, &f)?;
    let (fl, fr) = (f.narrow(0, 0, b)?, f.narrow(0, b, b)?);

    // Cost volume and aggregation. The first 3-D conv (int8, row kernels) computes the
    // correlation volume itself while quantising it, else the volume is made in f32 first.
    let ag = &plan.aggregation;
    let convs3d: Vec<usize> = ag.layers.iter().copied().chain([ag.out]).collect();
    let (groups, levels) = (cfg.groups, cfg.levels());
    let gwc = [Part::Gwc {
        left: &fl,
        right: &fr,
        groups,
        levels,
    }];
    let mut hagg = match g.conv_parts(convs3d[0], &gwc, false)? {
        Some(v) => v,
        None => {
            let cost = g.prof.section("cost volume", || {
                Ok(V::F(fops::gwc_volume(&fl, &fr, groups, levels)?))
            })?;
            g.conv(convs3d[0], &cost, None)?
        }
    };
    for &i in &convs3d[1..] {
        hagg = g.conv_internal(i, &hagg, None)?;
    }
    let mut score = hagg.f32()?.squeeze(1)?;
    if let Some(sg) = net.semi_global {
        // `score + gain * A(score)` ([`fops::semi_global_raw`]), read from the score volume.
        let dims = score.dims4()?;
        let [p1, p2] = sg.penalties;
        let s = score.contiguous()?;
        let mut scratch = g
            .slots
            .as_deref_mut()
            .map(|k| std::mem::take(&mut k.semi_global))
            .unwrap_or_default();
        score = g.kept_f32(SEMI_GLOBAL, Kept::SemiGlobal, s.dims(), |out| {
            with_values(&s, |v: &[f32]| {
                fops::semi_global_raw_with(v, dims, [p1, p2, sg.gain], out, &mut scratch);
                Ok(())
            })
        })?;
        if let Some(k) = g.slots.as_deref_mut() {
            k.semi_global = scratch;
        }
    }
    let (mut disp, conf) = g.prof.section("soft-argmax", || {
        let radius = cfg.soft_argmax_radius;
        if fused {
            soft_argmax_fused(&score, 8.0, conf_kind, radius)
        } else {
            let c = match conf_kind {
                Some(k) => fops::soft_argmax_confidence(&score, 8.0, Some(k), radius)?.1,
                None => None,
            };
            Ok((fops::soft_argmax_window(&score, 8.0, radius)?, c))
        }
    })?;
    let crop = |d: &Tensor, s: usize| crate::net::crop_to_stage(d, s, h, w);
    let conf = conf.map(|c| crop(&c, 0)).transpose()?;
    let mut out = Vec::with_capacity(last_stage + 1);
    out.push(crop(&disp, 0)?);

    // Refinement stages.
    let inv_max = 1.0 / cfg.max_disp as f64;
    for s in 1..=last_stage {
        let r = &plan.refine[s - 1];
        let fct = stage_factor(s);
        let (hs, ws) = (hp / fct, wp / fct);
        let feat = r.tap.and_then(|t| down[t].as_ref());
        let up = g.resized(REFINE_INPUTS, Kept::Up(s), &disp, hs, ws)?;
        let left_image = match &l {
            Some(l) => l.clone(),
            None => lraw.narrow(0, 0, b)?,
        };
        let img = g.resized(REFINE_INPUTS, Kept::Image(s), &left_image, hs, ws)?;
        // The local correlation (f32), from the tapped features of both views or the images.
        let corr = if r.corr_radius > 0 {
            Some(g.prof.section(REFINE_CORR, || {
                let (fl, fr) = match feat {
                    Some(f) => {
                        let f = f.f32()?;
                        (f.narrow(0, 0, b)?, f.narrow(0, b, b)?)
                    }
                    None => {
                        let rimg = match &rn {
                            Some(rn) => fops::resize_bilinear(rn, hs, ws)?,
                            None => norm(&fops::resize_bilinear(&rraw, hs, ws)?)?,
                        };
                        let limg = if fused { norm(&img)? } else { img.clone() };
                        (limg, rimg)
                    }
                };
                crate::net::stage_correlation(&fl, &fr, &up, s, r.corr_radius)
            })?)
        } else {
            None
        };
        // int8: the parts go straight into conv_in's quantisation.
        let direct = if fused {
            let mut parts = vec![Part::F32 {
                t: &up,
                mul: inv_max as f32,
                add: 0.0,
            }];
            match feat {
                Some(V::Q(a)) => parts.push(Part::U8(a)),
                Some(V::F(t)) => parts.push(Part::F32 {
                    t,
                    mul: 1.0,
                    add: 0.0,
                }),
                None => {}
            }
            parts.push(Part::F32 {
                t: &img,
                mul: nm,
                add: na,
            });
            if let Some(c) = &corr {
                parts.push(Part::F32 {
                    t: c,
                    mul: 1.0,
                    add: 0.0,
                });
            }
            g.conv_parts(r.conv_in, &parts, false)?
        } else {
            None
        };
        let mut hh = match direct {
            Some(v) => v,
            None => {
                let x = g.prof.section(REFINE_INPUTS, || {
                    let mut x = vec![(&up * inv_max)?];
                    if let Some(f) = feat {
                        x.push(f.narrow_batch(0, b)?.f32()?);
                    }
                    x.push(if fused { norm(&img)? } else { img.clone() });
                    x.extend(corr.clone());
                    Tensor::cat(&x, 1)
                })?;
                g.conv(r.conv_in, &V::F(x), None)?
            }
        };
        for &bi in &r.blocks {
            hh = g.conv(bi, &hh, Some(&hh.clone()))?;
        }
        disp = if r.convex {
            let o = g.conv_channels_last(r.conv_out, &hh)?;
            g.prof.section(CONVEX, || {
                fops::convex_refine_infer_channels_last(&up, &disp, &o)
            })?
        } else {
            g.conv(r.conv_out, &hh, Some(&V::F(up)))?.f32()?
        };
        g.prof.section("crop", || {
            out.push(crop(&disp, s)?);
            Ok(())
        })?;
    }
    Ok((out, conf))
}
