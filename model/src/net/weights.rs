//! Building, saving and loading the network's weights (safetensors + a JSON config beside them),
//! and the multiply-accumulate count per configuration.

use super::config::GousmConfig;
use super::model::Gousm;
use super::spec::{BN_TENSORS, ConvSpec, NetSpec, Norm, Refine, SemiGlobalParams};
use crate::error::{ModelError, Result};
use crate::rng::Rng;
use candle_core::{DType, Device, Tensor, Var};
use candle_nn::{VarBuilder, VarMap};
use std::collections::HashMap;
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
        if let Some(v) = SemiGlobalParams::initial_stored(&name) {
            var.set(&Tensor::from_vec(v, dims, device)?)?;
            continue;
        }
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
    if cfg.semi_global {
        v.extend(SemiGlobalParams::tensors());
    }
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
    fill_from(
        &read_safetensors(path, device)?,
        path,
        cfg,
        Fit::Exact,
        device,
    )
}

fn read_safetensors(path: &Path, device: &Device) -> Result<HashMap<String, Tensor>> {
    if !path.exists() {
        return Err(ModelError::io(
            path,
            std::io::Error::new(std::io::ErrorKind::NotFound, "weights file not found"),
        ));
    }
    candle_core::safetensors::load(path, device)
        .map_err(|e| ModelError::format(path, format!("not a safetensors file: {e}")))
}

fn parse_safetensors(
    bytes: &[u8],
    origin: &Path,
    device: &Device,
) -> Result<HashMap<String, Tensor>> {
    candle_core::safetensors::load_buffer(bytes, device)
        .map_err(|e| ModelError::format(origin, format!("not safetensors data: {e}")))
}

/// [`load_weights`] from safetensors bytes in memory; `origin` names them in errors.
pub fn load_weights_bytes(
    bytes: &[u8],
    origin: &Path,
    cfg: &GousmConfig,
    device: &Device,
) -> Result<(Gousm, VarMap)> {
    let file = parse_safetensors(bytes, origin, device)?;
    fill_from(&file, origin, cfg, Fit::Exact, device)
}

/// Weights of a configuration that [grows into](GousmConfig::grows_into) `cfg`, in the network
/// of `cfg`: every tensor as saved, the input channels `cfg` appends to a refinement stage (its
/// local correlation) and the output channels it appends to a stage's `conv_out` (a convex
/// stage's gate and logits) with zero weights, so that they change nothing until training
/// gives them a use, and the semi-global aggregation, if `cfg` adds it, at its initial values
/// ([`SemiGlobalParams::INITIAL`]). `bytes` (else the file `path`).
pub fn load_weights_grown(
    path: &Path,
    bytes: Option<&[u8]>,
    cfg: &GousmConfig,
    device: &Device,
) -> Result<(Gousm, VarMap)> {
    let file = match bytes {
        Some(b) => parse_safetensors(b, path, device)?,
        None => read_safetensors(path, device)?,
    };
    fill_from(&file, path, cfg, Fit::GrowInputs, device)
}

/// How the saved tensors must fit the configuration's.
#[derive(Clone, Copy, PartialEq, Eq)]
enum Fit {
    /// Same names, same shapes.
    Exact,
    /// Same names, except the semi-global aggregation's, which may be missing (then initial);
    /// a tensor may have fewer input channels (dim 1) or outputs (dim 0) than the
    /// configuration's, the missing ones are zero.
    GrowInputs,
}

/// `saved`, zero-extended along dim 1 to `want` when `fit` allows it and the other dims agree;
/// `None` when it does not fit.
fn fitted(saved: &Tensor, want: &[usize], fit: Fit) -> Result<Option<Tensor>> {
    let have = saved.dims();
    if have == want {
        return Ok(Some(saved.clone()));
    }
    // One dim may grow: the inputs (dim 1: a local correlation appended to a refinement
    // stage's input) or the outputs (dim 0: a convex stage's gate and logits after its residual).
    let grows_along = |dim: usize| {
        fit == Fit::GrowInputs
            && have.len() == want.len()
            && have.len() > dim
            && have[dim] < want[dim]
            && have
                .iter()
                .zip(want)
                .enumerate()
                .all(|(i, (a, b))| i == dim || a == b)
    };
    let Some(dim) = [1, 0].into_iter().find(|&d| grows_along(d)) else {
        return Ok(None);
    };
    let mut zeros = want.to_vec();
    zeros[dim] = want[dim] - have[dim];
    let z = Tensor::zeros(zeros, saved.dtype(), saved.device())?;
    Ok(Some(Tensor::cat(&[saved, &z], dim)?))
}

