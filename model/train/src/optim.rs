//! Optimisers with checkpointable state: RMSProp (the paper's choice, Sec 5.2: initial learning
//! rate 0.001, exponentially decaying) and AdamW (an option). candle's own AdamW keeps its state
//! private and candle has no RMSProp, hence these.
//!
//! * RMSProp follows TensorFlow 1's `RMSPropOptimizer` (the paper's implementation is TensorFlow):
//!   `ms <- rho ms + (1 - rho) g^2`, `mom <- mu mom + lr g / sqrt(ms + eps)`, `theta <- theta - mom`,
//!   with `ms` initialised to `rms_init` (TF: 1.0) so the first steps are not `~3 lr` jumps.
//!   Defaults `rho = 0.9`, `mu = 0`, `eps = 1e-10` (TF's).
//! * AdamW: decoupled weight decay, bias-corrected moments (Loshchilov & Hutter).
//! * Learning rate `lr0 * decay_rate ^ (step / decay_steps)` (TF `exponential_decay`, not staircase).
//! * Optional clipping of the global gradient norm (`clip_grad_norm > 0`).
//! * State is saved as safetensors: `optim.step` (i64) and one tensor per variable and slot
//!   (`rmsprop.ms.<var>`, `rmsprop.mom.<var>`, `adamw.m.<var>`, `adamw.v.<var>`).

use std::collections::HashMap;
use std::path::Path;

use candle_core::{DType, Tensor, Var, backprop::GradStore};
use candle_nn::VarMap;
use serde::{Deserialize, Serialize};

