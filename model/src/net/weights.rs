//! Building, saving and loading the network's weights (safetensors + a JSON config beside them),
//! and the multiply-accumulate count per configuration.

use super::config::GousmConfig;
use super::model::Gousm;
use super::spec::{ConvSpec, NetSpec};
use crate::error::{ModelError, Result};
use crate::rng::Rng;
use candle_core::{DType, Device, Tensor, Var};
use candle_nn::{VarBuilder, VarMap};
use std::path::{Path, PathBuf};

/// A network with freshly initialised weights, deterministic in `seed`: Kaiming-normal
/// convolution weights (the residual-predicting output convolutions scaled by 0.1), zero biases,
/// unit batch-norm scales, running statistics (0, 1).
pub fn build(cfg: &GousmConfig, seed: u64, device: &Device) -> Result<(Gousm, VarMap)> {
    let vm = VarMap::new();
    let vb = VarBuilder::from_varmap(&vm, DType::F32, device);
    let net = Gousm::new(cfg, vb)?;
    let mut rng = Rng::new(seed);
    for (name, var) in sorted_vars(&vm) {
        let dims = var.dims().to_vec();
        if name.ends_with(".weight") && dims.len() >= 3 {
            let fan_in: usize = dims[1..].iter().product();
            let mut std = (2.0 / fan_in as f64).sqrt() as f32;
            if name.contains("conv_out") || name.starts_with("aggregation.out") {
                std *= 0.1;
            }
            let v: Vec<f32> = (0..var.elem_count()).map(|_| rng.normal() * std).collect();
            var.set(&Tensor::from_vec(v, dims, device)?)?;
        }
    }
    Ok((net, vm))
}

fn sorted_vars(vm: &VarMap) -> Vec<(String, Var)> {
    let data = vm.data().lock().unwrap_or_else(|e| e.into_inner());
    let mut v: Vec<(String, Var)> = data.iter().map(|(k, v)| (k.clone(), v.clone())).collect();
    v.sort_by(|a, b| a.0.cmp(&b.0));
    v
}

/// The variables an optimiser should update (everything except batch-norm running statistics).
pub fn trainable_vars(vm: &VarMap) -> Vec<Var> {
    sorted_vars(vm)
        .into_iter()
        .filter(|(n, _)| !n.ends_with("running_mean") && !n.ends_with("running_var"))
        .map(|(_, v)| v)
        .collect()
}

/// Names and shapes of every tensor of a configuration (from [`NetSpec`]), sorted by name.
pub fn tensor_names(cfg: &GousmConfig) -> Result<Vec<(String, Vec<usize>)>> {
    cfg.validate().map_err(ModelError::Invalid)?;
    let mut v: Vec<_> = NetSpec::new(cfg)
        .layers()
        .into_iter()
        .flat_map(ConvSpec::tensors)
        .collect();
    v.sort();
    Ok(v)
}

fn build_uninit(cfg: &GousmConfig, device: &Device) -> Result<(Gousm, VarMap)> {
    let vm = VarMap::new();
    let vb = VarBuilder::from_varmap(&vm, DType::F32, device);
    let net = Gousm::new(cfg, vb)?;
    Ok((net, vm))
}

/// Where the config of a weights file lives: `W.safetensors` -> `W.json`.
pub fn config_path(weights: &Path) -> PathBuf {
    weights.with_extension("json")
}

/// Writes the weights (safetensors) and the config beside them ([`config_path`]).
pub fn save(path: &Path, vm: &VarMap, cfg: &GousmConfig) -> Result<()> {
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).map_err(|e| ModelError::io(dir, e))?;
    }
    vm.save(path)
        .map_err(|e| ModelError::format(path, format!("cannot write weights: {e}")))?;
    let cp = config_path(path);
    let json = serde_json::to_string_pretty(cfg)
        .map_err(|e| ModelError::Invalid(format!("config not serialisable: {e}")))?;
    std::fs::write(&cp, json).map_err(|e| ModelError::io(&cp, e))?;
    Ok(())
}

/// Reads a config file (JSON, as [`save`] writes it).
pub fn load_config(path: &Path) -> Result<GousmConfig> {
    let s = std::fs::read_to_string(path).map_err(|e| ModelError::io(path, e))?;
    parse_config(&s, path)
}

/// A config from its JSON text (read from `origin`, which errors name).
pub fn parse_config(json: &str, origin: &Path) -> Result<GousmConfig> {
    let cfg: GousmConfig = serde_json::from_str(json)
        .map_err(|e| ModelError::format(origin, format!("not a GOUSM config: {e}")))?;
    cfg.validate().map_err(|e| ModelError::format(origin, e))?;
    Ok(cfg)
}

