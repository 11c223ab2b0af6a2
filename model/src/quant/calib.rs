//! Calibration data and the file-level quantisation step (f32 weights -> int8 weights beside them).

use std::path::{Path, PathBuf};

use candle_core::{Device, Tensor};

use super::model::QuantGousm;
use crate::error::{ModelError, Result};
use crate::net::{self, GousmConfig, WeightsSource};
use crate::synth::{SynthConfig, render_pair};

/// Seeds of calibration pairs start here; evaluation pairs should use other seeds (held out).
pub const CALIB_SEED: u64 = 0x5EED_CA11;

/// `n` synthetic stereo pairs (left, right as (1, 3, H, W) in [0, 1]) from the synthetic world.
pub fn synthetic_pairs(
    n: usize,
    width: usize,
    height: usize,
    max_disp: f32,
    seed: u64,
) -> Result<Vec<(Tensor, Tensor)>> {
    let cfg = SynthConfig {
        width,
        height,
        max_disp,
        ..SynthConfig::default()
    };
    (0..n)
        .map(|i| {
            let s = render_pair(&cfg, seed.wrapping_add(i as u64));
            Ok((
                net::rgb_to_tensor(&s.left, &Device::Cpu)?,
                net::rgb_to_tensor(&s.right, &Device::Cpu)?,
            ))
        })
        .collect()
}

/// Where the int8 weights of `weights` live: `W.safetensors` -> `W.int8.safetensors`.
pub fn int8_path(weights: &Path) -> PathBuf {
    let stem = weights
        .file_stem()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_default();
    weights.with_file_name(format!("{stem}.int8.safetensors"))
}

/// Quantises a network: calibrates on `n_pairs` synthetic pairs of `width` x `height` (the
/// network's `max_disp` bounds their disparities).
pub fn quantize_net(
    cfg: &GousmConfig,
    vm: &candle_nn::VarMap,
    n_pairs: usize,
    width: usize,
    height: usize,
) -> Result<QuantGousm> {
    let mut q = QuantGousm::from_varmap(cfg, vm)?;
    let pairs = synthetic_pairs(n_pairs, width, height, cfg.max_disp as f32, CALIB_SEED)?;
    q.calibrate(&pairs)?;
    Ok(q)
}

/// Reads f32 weights (`W.safetensors` with `W.json` beside), quantises them (calibration over
/// `n_pairs` synthetic pairs of `width` x `height`) and writes `out` (default
/// [`int8_path`]`(weights)`). Returns the path written.
pub fn quantize_file(
    weights: &Path,
    out: Option<&Path>,
    n_pairs: usize,
    width: usize,
    height: usize,
) -> Result<PathBuf> {
    let cfg_path = net::config_path(weights);
    let cfg = net::load_config(&cfg_path)?;
    let (_, vm) = net::load_weights(weights, &cfg, &Device::Cpu)?;
    if n_pairs == 0 {
        return Err(ModelError::Invalid("calibration pairs: 0".into()));
    }
    let q = quantize_net(&cfg, &vm, n_pairs, width, height)?;
    let out = out
        .map(Path::to_path_buf)
        .unwrap_or_else(|| int8_path(weights));
    q.save(&out)?;
    Ok(out)
}

/// Calibration pairs used when int8 weights must be made on the fly (no `W.int8.safetensors`).
pub const ONLINE_CALIB_PAIRS: usize = 4;

/// The error for int8 weights at `origin` made for another configuration than `cfg`.
fn other_config(origin: &Path, q: &QuantGousm, cfg: &GousmConfig) -> ModelError {
    let why = if q.config().name == cfg.name {
        format!(
            "int8 weights were quantised for another '{}' configuration than the one given \
             (re-quantise them: gousm-train quantize --weights W)",
            cfg.name
        )
    } else {
        format!(
            "int8 weights are for the '{}' configuration, not '{}'",
            q.config().name,
            cfg.name
        )
    };
    ModelError::format(origin, why)
}

/// The network for a precision, for `gousm infer` / the runtime (configuration `cfg`):
/// * `F32`: the weights of `source`;
/// * `Int8`: the embedded quantised default weights for [`WeightsSource::Embedded`]; a quantised
///   file if `source` is one (`*.int8.safetensors`) or has one beside it ([`int8_path`]); otherwise the f32 weights (embedded, from a file or random) quantised now,
///   calibrated on [`ONLINE_CALIB_PAIRS`] synthetic pairs of `calib_size` (width, height): the
///   size the network will run at, so that the activation ranges are those it will see (under a
///   second at 1248x384; deterministic, the pairs come from [`CALIB_SEED`]).
///
/// Returns the network and a one-line description of what was loaded.
pub fn load_net(
    precision: super::Precision,
    source: &WeightsSource,
    cfg: &GousmConfig,
    calib_size: (usize, usize),
) -> Result<(Box<dyn super::StereoNet>, String)> {
    use super::Precision;
    let dev = Device::Cpu;
    let what = source.describe();
    if precision == Precision::F32 {
        let (n, _) = source.load(cfg, &dev)?;
        return Ok((Box::new(n), format!("'{}' f32, {what}", cfg.name)));
    }
    if *source == WeightsSource::Embedded {
        use crate::net::embedded;
        let origin = Path::new(embedded::INT8_ORIGIN);
        let q = QuantGousm::load_bytes(embedded::INT8_SAFETENSORS, origin)?;
        if q.config() != cfg {
            return Err(other_config(origin, &q, cfg));
        }
        return Ok((
            Box::new(q),
            format!(
                "'{}' int8, {what} (calibration shipped with them)",
                cfg.name
            ),
        ));
    }
    if let WeightsSource::File(w) = source {
        let is_int8_file = w.to_string_lossy().ends_with(".int8.safetensors");
        let q_path = if is_int8_file {
            Some(w.to_path_buf())
        } else {
            Some(int8_path(w)).filter(|p| p.exists())
        };
        if let Some(qp) = q_path {
            let q = QuantGousm::load(&qp)?;
            if q.config() != cfg {
                return Err(other_config(&qp, &q, cfg));
            }
            return Ok((
                Box::new(q),
                format!("'{}' int8 from {}", cfg.name, qp.display()),
            ));
        }
    }
    let (_, vm) = source.load(cfg, &dev)?;
    let (n, (cw, ch)) = (ONLINE_CALIB_PAIRS, calib_size);
    let q = quantize_net(cfg, &vm, n, cw, ch)?;
    Ok((
        Box::new(q),
        format!(
            "'{}' int8, {what} quantised now ({n} synthetic {cw}x{ch} calibration pairs)",
            cfg.name
        ),
    ))
}
