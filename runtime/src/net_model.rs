//! The GOUSM network (`gousm_model::net`, paper Sec 4.2) behind the forward stage's
//! [`DepthModel`] trait.
//!
//! Allocation: candle creates the input tensors (a copy of the slot's planar images) and every
//! intermediate tensor per call, and the output is copied out into the slot. This is the one
//! stage that allocates per frame; the runtime bench reports how much: with the edge preset,
//! about 1,440 allocations and 159 MB per frame at 1248x384, 1,450 and 41 MB at 640x192
//! (`cargo bench -p gousm-benches --bench runtime`, 2 cores, 2026-12-13 23:56 UTC). Resident
//! memory stays flat all the same (the soak test): the allocator reuses the same blocks.

use candle_core::{Device, Tensor};
use gousm_model::net::{GousmConfig, Precision, StereoNet, WeightsSource};
use gousm_model::quant::calib;

use crate::error::{Result, RuntimeError};
use crate::model::DepthModel;

pub struct NetModel {
    net: Box<dyn StereoNet>,
    device: Device,
    what: String,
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
        })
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
        left: &[f32],
        right: &[f32],
        w: usize,
        h: usize,
        last_stage: usize,
        out: &mut [f32],
    ) -> Result<(usize, usize)> {
        let l = Tensor::from_slice(&left[..3 * w * h], (1, 3, h, w), &self.device)?;
        let r = Tensor::from_slice(&right[..3 * w * h], (1, 3, h, w), &self.device)?;
        let outs = self.net.infer(&l, &r, last_stage)?;
        let d = outs
            .last()
            .ok_or_else(|| RuntimeError::Model("the network returned no stage".into()))?;
        let (_, _, sh, sw) = d.dims4()?;
        let v = d.flatten_all()?.to_vec1::<f32>()?;
        if v.len() > out.len() {
            return Err(RuntimeError::Model(format!(
                "stage {last_stage} output {sw}x{sh} is larger than the frame {w}x{h}"
            )));
        }
        out[..v.len()].copy_from_slice(&v);
        Ok((sw, sh))
    }

    fn describe(&self) -> String {
        self.what.clone()
    }
}
