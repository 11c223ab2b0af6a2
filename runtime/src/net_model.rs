//! The GOUSM network (`gousm_model::net`, paper Sec 4.2) behind the forward stage's
//! [`DepthModel`] trait.
//!
//! Allocation: the slot's planar 8-bit images are converted into the input tensors of the
//! previous frame, in place, and the last stage is copied straight out of its tensor into the
//! slot. The int8 network keeps its activations from one frame to the next and writes them in
//! place (`gousm_model::quant::QuantGousm`); what it still allocates per frame is the f32
//! values it returns and a few f32 intermediates candle makes (the runtime bench reports it:
//! `cargo bench -p gousm-benches --bench runtime`). With the default weights, int8, at
//! 1248x384, on a 2-core AMD EPYC Zen 5 (2026-12-24): 7.1 MB in about 3,270 allocations per
//! frame (2.5 MB at 640x192), against 48.7 MB before the activations were kept; the kept
//! values cost about 12 MB of resident memory. The f32 network allocates every intermediate
//! tensor per call. Resident memory stays flat all the same (the
//! soak test): the allocator reuses the same blocks.
//!
//! Confidence: every pass is `StereoNet::infer_with_confidence` (f32 and int8 alike: both
//! compute the sharpness of the 1/8 soft-argmax inside their forward pass), brought to full
//! resolution with the refinement term by `gousm_model::confidence::network_confidence_into`
//! with [`ConfidenceParams::default`]; the post stage applies the occlusion term. The
//! refinement term compares with the prediction at full resolution upsampled as the post stage
//! upsamples it (the same [`StageUpsampler`]), so it sees the disparity that is published; a
//! pass that stops at the first stage has no refinement term and upsamples nothing.

use candle_core::{Device, Tensor};
use gousm_model::DisparityMap;
use gousm_model::confidence::{ConfidenceParams, network_confidence_into, uses_refinement_term};
use gousm_model::net::{GousmConfig, Precision, StereoNet, WeightsSource};
use gousm_model::quant::calib;

use crate::error::{Result, RuntimeError};
use crate::frame::{FrameFormat, StageUpsampler};
use crate::model::{DepthModel, ForwardOut, StereoInput};

pub struct NetModel {
    net: Box<dyn StereoNet>,
    device: Device,
    what: String,
    confidence: ConfidenceParams,
    /// The network's input tensors `(1, 3, h, w)`, left and right, written in place each frame
    /// (made again when the frame size changes).
    inputs: Option<(Tensor, Tensor)>,
    /// The last stage at full resolution, for the confidence's refinement term.
    full: DisparityMap,
    upsampler: StageUpsampler,
}

impl NetModel {
    /// The network of `weights` in `precision` for frames of `size` (width, height; int8
    /// weights made on the fly are calibrated at that size). Its configuration is the one saved
    /// with the weights (embedded, or `W.json` beside a file), else the preset `preset`.
    pub fn new(
        weights: &WeightsSource,
        preset: &str,
        precision: Precision,
        size: (usize, usize),
    ) -> Result<Self> {
        let cfg = match weights.saved_config()? {
            Some(c) => c,
            None => GousmConfig::preset(preset).ok_or_else(|| {
                RuntimeError::Invalid(format!(
                    "--preset {preset}: unknown ({})",
                    GousmConfig::PRESETS.join(", ")
                ))
            })?,
        };
        let (net, what) = calib::load_net(precision, weights, &cfg, size)?;
        let warning = if weights.is_trained() {
            ""
        } else {
            " (timing only; the output is noise)"
        };
        Ok(Self {
            net,
            device: Device::Cpu,
            what: format!("GOUSM {what}{warning}"),
            confidence: ConfidenceParams::default(),
            inputs: None,
            full: DisparityMap::new(size.0, size.1),
            upsampler: StageUpsampler::new(FrameFormat {
                width: size.0,
                height: size.1,
            }),
        })
    }

    /// The views' planar 8-bit values as the network's `(1, 3, h, w)` f32 inputs in [0, 1]
    /// (`v as f32 * (1 / 255)`, the values `gousm_model::net::rgb_to_tensor` gives): the one
    /// conversion, into the tensors of the previous frame when the size is unchanged (the
    /// network keeps no reference to its inputs between calls), else into new ones.
    fn input_tensors(&mut self, input: StereoInput<'_>) -> Result<()> {
        let (w, h) = input.size();
        let fits = |t: &Tensor| t.dims() == [1, 3, h, w];
        if !self.inputs.as_ref().is_some_and(|(l, _)| fits(l)) {
            let zeros = || Tensor::zeros((1, 3, h, w), candle_core::DType::F32, &self.device);
            self.inputs = Some((zeros()?, zeros()?));
        }
        if let Some((l, r)) = &self.inputs {
            l.inplace_op1(&FromU8(input.left()))?;
            r.inplace_op1(&FromU8(input.right()))?;
        }
        Ok(())
    }