use gousm_model::error::{ModelError, Result};

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum OptimizerKind {
    #[default]
    Rmsprop,
    Adamw,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct OptimConfig {
    pub kind: OptimizerKind,
    /// Initial learning rate (paper 0.001).
    pub lr: f64,
    /// Learning rate factor per `decay_steps` optimiser steps.
    pub decay_rate: f64,
    pub decay_steps: u64,
    /// RMSProp decay of the squared-gradient average.
    pub rho: f64,
    /// RMSProp momentum.
    pub momentum: f64,
    /// RMSProp: added inside the square root; AdamW: added to the root.
    pub eps: f64,
    /// Initial value of the RMSProp squared-gradient average (TensorFlow 1: 1.0).
    pub rms_init: f64,
    pub beta1: f64,
    pub beta2: f64,
    /// AdamW decoupled weight decay.
    pub weight_decay: f64,
    /// Clip the global gradient norm to this value; 0 = off.
    pub clip_grad_norm: f64,
    /// Variables whose name starts with one of these prefixes are not trained, for example
    /// `["feature.", "aggregation."]` to adapt only the refinement stages to new images while
    /// the matching learned before stays as it is. Gradients still flow through them. Every
    /// prefix must name at least one variable (a typo is an error, not a silent no-op).
    pub freeze: Vec<String>,
}

impl Default for OptimConfig {
    fn default() -> Self {
        Self {
            kind: OptimizerKind::Rmsprop,
            lr: 1e-3,
            decay_rate: 0.5,
            decay_steps: 20_000,
            rho: 0.9,
            momentum: 0.0,
            eps: 1e-10,
            rms_init: 1.0,
            beta1: 0.9,
            beta2: 0.999,
            weight_decay: 0.0,
            clip_grad_norm: 0.0,
            freeze: Vec::new(),
        }
    }
}

impl OptimConfig {
    pub fn validate(&self) -> Result<()> {
        let ok = self.lr > 0.0
            && self.lr.is_finite()
            && self.decay_rate > 0.0
            && self.decay_steps > 0
            && (0.0..1.0).contains(&self.rho)
            && (0.0..1.0).contains(&self.momentum)
            && self.eps >= 0.0
            && (0.0..1.0).contains(&self.beta1)
            && (0.0..1.0).contains(&self.beta2)
            && self.weight_decay >= 0.0
            && self.clip_grad_norm >= 0.0;
        if ok {
            Ok(())
        } else {
            Err(ModelError::Invalid(format!(
                "optimiser settings out of range: {self:?}"
            )))
        }
    }
}

/// One optimiser over the trainable variables of a `VarMap` (sorted by name).
pub struct Optimizer {
    pub cfg: OptimConfig,
    step: u64,
    vars: Vec<(String, Var)>,
    /// Two slots per variable: RMSProp (ms, mom) or AdamW (m, v).
    slots: Vec<[Tensor; 2]>,
}

impl Optimizer {
    /// Every variable whose name does not end in `running_mean` / `running_var` (BatchNorm
    /// statistics live in the VarMap but are not trained by gradients) and does not start with
    /// a prefix of `cfg.freeze`.
    pub fn new(cfg: OptimConfig, varmap: &VarMap) -> Result<Self> {
        let map = varmap
            .data()
            .lock()
            .map_err(|_| ModelError::Invalid("poisoned VarMap lock".into()))?;
        let mut vars: Vec<(String, Var)> = map
            .iter()
            .filter(|(n, v)| {
                !n.ends_with("running_mean") && !n.ends_with("running_var") && v.dtype().is_float()
            })
            .map(|(n, v)| (n.clone(), v.clone()))
            .collect();
        drop(map);
        vars.sort_by(|a, b| a.0.cmp(&b.0));
        let vars = unfrozen(vars, &cfg.freeze)?;
        Self::from_vars(cfg, vars)
    }

    pub fn from_vars(cfg: OptimConfig, vars: Vec<(String, Var)>) -> Result<Self> {
        cfg.validate()?;
        let mut slots = Vec::with_capacity(vars.len());
        for (_, v) in &vars {
            let t = v.as_tensor();
            let first = match cfg.kind {
                OptimizerKind::Rmsprop => t.ones_like()?.affine(cfg.rms_init, 0.0)?,
                OptimizerKind::Adamw => t.zeros_like()?,
            };
            slots.push([first, t.zeros_like()?]);
        }
        Ok(Self {
            cfg,
            step: 0,
            vars,
            slots,
        })
    }

    pub fn step_count(&self) -> u64 {
        self.step
    }

    /// Learning rate of the next step.
    pub fn learning_rate(&self) -> f64 {
        self.cfg.lr
            * self
                .cfg
                .decay_rate
                .powf(self.step as f64 / self.cfg.decay_steps as f64)
    }

    /// Global L2 norm of the gradients of the optimised variables (missing = 0).
    pub fn grad_norm(&self, grads: &GradStore) -> Result<f64> {
        let mut s = 0f64;
        for (_, v) in &self.vars {
            if let Some(g) = grads.get(v.as_tensor()) {
                s += g
                    .sqr()?
                    .sum_all()?
                    .to_dtype(DType::F64)?
                    .to_scalar::<f64>()?;
            }
        }
        Ok(s.sqrt())
    }

    /// One update. Variables without a gradient are left alone (their slots too).
    /// Returns the gradient norm before clipping.
    pub fn step(&mut self, grads: &GradStore) -> Result<f64> {
        let norm = self.grad_norm(grads)?;
        if !norm.is_finite() {
            return Err(ModelError::Invalid(format!(
                "non-finite gradient norm {norm} at optimiser step {}",
                self.step
            )));
        }
        let scale = if self.cfg.clip_grad_norm > 0.0 && norm > self.cfg.clip_grad_norm {
            self.cfg.clip_grad_norm / norm
        } else {
            1.0
        };
        let lr = self.learning_rate();
        let c = &self.cfg;
        let t = (self.step + 1) as i32;
        for ((_, var), slot) in self.vars.iter().zip(self.slots.iter_mut()) {
            let Some(g) = grads.get(var.as_tensor()) else {
                continue;
            };
            let g = if scale != 1.0 {
                g.affine(scale, 0.0)?
            } else {
                g.clone()
            };
            let theta = var.as_tensor();
            match c.kind {
                OptimizerKind::Rmsprop => {
                    let ms = (slot[0].affine(c.rho, 0.0)? + g.sqr()?.affine(1.0 - c.rho, 0.0)?)?;
                    let upd = g.div(&ms.affine(1.0, c.eps)?.sqrt()?)?.affine(lr, 0.0)?;
                    let mom = if c.momentum > 0.0 {
                        (slot[1].affine(c.momentum, 0.0)? + upd)?
                    } else {
                        upd
                    };
                    var.set(&theta.sub(&mom)?)?;
                    *slot = [ms, mom];
                }
                OptimizerKind::Adamw => {
                    let m = (slot[0].affine(c.beta1, 0.0)? + g.affine(1.0 - c.beta1, 0.0)?)?;
                    let v =
                        (slot[1].affine(c.beta2, 0.0)? + g.sqr()?.affine(1.0 - c.beta2, 0.0)?)?;
                    let mhat = m.affine(1.0 / (1.0 - c.beta1.powi(t)), 0.0)?;
                    let vhat = v.affine(1.0 / (1.0 - c.beta2.powi(t)), 0.0)?;
                    let upd = mhat.div(&vhat.sqrt()?.affine(1.0, c.eps)?)?;
                    let decayed = theta.affine(1.0 - lr * c.weight_decay, 0.0)?;
                    var.set(&decayed.sub(&upd.affine(lr, 0.0)?)?)?;
                    *slot = [m, v];
                }
            }
        }
        self.step += 1;
        Ok(norm)
    }

    fn slot_names(&self) -> [&'static str; 2] {
        match self.cfg.kind {
            OptimizerKind::Rmsprop => ["rmsprop.ms.", "rmsprop.mom."],
            OptimizerKind::Adamw => ["adamw.m.", "adamw.v."],
        }
    }

    /// All state as named tensors (for a checkpoint).
    pub fn state_tensors(&self) -> Result<HashMap<String, Tensor>> {
        let mut out = HashMap::new();
        let dev = self
            .vars
            .first()
            .map(|(_, v)| v.device().clone())
            .unwrap_or(candle_core::Device::Cpu);
        out.insert(
            "optim.step".to_string(),
            Tensor::new(&[self.step as i64], &dev)?,
        );
        let names = self.slot_names();
        for ((n, _), slot) in self.vars.iter().zip(&self.slots) {
            for (prefix, t) in names.iter().zip(slot) {
                out.insert(format!("{prefix}{n}"), t.clone());
            }
        }
        Ok(out)
    }

    /// Restores state written by [`Optimizer::save`] / [`Optimizer::state_tensors`].
    pub fn load_state(&mut self, state: &HashMap<String, Tensor>, origin: &Path) -> Result<()> {
        let step = state
            .get("optim.step")
            .ok_or_else(|| ModelError::format(origin, "no optim.step tensor"))?
            .to_vec1::<i64>()?;
        let names = self.slot_names();
        let mut slots = Vec::with_capacity(self.slots.len());
        for ((n, v), _) in self.vars.iter().zip(&self.slots) {
            let mut two = Vec::with_capacity(2);
            for prefix in names {
                let key = format!("{prefix}{n}");
                let t = state.get(&key).ok_or_else(|| {
                    ModelError::format(
                        origin,
                        format!("no {key} (optimiser kind or network changed?)"),
                    )
                })?;
                if t.dims() != v.dims() {
                    return Err(ModelError::format(
                        origin,
                        format!(
                            "{key} has shape {:?}, variable has {:?}",
                            t.dims(),
                            v.dims()
                        ),
                    ));
                }
                two.push(t.to_device(v.device())?.to_dtype(v.dtype())?);
            }
            let b = two.pop().unwrap_or_else(|| unreachable!());
            let a = two.pop().unwrap_or_else(|| unreachable!());
            slots.push([a, b]);
        }
        self.slots = slots;
        self.step = step.first().copied().unwrap_or(0).max(0) as u64;
        Ok(())
    }

    pub fn save(&self, path: &Path) -> Result<()> {
        candle_core::safetensors::save(&self.state_tensors()?, path)?;
        Ok(())
    }

    pub fn load(&mut self, path: &Path) -> Result<()> {
        let dev = self
            .vars
            .first()
            .map(|(_, v)| v.device().clone())
            .unwrap_or(candle_core::Device::Cpu);
        let state = candle_core::safetensors::load(path, &dev)?;
        self.load_state(&state, path)
    }
}

/// `vars` without those whose name starts with a prefix of `freeze`; an error when a prefix
/// names no variable or nothing is left to train.
fn unfrozen(vars: Vec<(String, Var)>, freeze: &[String]) -> Result<Vec<(String, Var)>> {
    if let Some(p) = freeze
        .iter()
        .find(|p| !vars.iter().any(|(n, _)| n.starts_with(p.as_str())))
    {
        return Err(ModelError::Invalid(format!(
            "optim.freeze: no variable of the network starts with \"{p}\""
        )));
    }
    let left: Vec<_> = vars
        .into_iter()
        .filter(|(n, _)| !freeze.iter().any(|p| n.starts_with(p.as_str())))
        .collect();
    if left.is_empty() {
        return Err(ModelError::Invalid(
            "optim.freeze: every variable is frozen, nothing to train".into(),
        ));
    }
    Ok(left)
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    fn quad_setup(kind: OptimizerKind) -> (Optimizer, Var) {
        let v = Var::new(&[1.0f32, -2.0], &Device::Cpu).unwrap();
        let cfg = OptimConfig {
            kind,
            lr: 0.1,
            decay_rate: 0.5,
            decay_steps: 2,
            weight_decay: 0.1,
            ..Default::default()
        };
        (
            Optimizer::from_vars(cfg, vec![("w".into(), v.clone())]).unwrap(),
            v,
        )
    }

    /// loss = sum(w^2 * [1, 3]) -> grad = [2 w0, 6 w1]
    fn grads(v: &Var) -> GradStore {
        let c = Tensor::new(&[1.0f32, 3.0], &Device::Cpu).unwrap();
        v.as_tensor()
            .sqr()
            .unwrap()
            .mul(&c)
            .unwrap()
            .sum_all()
            .unwrap()
            .backward()
            .unwrap()
    }

    #[test]
    fn rmsprop_matches_hand_computation() {
        let (mut opt, v) = quad_setup(OptimizerKind::Rmsprop);
        // step 1: g = [2, -12]; ms = 0.9*1 + 0.1*g^2 = [1.3, 15.3]; lr = 0.1
        opt.step(&grads(&v)).unwrap();
        let w = v.as_tensor().to_vec1::<f32>().unwrap();
        let e0 = 1.0 - 0.1 * 2.0 / (1.3f64 + 1e-10).sqrt();
        let e1 = -2.0 + 0.1 * 12.0 / (15.3f64 + 1e-10).sqrt();
        assert!(
            (w[0] as f64 - e0).abs() < 1e-6 && (w[1] as f64 - e1).abs() < 1e-6,
            "{w:?}"
        );
        // step 2: lr = 0.1 * 0.5^(1/2)
        assert!((opt.learning_rate() - 0.1 * 0.5f64.sqrt()).abs() < 1e-12);
        let g = [2.0 * e0, 6.0 * e1];
        let ms = [
            0.9 * 1.3 + 0.1 * g[0] * g[0],
            0.9 * 15.3 + 0.1 * g[1] * g[1],
        ];
        let lr = 0.1 * 0.5f64.sqrt();
        opt.step(&grads(&v)).unwrap();
        let w = v.as_tensor().to_vec1::<f32>().unwrap();
        let e0b = e0 - lr * g[0] / ms[0].sqrt();
        let e1b = e1 - lr * g[1] / ms[1].sqrt();
        assert!(
            (w[0] as f64 - e0b).abs() < 1e-5 && (w[1] as f64 - e1b).abs() < 1e-5,
            "{w:?}"
        );
        assert_eq!(opt.step_count(), 2);
    }

    #[test]
    fn adamw_matches_hand_computation() {
        let (mut opt, v) = quad_setup(OptimizerKind::Adamw);
        opt.step(&grads(&v)).unwrap();
        // t = 1: mhat = g, vhat = g^2 -> update = g/|g| (+eps); decay 1 - 0.1*0.1
        let w = v.as_tensor().to_vec1::<f32>().unwrap();
        let e0 = 1.0 * (1.0 - 0.01) - 0.1 * 1.0;
        let e1 = -2.0 * (1.0 - 0.01) + 0.1 * 1.0;
        assert!(
            (w[0] as f64 - e0).abs() < 1e-5 && (w[1] as f64 - e1).abs() < 1e-5,
            "{w:?}"
        );
        // t = 2 by hand
        let g = [2.0 * e0, 6.0 * e1];
        let lr = 0.1 * 0.5f64.sqrt();
        let mut exp = [0.0; 2];
        let g1 = [2.0, -12.0];
        let prev = [e0, e1];
        for i in 0..2 {
            let m = 0.9 * (0.1 * g1[i]) + 0.1 * g[i];
            let vv = 0.999 * (0.001 * g1[i] * g1[i]) + 0.001 * g[i] * g[i];
            let mh = m / (1.0 - 0.81);
            let vh = vv / (1.0 - 0.999f64.powi(2));
            exp[i] = prev[i] * (1.0 - lr * 0.1) - lr * mh / (vh.sqrt() + 1e-10);
        }
        opt.step(&grads(&v)).unwrap();
        let w = v.as_tensor().to_vec1::<f32>().unwrap();
        assert!((w[0] as f64 - exp[0]).abs() < 1e-5 && (w[1] as f64 - exp[1]).abs() < 1e-5);
    }

    #[test]
    fn frozen_variables_are_not_trained() {
        let vm = VarMap::new();
        let dev = Device::Cpu;
        let vb = candle_nn::VarBuilder::from_varmap(&vm, DType::F32, &dev);
        let a = vb
            .get_with_hints(2, "feature.w", candle_nn::Init::Const(1.0))
            .unwrap();
        let b = vb
            .get_with_hints(2, "refine1.w", candle_nn::Init::Const(1.0))
            .unwrap();
        let cfg = |freeze: &[&str]| OptimConfig {
            freeze: freeze.iter().map(|s| s.to_string()).collect(),
            ..Default::default()
        };
        let mut opt = Optimizer::new(cfg(&["feature."]), &vm).unwrap();
        let loss =
            (a.sqr().unwrap().sum_all().unwrap() + b.sqr().unwrap().sum_all().unwrap()).unwrap();
        opt.step(&loss.backward().unwrap()).unwrap();
        assert_eq!(a.to_vec1::<f32>().unwrap(), [1.0, 1.0]);
        assert!(b.to_vec1::<f32>().unwrap().iter().all(|&x| x < 1.0));
        let err = |f: &[&str]| Optimizer::new(cfg(f), &vm).err().unwrap().to_string();
        assert!(err(&["featrue."]).contains("no variable of the network starts with \"featrue.\""));
        assert!(err(&["feature.", "refine"]).contains("nothing to train"));
    }

    #[test]
    fn state_round_trip_continues_identically() {
        for kind in [OptimizerKind::Rmsprop, OptimizerKind::Adamw] {
            let (mut a, va) = quad_setup(kind);
            a.step(&grads(&va)).unwrap();
            let dir =
                std::env::temp_dir().join(format!("gousm-optim-{}-{kind:?}", std::process::id()));
            std::fs::create_dir_all(&dir).unwrap();
            let p = dir.join("opt.safetensors");
            a.save(&p).unwrap();
            let (mut b, vb) = quad_setup(kind);
            vb.set(va.as_tensor()).unwrap();
            b.load(&p).unwrap();
            assert_eq!(b.step_count(), 1);
            a.step(&grads(&va)).unwrap();
            b.step(&grads(&vb)).unwrap();
            assert_eq!(
                va.as_tensor().to_vec1::<f32>().unwrap(),
                vb.as_tensor().to_vec1::<f32>().unwrap()
            );
            // the other kind's state is rejected with a message naming the file
            let other = if kind == OptimizerKind::Rmsprop {
                OptimizerKind::Adamw
            } else {
                OptimizerKind::Rmsprop
            };
            let (mut c, _) = quad_setup(other);
            let err = c.load(&p).unwrap_err().to_string();
            assert!(err.contains("opt.safetensors"), "{err}");
            std::fs::remove_dir_all(&dir).ok();
        }
    }

    #[test]
    fn clipping_limits_the_step() {
        let v = Var::new(&[100.0f32], &Device::Cpu).unwrap();
        let cfg = OptimConfig {
            kind: OptimizerKind::Rmsprop,
            lr: 0.1,
            clip_grad_norm: 1.0,
            rms_init: 1.0,
            rho: 0.0,
            ..Default::default()
        };
        let mut o = Optimizer::from_vars(cfg, vec![("w".into(), v.clone())]).unwrap();
        let g = v
            .as_tensor()
            .sqr()
            .unwrap()
            .sum_all()
            .unwrap()
            .backward()
            .unwrap();
        let n = o.step(&g).unwrap();
        assert!((n - 200.0).abs() < 1e-3);
        // clipped g = 1, rho 0 -> ms = 1 -> step 0.1
        let w = v.as_tensor().to_vec1::<f32>().unwrap()[0];
        assert!((w - 99.9).abs() < 1e-4, "{w}");
    }
}