/// The weight and bias of conv `name` in the tensors of a weights file, with its batch norm
/// (`name.bn.*`) folded in by the running statistics: what the layer computes in eval mode.
pub(crate) fn folded_batch_norm(
    t: &HashMap<String, Tensor>,
    name: &str,
) -> Result<(Tensor, Tensor)> {
    let get = |key: String| -> Result<Tensor> {
        let v = t
            .get(&key)
            .ok_or_else(|| ModelError::Invalid(format!("weights: missing tensor {key}")))?;
        Ok(v.to_dtype(DType::F32)?)
    };
    let bn = |part: &str| get(format!("{name}.bn.{part}"));
    let (w, g, beta) = (get(format!("{name}.weight"))?, bn("weight")?, bn("bias")?);
    let (mean, var) = (bn("running_mean")?, bn("running_var")?);
    Ok(super::layers::fold_batch_norm(
        &w,
        &g,
        &beta,
        &mean,
        &var,
        super::layers::BN_EPS,
    )?)
}

/// `file` with each batch norm that `cfg` replaces by a conv bias ([`Norm::Bias`] where the file
/// has `NAME.bn.*` and no `NAME.bias`) folded into the conv's weight and bias
/// ([`folded_batch_norm`]): the layer then computes what the batch norm computed in eval mode.
fn fold_where_biased(
    file: &HashMap<String, Tensor>,
    cfg: &GousmConfig,
) -> Result<HashMap<String, Tensor>> {
    let mut out = file.clone();
    for spec in NetSpec::new(cfg).layers() {
        let n = &spec.name;
        if spec.norm != Norm::Bias
            || file.contains_key(&format!("{n}.bias"))
            || !file.contains_key(&format!("{n}.bn.weight"))
        {
            continue;
        }
        let (w, b) = folded_batch_norm(file, n)?;
        for part in BN_TENSORS {
            out.remove(&format!("{n}.bn.{part}"));
        }
        out.insert(format!("{n}.weight"), w);
        out.insert(format!("{n}.bias"), b);
    }
    Ok(out)
}

/// Builds the network for `cfg` and sets every variable from `file` (read from `origin`), after
/// checking that names match and shapes fit (`fit`).
fn fill_from(
    file: &HashMap<String, Tensor>,
    origin: &Path,
    cfg: &GousmConfig,
    fit: Fit,
    device: &Device,
) -> Result<(Gousm, VarMap)> {
    let converted;
    let file = if fit == Fit::GrowInputs {
        converted = fold_where_biased(file, cfg)?;
        &converted
    } else {
        file
    };
    let (net, vm) = build_uninit(cfg, device)?;
    let vars = sorted_vars(&vm);
    let mut problems = Vec::new();
    let mut values = Vec::with_capacity(vars.len());
    for (name, var) in &vars {
        match file.get(name) {
            None => match SemiGlobalParams::initial_stored(name) {
                Some(v) if fit == Fit::GrowInputs => {
                    values.push(Tensor::from_vec(v, var.dims(), device)?)
                }
                _ => problems.push(format!("missing {name}")),
            },
            Some(t) => match fitted(t, var.dims(), fit)? {
                Some(v) => values.push(v),
                None => problems.push(format!(
                    "{name} has shape {:?}, the config needs {:?}",
                    t.dims(),
                    var.dims()
                )),
            },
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
    for ((_, var), t) in vars.iter().zip(&values) {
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
    let mut count = MacCount {
        // Both views.
        features: 2 * sum(feat),
        cost_volume: ((hp / 8) * (wp / 8) * levels * cfg.feat_out) as u64,
        aggregation: sum(agg),
        refine: [sum(r1), sum(r2), sum(r3)],
    };
    for (m, r) in count.refine.iter_mut().zip(&spec.refine) {
        *m += local_correlation_macs(cfg, r, hp, wp);
    }
    count
}

/// The local correlation of refinement stage `r` (padded input `hp` x `wp`): per pixel and
/// offset, one product per feature channel (two for the linear sampling's taps, counted as one).
fn local_correlation_macs(cfg: &GousmConfig, r: &Refine<ConvSpec>, hp: usize, wp: usize) -> u64 {
    if r.corr_radius == 0 {
        return 0;
    }
    let f = r.conv_in.factor;
    let channels = r.tap.map_or(3, |t| cfg.feat_channels[t]);
    ((hp / f) * (wp / f) * (2 * r.corr_radius + 1) * channels) as u64
}