    /// The buffers of the confidence's refinement term follow a change of frame size.
    fn follow_size(&mut self, w: usize, h: usize) {
        if (self.full.width, self.full.height) != (w, h) {
            self.full = DisparityMap::new(w, h);
            self.upsampler = StageUpsampler::new(FrameFormat {
                width: w,
                height: h,
            });
        }
    }

    /// The last stage's values `v` (`sw x sh`) at full resolution in `self.full`: copied when
    /// the stage is full resolution, upsampled as the post stage does otherwise.
    fn full_resolution(&mut self, v: &[f32], (sw, sh): (usize, usize)) {
        if (sw, sh) == (self.full.width, self.full.height) {
            self.full.data.copy_from_slice(v);
        } else {
            self.upsampler.upsample(v, (sw, sh), &mut self.full.data);
        }
    }
}

impl DepthModel for NetModel {
    fn num_stages(&self) -> usize {
        4
    }

    fn min_size(&self) -> usize {
        // The network pads to its stride itself; below two cells of the 1/8 grid there is
        // nothing to match.
        16
    }

    fn forward(
        &mut self,
        input: StereoInput<'_>,
        last_stage: usize,
        out: ForwardOut<'_>,
    ) -> Result<(usize, usize)> {
        let (w, h) = input.size();
        self.input_tensors(input)?;
        let (l, r) = self
            .inputs
            .as_ref()
            .ok_or_else(|| RuntimeError::Model("no input tensors".into()))?;
        let (outs, conf) =
            self.net
                .infer_with_confidence(l, r, last_stage, self.confidence.kind)?;
        let d = outs
            .last()
            .ok_or_else(|| RuntimeError::Model("the network returned no stage".into()))?;
        let (_, _, sh, sw) = d.dims4()?;
        if sw * sh > out.disparity.len() || out.confidence.len() < w * h {
            return Err(RuntimeError::Model(format!(
                "stage {last_stage} output {sw}x{sh} (or the confidence) is larger than the \
                 frame {w}x{h}"
            )));
        }
        let v = &mut out.disparity[..sw * sh];
        copy_values(d, v)?;
        self.follow_size(w, h);
        if uses_refinement_term(&self.confidence, outs.len()) {
            self.full_resolution(v, (sw, sh));
        }
        network_confidence_into(
            &conf,
            &outs,
            &self.full,
            &self.confidence,
            &mut out.confidence[..w * h],
        )?;
        Ok((sw, sh))
    }

    fn describe(&self) -> String {
        self.what.clone()
    }

    fn threads(&self) -> Option<usize> {
        self.net.threads()
    }

    fn set_threads(&mut self, threads: usize) -> bool {
        self.net.set_threads(threads)
    }
}

/// Writes 8-bit values scaled to [0, 1] into an f32 tensor of as many values, in place.
struct FromU8<'a>(&'a [u8]);

impl candle_core::InplaceOp1 for FromU8<'_> {
    fn name(&self) -> &'static str {
        "gousm-input-from-u8"
    }

    fn cpu_fwd(
        &self,
        st: &mut candle_core::CpuStorage,
        l: &candle_core::Layout,
    ) -> candle_core::Result<()> {
        const S: f32 = 1.0 / 255.0;
        let candle_core::CpuStorage::F32(v) = st else {
            candle_core::bail!("input tensor: f32 only");
        };
        let dst = match l.contiguous_offsets() {
            Some((a, b)) if b - a == self.0.len() => &mut v[a..b],
            _ => candle_core::bail!(
                "input tensor: {:?} values, not contiguous or not {}",
                l.shape(),
                self.0.len()
            ),
        };
        for (d, &s) in dst.iter_mut().zip(self.0) {
            *d = s as f32 * S;
        }
        Ok(())
    }
}

/// Copies the f32 values of `t` (the network's last stage: a view of its padded output, so
/// maybe strided) into `dst`, of exactly as many values, without a temporary.
fn copy_values(t: &Tensor, dst: &mut [f32]) -> Result<()> {
    if t.elem_count() != dst.len() {
        return Err(RuntimeError::Model(format!(
            "stage output of {} values for {}",
            t.elem_count(),
            dst.len()
        )));
    }
    let (st, l) = t.storage_and_layout();
    let candle_core::Storage::Cpu(candle_core::CpuStorage::F32(src)) = &*st else {
        return Err(RuntimeError::Model(
            "stage output: f32 CPU tensor expected".into(),
        ));
    };
    let (dims, stride, o) = (l.dims(), l.stride(), l.start_offset());
    if dims.len() != 4 || stride[3] != 1 {
        return Err(RuntimeError::Model(format!(
            "stage output: dims {dims:?} strides {stride:?}, want rows of contiguous values"
        )));
    }
    let mut rows = dst.chunks_exact_mut(dims[3].max(1));
    for b in 0..dims[0] {
        for c in 0..dims[1] {
            for y in 0..dims[2] {
                let a = o + b * stride[0] + c * stride[1] + y * stride[2];
                if let Some(row) = rows.next() {
                    row.copy_from_slice(&src[a..a + dims[3]]);
                }
            }
        }
    }
    Ok(())
}