/// Builds the network for `cfg` and fills it from `path`. Every tensor of the configuration must be
/// in the file with the same shape, and the file must hold nothing else; otherwise the error names
/// the first differences (weights of another preset fail here).
pub fn load_weights(path: &Path, cfg: &GousmConfig, device: &Device) -> Result<(Gousm, VarMap)> {
    if !path.exists() {
        return Err(ModelError::io(
            path,
            std::io::Error::new(std::io::ErrorKind::NotFound, "weights file not found"),
        ));
    }
    let file = candle_core::safetensors::load(path, device)
        .map_err(|e| ModelError::format(path, format!("not a safetensors file: {e}")))?;
    fill_from(&file, path, cfg, device)
}

/// [`load_weights`] from safetensors bytes in memory; `origin` names them in errors.
pub fn load_weights_bytes(
    bytes: &[u8],
    origin: &Path,
    cfg: &GousmConfig,
    device: &Device,
) -> Result<(Gousm, VarMap)> {
    let file = candle_core::safetensors::load_buffer(bytes, device)
        .map_err(|e| ModelError::format(origin, format!("not safetensors data: {e}")))?;
    fill_from(&file, origin, cfg, device)
}

/// Builds the network for `cfg` and sets every variable from `file` (read from `origin`), after
/// checking that names and shapes match exactly.
fn fill_from(
    file: &std::collections::HashMap<String, Tensor>,
    origin: &Path,
    cfg: &GousmConfig,
    device: &Device,
) -> Result<(Gousm, VarMap)> {
    let (net, vm) = build_uninit(cfg, device)?;
    let vars = sorted_vars(&vm);
    let mut problems = Vec::new();
    for (name, var) in &vars {
        match file.get(name) {
            None => problems.push(format!("missing {name}")),
            Some(t) if t.dims() != var.dims() => problems.push(format!(
                "{name} has shape {:?}, the config needs {:?}",
                t.dims(),
                var.dims()
            )),
            Some(_) => {}
        }
    }
    let mut extra: Vec<&String> = file
        .keys()
        .filter(|k| !vars.iter().any(|(n, _)| n == *k))
        .collect();
    extra.sort();
    for k in extra {
        problems.push(format!("unexpected {k}"));
    }
    if !problems.is_empty() {
        let n = problems.len();
        problems.truncate(3);
        return Err(ModelError::format(
            origin,
            format!(
                "weights do not fit the '{}' configuration ({n} differences: {}{})",
                cfg.name,
                problems.join("; "),
                if n > 3 { "; ..." } else { "" }
            ),
        ));
    }
    for (name, var) in &vars {
        let t = &file[name];
        var.set(&t.to_dtype(DType::F32)?)?;
    }
    Ok((net, vm))
}

/// Multiply-accumulates of one forward pass (batch 1) at `h` x `w`, per part.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct MacCount {
    /// Feature extractor, both views.
    pub features: u64,
    /// Group-wise correlation.
    pub cost_volume: u64,
    /// 3D aggregation.
    pub aggregation: u64,
    /// Refinement at 1/4, 1/2, full resolution.
    pub refine: [u64; 3],
}

impl MacCount {
    pub fn total(&self) -> u64 {
        self.features + self.cost_volume + self.aggregation + self.refine.iter().sum::<u64>()
    }
    /// Through the end of stage `s` (0..=3).
    pub fn through_stage(&self, s: usize) -> u64 {
        self.features
            + self.cost_volume
            + self.aggregation
            + self.refine.iter().take(s.min(3)).sum::<u64>()
    }
}

/// MAC count of the convolutions and the correlation of `cfg` at input size `h` x `w` (padded to a
/// multiple of 8 as the forward pass does), from the layers of [`NetSpec`]. Element-wise work
/// (batch norm, activations, resizes) is not counted.
pub fn macs(cfg: &GousmConfig, h: usize, w: usize) -> MacCount {
    let (hp, wp) = (h.div_ceil(8) * 8, w.div_ceil(8) * 8);
    let levels = cfg.levels();
    let spec = NetSpec::new(cfg);
    let sum =
        |layers: Vec<&ConvSpec>| -> u64 { layers.iter().map(|c| c.macs(hp, wp, levels)).sum() };
    let [feat, agg, r1, r2, r3]: [Vec<&ConvSpec>; 5] = spec
        .chains()
        .try_into()
        .unwrap_or_else(|_| unreachable!("five chains: features, aggregation, 3 refinements"));
    MacCount {
        // Both views.
        features: 2 * sum(feat),
        cost_volume: ((hp / 8) * (wp / 8) * levels * cfg.feat_out) as u64,
        aggregation: sum(agg),
        refine: [sum(r1), sum(r2), sum(r3)],
    }
}
