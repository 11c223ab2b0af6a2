//! The GOUSM network (`gousm_model::net`, paper Sec 4.2) behind the forward stage's
//! [`DepthModel`] trait.
//!
//! Allocation: candle creates the input tensors (the slot's planar 8-bit images converted to
//! f32, the one conversion, 2 x 5.8 MB at 1248x384) and every intermediate tensor per call, and
//! the output is copied out into the slot. This is the one stage that allocates per frame; the
//! runtime bench reports how much (`cargo bench -p gousm-benches --bench runtime`). With the
//! default weights, int8, at 1248x384: about 3,400 allocations and 49 MB per frame (2-core AMD
//! EPYC Zen 5, 2026-12-24). Of these, the 35 blocks of 64 KiB or more come to 31 MB: the int8
//! convolutions' outputs (the u8 activations, written inside candle custom ops, which own the
//! storage they return), the refinement's resized inputs and the semi-global aggregation's and
//! soft-argmax's volumes; the input conversion adds 11.5 MB. Running the int8 graph on buffers
//! the model owns between frames would remove most of it. Resident memory stays flat all the same
//! (the soak test): the allocator reuses the same blocks.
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
use crate::model::{DepthModel, ForwardOut};

pub struct NetModel {
    net: Box<dyn StereoNet>,
    device: Device,
    what: String,
    confidence: ConfidenceParams,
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
            full: DisparityMap::new(size.0, size.1),
            upsampler: StageUpsampler::new(FrameFormat {
                width: size.0,
                height: size.1,
            }),
        })
    }

    /// A view's planar 8-bit values as the network's `(1, 3, h, w)` f32 input in [0, 1]: the
    /// one conversion, into the tensor candle needs anyway (`v as f32 * (1 / 255)`, the
    /// values `gousm_model::net::rgb_to_tensor` gives).
    fn input_tensor(&self, v: &[u8], w: usize, h: usize) -> Result<Tensor> {
        const S: f32 = 1.0 / 255.0;
        let f: Vec<f32> = v.iter().map(|&x| x as f32 * S).collect();
        Ok(Tensor::from_vec(f, (1, 3, h, w), &self.device)?)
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

    /// The last stage's values `v` (`sw x sh`) at full resolution in `self.full`: moved in when
    /// the stage is full resolution, upsampled as the post stage does otherwise.
    fn full_resolution(&mut self, v: Vec<f32>, (sw, sh): (usize, usize)) {
        if (sw, sh) == (self.full.width, self.full.height) {
            self.full.data = v;
        } else {
            self.upsampler.upsample(&v, (sw, sh), &mut self.full.data);
        }
    }
}

impl DepthModel for NetModel {
    fn num_stages(&self) -> usize {
        4
    }

    fn check_size(&self, w: usize, h: usize) -> Result<()> {
        // The network pads to its stride itself; below one cell of the 1/8 grid there is nothing
        // to match.
        if w < 16 || h < 16 {
            return Err(RuntimeError::FrameSize {
                width: w,
                height: h,
                reason: "the network needs at least 16x16 pixels".into(),
            });
        }
        Ok(())
    }

    fn forward(
        &mut self,
        left: &[u8],
        right: &[u8],
        w: usize,
        h: usize,
        last_stage: usize,
        out: ForwardOut<'_>,
    ) -> Result<(usize, usize)> {
        let l = self.input_tensor(&left[..3 * w * h], w, h)?;
        let r = self.input_tensor(&right[..3 * w * h], w, h)?;
        let (outs, conf) =
            self.net
                .infer_with_confidence(&l, &r, last_stage, self.confidence.kind)?;
        let d = outs
            .last()
            .ok_or_else(|| RuntimeError::Model("the network returned no stage".into()))?;
        let (_, _, sh, sw) = d.dims4()?;
        let v = d.flatten_all()?.to_vec1::<f32>()?;
        if v.len() > out.disparity.len() || out.confidence.len() < w * h {
            return Err(RuntimeError::Model(format!(
                "stage {last_stage} output {sw}x{sh} (or the confidence) is larger than the \
                 frame {w}x{h}"
            )));
        }
        out.disparity[..v.len()].copy_from_slice(&v);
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
