//! GOAT: geometry-based occlusion-aware training (paper Alg 1).
//!
//! Epoch 1 trains on all pixels. Before every later epoch the occlusion masks of all training
//! samples are recomputed offline from the current model's full-size predictions
//! ([`gousm_model::occlusion::occlusion_mask`], Eq 7-8) and kept in a [`MaskStore`] that is written with
//! every checkpoint; the loss then excludes the masked pixels (Eq 13). When flips are enabled the
//! store also holds a mask for the swapped-and-mirrored orientation of each sample, predicted from
//! that flipped pair (the mirrored left mask would be wrong: the new left view is the old right one).
//!
//! [`MaskMode::PerIteration`] is the comparison the paper argues against: from epoch 2 on, the
//! mask of each step is computed from that step's own (detached) prediction of the crop.

use std::collections::HashMap;
use std::path::Path;

use candle_core::{DType, Device, Tensor};
use serde::{Deserialize, Serialize};

use gousm_model::error::{ModelError, Result};
use gousm_model::plane::Mask;

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum MaskMode {
    /// Baseline: every pixel in every epoch.
    None,
    /// Alg 1: masks recomputed before every epoch after the first.
    #[default]
    Goat,
    /// Masks from each step's own prediction (after epoch 1).
    PerIteration,
}

/// Full-size occlusion masks per training sample and orientation (0 = as is, 1 = flipped).
#[derive(Clone, Debug, Default)]
pub struct MaskStore {
    masks: HashMap<(usize, bool), Mask>,
    /// The epoch (1-based) these masks were computed for; 0 = none yet.
    pub epoch: usize,
}

impl MaskStore {
    pub fn get(&self, index: usize, flipped: bool) -> Option<&Mask> {
        self.masks.get(&(index, flipped))
    }

    pub fn insert(&mut self, index: usize, flipped: bool, mask: Mask) {
        self.masks.insert((index, flipped), mask);
    }

    pub fn len(&self) -> usize {
        self.masks.len()
    }

    pub fn is_empty(&self) -> bool {
        self.masks.is_empty()
    }

    pub fn clear(&mut self) {
        self.masks.clear();
        self.epoch = 0;
    }

    /// Mean fraction of masked pixels.
    pub fn masked_fraction(&self) -> f64 {
        if self.masks.is_empty() {
            return 0.0;
        }
        let s: f64 = self
            .masks
            .values()
            .map(gousm_model::occlusion::occluded_fraction)
            .sum();
        s / self.masks.len() as f64
    }

    /// Writes `mask.<index>.<0|1>` u8 tensors (values 0/1) and `masks.epoch`.
    pub fn save(&self, path: &Path) -> Result<()> {
        let dev = Device::Cpu;
        let mut t: HashMap<String, Tensor> = HashMap::new();
        t.insert(
            "masks.epoch".into(),
            Tensor::new(&[self.epoch as i64], &dev)?,
        );
        for ((i, f), m) in &self.masks {
            let tensor = Tensor::from_vec(m.data.clone(), (m.height, m.width), &dev)?;
            t.insert(format!("mask.{i}.{}", u8::from(*f)), tensor);
        }
        candle_core::safetensors::save(&t, path)?;
        Ok(())
    }

    pub fn load(path: &Path) -> Result<Self> {
        let t = candle_core::safetensors::load(path, &Device::Cpu)
            .map_err(|e| ModelError::format(path, format!("not a mask file: {e}")))?;
        let mut s = MaskStore::default();
        for (k, v) in &t {
            if k == "masks.epoch" {
                s.epoch = v.to_vec1::<i64>()?.first().copied().unwrap_or(0).max(0) as usize;
                continue;
            }
            let parts: Vec<&str> = k.split('.').collect();
            let (Some(i), Some(f)) = (
                parts.get(1).and_then(|x| x.parse::<usize>().ok()),
                parts.get(2).and_then(|x| x.parse::<u8>().ok()),
            ) else {
                return Err(ModelError::format(path, format!("unexpected tensor {k}")));
            };
            let (h, w) = v.dims2()?;
            let data = v.to_dtype(DType::U8)?.flatten_all()?.to_vec1::<u8>()?;
            s.insert(
                i,
                f == 1,
                Mask {
                    width: w,
                    height: h,
                    data,
                },
            );
        }
        Ok(s)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn store_round_trip() {
        let mut s = MaskStore::default();
        let mut m = Mask::new(5, 3);
        m.set(1, 2, 1);
        s.insert(3, true, m.clone());
        s.insert(0, false, Mask::new(4, 4));
        s.epoch = 2;
        let p =
            std::env::temp_dir().join(format!("gousm-masks-{}.safetensors", std::process::id()));
        s.save(&p).unwrap();
        let r = MaskStore::load(&p).unwrap();
        assert_eq!(r.epoch, 2);
        assert_eq!(r.get(3, true), Some(&m));
        assert_eq!(r.get(0, false).unwrap().width, 4);
        assert!(r.get(3, false).is_none());
        std::fs::remove_file(&p).ok();
    }
}
