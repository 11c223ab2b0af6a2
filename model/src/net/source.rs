//! Where a network's weights come from: the trained default weights compiled into the binary,
//! a file written by `gousm-train`, or a seed for random (untrained) weights.
//!
//! The default weights are embedded with `include_bytes!` so that `gousm infer`, `gousm run`
//! and `gousm demo` work from the binary alone (no download, no path into the source tree).
//! They cost 0.2 MB of binary size; how they were trained is in `model/weights/README.md`.

use std::path::{Path, PathBuf};

use candle_core::Device;
use candle_nn::VarMap;

use super::config::GousmConfig;
use super::model::Gousm;
use super::weights::{
    build, config_path, load_config, load_weights, load_weights_bytes, load_weights_grown,
};
use crate::error::Result;

/// The trained default weights (the `wide-sgm` network with refinement stages without batch norm,
/// file stem `wide-convex6`: long supervised pretraining on the synthetic world's exact ground
/// truth, then GOAT with proxy labels on 23 real pairs (the flipped pairs labelled too) and a
/// world with rooms, the first stage's soft-argmax over a window of 3 levels (trained with it),
/// convex upsampling in the first two refinement stages, batch norm by each frame's own
/// statistics in the feature extractor and the aggregation) and their configuration.
pub mod embedded {
    use super::*;

    /// The file stem of the default weights in `model/weights/` (`STEM.safetensors`,
    /// `STEM.json`, `STEM.int8.safetensors`).
    pub const FILE_STEM: &str = "wide-convex6";
    /// `model/weights/wide-convex6.safetensors` as it was when this binary was built.
    pub const SAFETENSORS: &[u8] = include_bytes!("../../weights/wide-convex6.safetensors");
    /// `model/weights/wide-convex6.json`: the configuration the default weights were trained with.
    pub const CONFIG_JSON: &str = include_str!("../../weights/wide-convex6.json");
    /// How errors and logs name the embedded weights.
    pub const ORIGIN: &str = "<embedded default weights model/weights/wide-convex6.safetensors>";
    /// `model/weights/wide-convex6.int8.safetensors`: the same weights quantised, with the
    /// calibrated activation ranges (`gousm-train quantize`), so int8 needs no calibration at
    /// start-up.
    pub const INT8_SAFETENSORS: &[u8] =
        include_bytes!("../../weights/wide-convex6.int8.safetensors");
    /// How errors and logs name the embedded int8 weights.
    pub const INT8_ORIGIN: &str =
        "<embedded default weights model/weights/wide-convex6.int8.safetensors>";

    /// The configuration of the default weights.
    pub fn config() -> Result<GousmConfig> {
        super::super::weights::parse_config(CONFIG_JSON, Path::new(ORIGIN))
    }
}

/// Where a network's weights come from.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum WeightsSource {
    /// The project's trained default weights, compiled into the binary ([`embedded`]).
    Embedded,
    /// Weights written by `gousm-train` (safetensors, its config `W.json` beside it).
    File(PathBuf),
    /// Random, untrained weights, deterministic in the seed (timing and plumbing only).
    Random(u64),
}

impl WeightsSource {
    /// The configuration the weights were saved with: the embedded one, the `W.json` beside a
    /// file when it exists, none for random weights or a file without one.
    pub fn saved_config(&self) -> Result<Option<GousmConfig>> {
        match self {
            Self::Embedded => embedded::config().map(Some),
            Self::File(w) => {
                let cp = config_path(w);
                if cp.exists() {
                    load_config(&cp).map(Some)
                } else {
                    Ok(None)
                }
            }
            Self::Random(_) => Ok(None),
        }
    }

    /// Builds the network of `cfg` with these weights (errors name the file and the mismatch).
    pub fn load(&self, cfg: &GousmConfig, device: &Device) -> Result<(Gousm, VarMap)> {
        match self {
            Self::Embedded => load_weights_bytes(
                embedded::SAFETENSORS,
                Path::new(embedded::ORIGIN),
                cfg,
                device,
            ),
            Self::File(w) => load_weights(w, cfg, device),
            Self::Random(seed) => build(cfg, *seed, device),
        }
    }

    /// Builds the network of `cfg` from weights of a configuration that grows into it
    /// ([`GousmConfig::grows_into`]; the new input channels start at zero, see
    /// [`load_weights_grown`]).
    pub fn load_grown(&self, cfg: &GousmConfig, device: &Device) -> Result<(Gousm, VarMap)> {
        match self {
            Self::Embedded => load_weights_grown(
                Path::new(embedded::ORIGIN),
                Some(embedded::SAFETENSORS),
                cfg,
                device,
            ),
            Self::File(w) => load_weights_grown(w, None, cfg, device),
            Self::Random(seed) => build(cfg, *seed, device),
        }
    }

    /// Whether these are trained weights (the output is depth, not noise).
    pub fn is_trained(&self) -> bool {
        !matches!(self, Self::Random(_))
    }

    /// One line for logs: "embedded default weights", "weights W", "RANDOM weights (seed s)".
    pub fn describe(&self) -> String {
        match self {
            Self::Embedded => "the embedded default weights".into(),
            Self::File(w) => format!("weights {}", w.display()),
            Self::Random(seed) => format!("RANDOM untrained weights (seed {seed})"),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn embedded_weights_load_into_their_config() {
        let cfg = WeightsSource::Embedded.saved_config().unwrap().unwrap();
        let (_net, vm) = WeightsSource::Embedded.load(&cfg, &Device::Cpu).unwrap();
        // Byte-for-byte the committed file: same tensors as loading it from disk.
        let disk = Path::new(env!("CARGO_MANIFEST_DIR"))
            .join(format!("weights/{}.safetensors", embedded::FILE_STEM));
        let (_n2, vm2) = WeightsSource::File(disk).load(&cfg, &Device::Cpu).unwrap();
        let (a, b) = (vm.data().lock().unwrap(), vm2.data().lock().unwrap());
        assert_eq!(a.len(), b.len());
        for (name, v) in a.iter() {
            let diff = (v.as_tensor() - b[name].as_tensor())
                .unwrap()
                .abs()
                .unwrap()
                .max_all()
                .unwrap()
                .to_scalar::<f32>()
                .unwrap();
            assert_eq!(diff, 0.0, "{name}");
        }
    }

    #[test]
    fn embedded_weights_reject_another_configuration() {
        let mut cfg = embedded::config().unwrap();
        cfg.feat_out += 4;
        cfg.groups = 1;
        let err = WeightsSource::Embedded
            .load(&cfg, &Device::Cpu)
            .err()
            .unwrap()
            .to_string();
        assert!(
            err.contains("embedded default weights") && err.contains("do not fit"),
            "{err}"
        );
    }
}
