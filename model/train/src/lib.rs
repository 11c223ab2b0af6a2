//! gousm-train: offline training of the GOUSM network. GOAT (paper Alg 1) with the unsupervised losses of Sec 4.3 ([`crate::loss`]), the
//! combined supervised + GOAT mode of Sec 5.5, validation with the Sec 5.1 metrics, atomic
//! checkpoints, and the Table 6 ablation ([`ablation`]).
//!
//! * [`optim`]: RMSProp (paper) / AdamW with savable state and exponential learning-rate decay.
//! * [`goat`]: the per-epoch occlusion masks and the per-iteration comparison.
//! * [`data`]: datasets, stereo-safe augmentation, crops.
//! * [`Trainer`]: the loop. Deterministic by seed: the network initialisation, the sample order of
//!   epoch `e` and the augmentation of step `s` derive from `seed` alone, so a resumed run repeats
//!   the same steps (up to floating-point reduction order on other machines).
//! * Checkpoints (`<out>/checkpoint/`: `weights.safetensors` + `weights.json`, `optim.safetensors`,
//!   `masks.safetensors`, `state.json`) are written to a temporary folder and renamed into place,
//!   so a kill during a save leaves the previous checkpoint (or `checkpoint.old`) intact.
//! * Non-finite loss or gradient stops training with an `Invalid` error naming the epoch, step and
//!   sample, without overwriting the last good checkpoint.
//!
//! Schedule: `supervised_epochs` epochs of supervised pretraining on the samples with ground truth
//! (synthetic scenes: exact disparity), then GOAT epochs (Alg 1) with the unsupervised loss, plus
//! the supervised term where ground truth exists when `supervised` is set (the combined mode of
//! Sec 5.5). The GOAT masks of the first GOAT epoch come from the pretrained model. `init` starts
//! from existing weights instead of a random network (fine-tuning, self-adaptation).
//!
//! Departures: the paper trains 20 epochs on 30k KITTI raw pairs at batch 1, unsupervised from
//! scratch; the default recipe here is sized to the 2-core machine (see `model/weights/README.md`)
//! and pretrains on synthetic ground truth first (the paper's own combined mode, Sec 5.5 / Table 8,
//! shows ground truth helps where it exists; from scratch the photometric loss alone was far from
//! converged after 6,000 steps); epoch 1 of the per-iteration mode also trains on all pixels
//! (warm-up, as GOAT).

pub mod ablation;
pub mod data;
pub mod goat;
pub mod loss;
pub mod optim;
pub mod regions;

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

/// The candle device type of [`predict`] / [`validate`], re-exported for callers without candle.
pub use candle_core::Device;
use candle_core::{DType, Tensor};
use candle_nn::VarMap;
use serde::{Deserialize, Serialize};

use crate::loss::{LossConfig, LossParts, UnsupervisedLoss};
use data::{AugmentConfig, Dataset, crop_plane, flip_pair};
use goat::{MaskMode, MaskStore};
use gousm_model::error::{ModelError, Result};
use gousm_model::goapp::Goapp;
use gousm_model::metrics::{Evaluator, Report};
use gousm_model::net::{self, Gousm, GousmConfig, rgb_to_tensor};
use gousm_model::occlusion::{OcclusionParams, occlusion_mask};
use gousm_model::ops::stage_to_full;
use gousm_model::plane::{DisparityMap, Mask};
use gousm_model::quant::StereoNet;
use gousm_model::rng::Rng;
use gousm_model::synth::SynthConfig;
use optim::{OptimConfig, Optimizer};

/// Data section of the training config.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct DataConfig {
    /// `"synthetic"` or a folder (KITTI training / raw drive / left+right pairs).
    pub train: String,
    /// `"synthetic"` (held-out scenes), a folder, or `""` for no validation.
    pub val: String,
    /// Scenes of the synthetic training set (fixed, so GOAT can keep one mask per scene).
    pub synth_train: usize,
    pub synth_val: usize,
    /// Seed offset of the validation scenes (disjoint from the training scenes' seeds).
    pub synth_val_seed: u64,
    pub synth: SynthConfig,
    /// Vary focal length and baseline per synthetic scene (see [`data::Source`]).
    pub synth_vary_camera: bool,
    /// Validate on at most this many samples (0 = all).
    pub val_max: usize,
    /// Keep decoded samples in memory.
    pub cache: bool,
    /// Synthetic scenes at several image sizes: scene `i` is rendered at `synth_rigs[i % n]`
    /// (`[width, height]`), the focal length scaled with the width, so the disparities of every
    /// rig the runtime serves are seen. Empty = `synth` alone.
    pub synth_rigs: Vec<[usize; 2]>,
    /// Folders of further training pairs (usually real, unlabelled: GOAT trains on them with the
    /// unsupervised loss; supervised pretraining skips samples without ground truth).
    pub extra_train: Vec<String>,
    /// How often each `extra_train` sample appears per pass (a dozen real pairs among a thousand
    /// synthetic scenes would otherwise be seen once an epoch).
    pub extra_repeat: usize,
    /// Each `extra_train` folder is added once per factor, its pairs resized by it as they load
    /// (views, ground truth, proxy labels: [`data::Dataset::scaled`]), each `extra_repeat`
    /// times: real pairs at the disparities of larger (or smaller) images. `[1.0]`: as they are.
    pub extra_scales: Vec<f32>,
    /// Give the pairs of folders (`train`, `extra_train`, `val`) that have no ground truth proxy
    /// labels: the classical matcher's left-right-checked disparities over `synth.max_disp`
    /// levels ([`data::Dataset::with_proxy_labels`]), which the supervised term then trains on.
    pub proxy_labels: bool,
    /// What of the classical matcher's disparities become proxy labels.
    pub proxy_filter: gousm_model::classical::ProxyFilter,
    /// Also give the swap-and-mirror flipped pairs proxy labels (the classical matcher on the
    /// flipped pair), so that a flipped real sample keeps its supervised term; without it a
    /// flip (`augment.flip`, half the samples) drops the sample's labels.
    pub proxy_labels_flipped: bool,
}

impl Default for DataConfig {
    fn default() -> Self {
        Self {
            train: "synthetic".into(),
            val: "synthetic".into(),
            synth_train: 200,
            synth_val: 16,
            synth_val_seed: 1_000_000,
            synth: SynthConfig::default(),
            synth_vary_camera: true,
            val_max: 0,
            cache: true,
            synth_rigs: Vec::new(),
            extra_train: Vec::new(),
            extra_repeat: 1,
            extra_scales: vec![1.0],
            proxy_labels: false,
            proxy_filter: Default::default(),
            proxy_labels_flipped: false,
        }
    }
}

/// The whole training recipe (TOML; every field optional).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TrainConfig {
    pub seed: u64,
    /// Network preset (`edge`, `paper`, `tiny`) unless `net` is given.
    pub preset: String,
    pub net: Option<GousmConfig>,
    pub epochs: usize,
    /// Optimiser steps per epoch; 0 = one pass over the training set.
    pub steps_per_epoch: usize,
    pub batch: usize,
    /// Random crop `[width, height]`; `[0, 0]` = whole images.
    pub crop: [usize; 2],
    /// Last anytime stage that is run and supervised (3 = full resolution).
    pub last_stage: usize,
    pub mask_mode: MaskMode,
    /// Combined mode (Sec 5.5): add the supervised L1 where GT exists.
    pub supervised: bool,
    /// Epochs of supervised pretraining (no photometric loss, no flips, only samples with GT)
    /// before the GOAT epochs; counted in `epochs`.
    pub supervised_epochs: usize,
    /// Start from these weights (safetensors with their JSON beside, or `"default"` for the
    /// embedded default weights) instead of a random network.
    pub init: Option<String>,
    /// Write a checkpoint every this many steps as well as after every epoch (0 = per epoch).
    pub checkpoint_every: usize,
    /// GOAPP neighbours for the "+GOAPP" validation figures.
    pub goapp_neighbours: usize,
    /// Stop after this many seconds of training (0 = no limit), checkpointing first.
    pub time_limit_s: u64,
    pub data: DataConfig,
    pub augment: AugmentConfig,
    pub loss: LossConfig,
    pub optim: OptimConfig,
}

impl Default for TrainConfig {
    fn default() -> Self {
        Self {
            seed: 1,
            preset: "edge".into(),
            net: None,
            epochs: 10,
            steps_per_epoch: 0,
            batch: 1,
            crop: [512, 256],
            last_stage: 3,
            mask_mode: MaskMode::Goat,
            supervised: false,
            supervised_epochs: 0,
            init: None,
            checkpoint_every: 0,
            goapp_neighbours: 10,
            time_limit_s: 0,
            data: DataConfig::default(),
            augment: AugmentConfig::default(),
            loss: LossConfig::default(),
            optim: OptimConfig::default(),
        }
    }
}

impl TrainConfig {
    pub fn net_config(&self) -> Result<GousmConfig> {
        match &self.net {
            Some(n) => Ok(n.clone()),
            None => GousmConfig::preset(&self.preset).ok_or_else(|| {
                ModelError::Invalid(format!(
                    "preset = \"{}\" is not one of {}",
                    self.preset,
                    GousmConfig::PRESETS.join(", ")
                ))
            }),
        }
    }

    pub fn validate(&self) -> Result<()> {
        let bad = |m: String| Err(ModelError::Invalid(m));
        if self.epochs == 0 {
            return bad("epochs = 0: nothing to train".into());
        }
        if self.batch == 0 {
            return bad("batch = 0".into());
        }
        if self.supervised_epochs > self.epochs {
            return bad(format!(
                "supervised_epochs = {} exceeds epochs = {}",
                self.supervised_epochs, self.epochs
            ));
        }
        if self.last_stage > 3 {
            return bad(format!("last_stage = {} (0..=3)", self.last_stage));
        }
        if self.batch > 1 && (self.crop[0] == 0 || self.crop[1] == 0) {
            return bad("batch > 1 needs a crop (images of one batch must share a size)".into());
        }
        if (self.crop[0] == 0) != (self.crop[1] == 0) || (self.crop[0] > 0 && self.crop[0] < 16) {
            return bad(format!(
                "crop = {:?} (both 0, or width >= 16 and height > 0)",
                self.crop
            ));
        }
        let n = self.net_config()?;
        n.validate()
            .map_err(|e| ModelError::Invalid(format!("net: {e}")))?;
        self.loss.validate()?;
        self.optim.validate()?;
        Ok(())
    }

    fn crop(&self) -> Option<(usize, usize)> {
        (self.crop[0] > 0).then_some((self.crop[0], self.crop[1]))
    }

    /// Whether epoch `epoch` (1-based) is a supervised pretraining epoch.
    pub fn is_pretraining(&self, epoch: usize) -> bool {
        epoch <= self.supervised_epochs
    }

    /// Whether epoch `epoch` trains on stored GOAT masks (Alg 1: from the second epoch on, and
    /// never during pretraining, which has no photometric loss to mask).
    fn uses_goat_masks(&self, epoch: usize) -> bool {
        self.mask_mode == MaskMode::Goat && epoch >= 2 && !self.is_pretraining(epoch)
    }
}

/// Summary of one epoch (kept in `state.json`).
#[derive(Clone, Debug, Default, Serialize, Deserialize)]
pub struct EpochLog {
    pub epoch: usize,
    pub steps: usize,
    pub mean_loss: f64,
    pub masked_fraction: f64,
    pub seconds: f64,
    pub val_d1_all: Option<f64>,
    pub val_epe_all: Option<f64>,
    pub val_epe_noc: Option<f64>,
    pub val_epe_occ: Option<f64>,
}

/// Everything besides tensors that a resumed run needs.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct TrainState {
    pub config: TrainConfig,
    /// Completed epochs.
    pub epoch: usize,
    /// Steps done in the current (incomplete) epoch.
    pub step_in_epoch: usize,
    pub global_step: u64,
    pub train_seconds: f64,
    pub history: Vec<EpochLog>,
}

/// What the loop reports to its caller (progress bar, log).
#[derive(Debug)]
pub enum Event<'a> {
    EpochStart {
        epoch: usize,
        steps: usize,
        start_step: usize,
    },
    MasksUpdated {
        epoch: usize,
        samples: usize,
        masked_fraction: f64,
        seconds: f64,
    },
    Step {
        step: usize,
        parts: &'a LossParts,
        lr: f64,
    },
    Validation {
        epoch: usize,
        plain: &'a Report,
        goapp: &'a Report,
    },
    Checkpoint {
        path: &'a Path,
    },
    EpochEnd {
        log: &'a EpochLog,
    },
    TimeLimit {
        seconds: f64,
    },
}

/// Validation result of a model on one dataset, without and with GOAPP.
#[derive(Clone, Debug)]
pub struct Validation {
    pub plain: Report,
    pub goapp: Report,
}

pub struct Trainer {
    pub cfg: TrainConfig,
    pub net_cfg: GousmConfig,
    pub net: Gousm,
    pub varmap: VarMap,
    pub opt: Optimizer,
    loss: UnsupervisedLoss,
    pub train: Dataset,
    pub val: Option<Dataset>,
    pub masks: MaskStore,
    pub state: TrainState,
    pub out: PathBuf,
    device: Device,
}

/// Builds the datasets named by the config.
pub fn datasets(cfg: &TrainConfig) -> Result<(Dataset, Option<Dataset>)> {
    let d = &cfg.data;
    let with_proxy = |set: Dataset| {
        if !d.proxy_labels {
            return set;
        }
        set.with_proxy_labels(data::ProxyLabels {
            matcher: gousm_model::classical::CensusSgmParams {
                max_disp: d.synth.max_disp.ceil() as usize,
                ..Default::default()
            },
            filter: d.proxy_filter,
            flipped: d.proxy_labels_flipped,
        })
    };
    let synthetic = |seed: u64, count: usize| {
        Dataset::synthetic_rigs(
            d.synth.clone(),
            &d.synth_rigs,
            seed,
            count,
            d.synth_vary_camera,
        )
    };
    let main = if d.train == "synthetic" {
        synthetic(cfg.seed.wrapping_mul(7919), d.synth_train)?
    } else {
        with_proxy(Dataset::folder(Path::new(&d.train))?)
    };
    let mut train = if d.extra_train.is_empty() {
        main
    } else {
        if d.extra_scales.is_empty() {
            return Err(ModelError::Invalid(
                "data.extra_scales is empty: give at least one factor ([1.0]: as they are)".into(),
            ));
        }
        let mut parts = vec![(main, 1)];
        for f in &d.extra_train {
            for &s in &d.extra_scales {
                parts.push((
                    with_proxy(Dataset::folder(Path::new(f))?.scaled(s)?),
                    d.extra_repeat.max(1),
                ));
            }
        }
        Dataset::concat(parts)
    };
    train.set_cache(d.cache);
    let val = match d.val.as_str() {
        "" => None,
        "synthetic" => Some(synthetic(
            cfg.seed.wrapping_mul(7919).wrapping_add(d.synth_val_seed),
            d.synth_val,
        )?),
        p => Some(with_proxy(Dataset::folder(Path::new(p))?)),
    };
    Ok((train, val))
}

fn sync_file(p: &Path) -> Result<()> {
    std::fs::File::open(p)
        .and_then(|f| f.sync_all())
        .map_err(|e| ModelError::io(p, e))
}

/// The checkpoint folder inside `path` (a run folder or a checkpoint folder), falling back to
/// `checkpoint.old` when a save was interrupted between its two renames.
pub fn find_checkpoint(path: &Path) -> Result<PathBuf> {
    for c in [
        path.to_path_buf(),
        path.join("checkpoint"),
        path.join("checkpoint.old"),
    ] {
        if c.join("state.json").is_file() {
            return Ok(c);
        }
    }
    Err(ModelError::format(
        path,
        "no checkpoint here (expected state.json in it or in checkpoint/)",
    ))
}

impl Trainer {
    /// A fresh run writing into `out`.
    pub fn new(cfg: TrainConfig, out: &Path) -> Result<Self> {
        cfg.validate()?;
        let (train, val) = datasets(&cfg)?;
        let net_cfg = cfg.net_config()?;
        let device = Device::Cpu;
        let (net, varmap) = match &cfg.init {
            None => net::build(&net_cfg, cfg.seed, &device)?,
            Some(w) => load_init(w, &net_cfg, &device)?,
        };
        let opt = Optimizer::new(cfg.optim.clone(), &varmap)?;
        let loss = UnsupervisedLoss::new(cfg.loss.clone())?;
        let state = TrainState {
            config: cfg.clone(),
            epoch: 0,
            step_in_epoch: 0,
            global_step: 0,
            train_seconds: 0.0,
            history: Vec::new(),
        };
        Ok(Self {
            cfg,
            net_cfg,
            net,
            varmap,
            opt,
            loss,
            train,
            val,
            masks: MaskStore::default(),
            state,
            out: out.to_path_buf(),
            device,
        })
    }

    /// Continues the run whose checkpoint is in (or under) `path`, writing into `out` or, without
    /// one, back into that run's folder (the parent of its `checkpoint/`). `epochs` may raise the
    /// total.
    pub fn resume(path: &Path, out: Option<&Path>, epochs: Option<usize>) -> Result<Self> {
        let ck = find_checkpoint(path)?;
        let sp = ck.join("state.json");
        let s = std::fs::read_to_string(&sp).map_err(|e| ModelError::io(&sp, e))?;
        let mut state: TrainState = serde_json::from_str(&s)
            .map_err(|e| ModelError::format(&sp, format!("not a training state: {e}")))?;
        if let Some(e) = epochs {
            state.config.epochs = e;
        }
        let run_dir = out
            .map(Path::to_path_buf)
            .or_else(|| ck.parent().map(Path::to_path_buf))
            .unwrap_or_else(|| PathBuf::from("."));
        // the checkpoint's weights replace the initial ones: do not load `init` again
        let mut cfg = state.config.clone();
        cfg.init = None;
        let mut t = Self::new(cfg, &run_dir)?;
        t.cfg.init = state.config.init.clone();
        let wp = ck.join("weights.safetensors");
        let (net, varmap) = net::load_weights(&wp, &t.net_cfg, &t.device)?;
        t.net = net;
        t.varmap = varmap;
        t.opt = Optimizer::new(t.cfg.optim.clone(), &t.varmap)?;
        t.opt.load(&ck.join("optim.safetensors"))?;
        let mp = ck.join("masks.safetensors");
        if mp.is_file() {
            t.masks = MaskStore::load(&mp)?;
        }
        t.state = state;
        Ok(t)
    }

    /// Changes the recipe of a resumed run (the schedule, the loss, the optimiser's learning rate,
    /// the time limit...). The network, the data and the seed cannot change: the checkpoint's
    /// weights, its GOAT masks and its sample order depend on them.
    pub fn reconfigure(&mut self, cfg: TrainConfig) -> Result<()> {
        cfg.validate()?;
        let fixed = |c: &TrainConfig| {
            (
                c.net_config().ok(),
                c.data.clone(),
                c.seed,
                c.batch,
                c.steps_per_epoch,
                c.optim.kind,
            )
        };
        if fixed(&cfg) != fixed(&self.cfg) {
            return Err(ModelError::Invalid(
                "a resumed run keeps its network, data, seed, batch, steps per epoch and optimiser kind \
                 (start a new run with init = the checkpoint's weights instead)"
                    .into(),
            ));
        }
        self.opt.cfg = cfg.optim.clone();
        self.loss = UnsupervisedLoss::new(cfg.loss.clone())?;
        self.state.config = cfg.clone();
        self.cfg = cfg;
        Ok(())
    }

    pub fn checkpoint_dir(&self) -> PathBuf {
        self.out.join("checkpoint")
    }

    /// Atomic checkpoint: write `checkpoint.tmp`, then `checkpoint -> checkpoint.old`,
    /// `checkpoint.tmp -> checkpoint`, remove `checkpoint.old`.
    pub fn save_checkpoint(&self) -> Result<PathBuf> {
        let dir = self.checkpoint_dir();
        let tmp = self.out.join("checkpoint.tmp");
        let old = self.out.join("checkpoint.old");
        if tmp.exists() {
            std::fs::remove_dir_all(&tmp).map_err(|e| ModelError::io(&tmp, e))?;
        }
        std::fs::create_dir_all(&tmp).map_err(|e| ModelError::io(&tmp, e))?;
        let wp = tmp.join("weights.safetensors");
        net::save(&wp, &self.varmap, &self.net_cfg)?;
        let op = tmp.join("optim.safetensors");
        self.opt.save(&op)?;
        let mp = tmp.join("masks.safetensors");
        self.masks.save(&mp)?;
        let sp = tmp.join("state.json");
        let json = serde_json::to_string_pretty(&self.state)
            .map_err(|e| ModelError::Invalid(format!("state not serialisable: {e}")))?;
        std::fs::write(&sp, json).map_err(|e| ModelError::io(&sp, e))?;
        for p in [&wp, &net::config_path(&wp), &op, &mp, &sp] {
            sync_file(p)?;
        }
        if dir.exists() {
            if old.exists() {
                std::fs::remove_dir_all(&old).map_err(|e| ModelError::io(&old, e))?;
            }
            std::fs::rename(&dir, &old).map_err(|e| ModelError::io(&dir, e))?;
        }
        std::fs::rename(&tmp, &dir).map_err(|e| ModelError::io(&tmp, e))?;
        if old.exists() {
            std::fs::remove_dir_all(&old).map_err(|e| ModelError::io(&old, e))?;
        }
        Ok(dir)
    }

    fn steps_per_epoch(&self) -> usize {
        if self.cfg.steps_per_epoch > 0 {
            self.cfg.steps_per_epoch
        } else {
            self.train.len().div_ceil(self.cfg.batch)
        }
    }

    /// Sample order of epoch `e` (1-based): a seeded permutation, repeated as needed; during
    /// pretraining only of the samples with ground truth.
    fn order(&self, epoch: usize, n_needed: usize) -> Result<Vec<usize>> {
        let mut rng = Rng::new(self.cfg.seed).fork(0x0E90C + epoch as u64);
        let pool: Vec<usize> = if self.cfg.is_pretraining(epoch) {
            (0..self.train.len())
                .filter(|&i| self.train.may_have_gt(i))
                .collect()
        } else {
            (0..self.train.len()).collect()
        };
        if pool.is_empty() {
            return Err(ModelError::Invalid(format!(
                "supervised pretraining (epoch {epoch}): {} has no sample with ground truth",
                self.train.name
            )));
        }
        let n = pool.len();
        let mut out = Vec::with_capacity(n_needed);
        while out.len() < n_needed {
            let mut p = pool.clone();
            for i in (1..n).rev() {
                p.swap(i, rng.below(i + 1));
            }
            out.extend(p);
        }
        out.truncate(n_needed);
        Ok(out)
    }

    /// Full-size prediction of the last trained stage for a pair, as a disparity map.
    pub fn predict(&self, left: &image::RgbImage, right: &image::RgbImage) -> Result<DisparityMap> {
        predict(&self.net, self.cfg.last_stage, left, right, &self.device)
    }

    /// Alg 1, line 4: recompute the occlusion masks of all training samples.
    pub fn update_masks(&mut self, epoch: usize) -> Result<(usize, f64)> {
        let all: Vec<usize> = (0..self.train.len()).collect();
        self.update_masks_of(epoch, &all)
    }

    /// Alg 1, line 4, for the samples `samples` that the epoch trains on (the others would be
    /// computed and never read when an epoch is shorter than the training set). A pair repeated
    /// in the training set (`data.extra_repeat`) is predicted once per orientation and its mask
    /// stored for each of its repetitions: the same images give the same mask.
    pub fn update_masks_of(&mut self, epoch: usize, samples: &[usize]) -> Result<(usize, f64)> {
        let t0 = Instant::now();
        self.masks.clear();
        let params = OcclusionParams::default();
        let mut todo = samples.to_vec();
        todo.sort_unstable();
        todo.dedup();
        let flips: &[bool] = if self.cfg.augment.flip > 0.0 {
            &[false, true]
        } else {
            &[false]
        };
        let mut made: HashMap<(usize, bool), Mask> = HashMap::new();
        for i in todo {
            let first = self.train.first_of(i);
            for &f in flips {
                if let Some(m) = made.get(&(first, f)) {
                    self.masks.insert(i, f, m.clone());
                    continue;
                }
                let s = self.train.get(i)?;
                let (l, r) = if f {
                    flip_pair(&s.left, &s.right)
                } else {
                    (s.left.clone(), s.right.clone())
                };
                let d = self.predict(&l, &r)?;
                let mut m = Mask::new(d.width, d.height);
                occlusion_mask(&d, &params, &mut m);
                made.insert((first, f), m.clone());
                self.masks.insert(i, f, m);
            }
        }
        self.masks.epoch = epoch;
        Ok((self.masks.len(), t0.elapsed().as_secs_f64()))
    }

    /// One optimiser step on the samples `idx` of epoch `epoch` (1-based), step `step`.
    fn train_step(&mut self, epoch: usize, step: usize, idx: &[usize]) -> Result<LossParts> {
        let mut rng = Rng::new(self.cfg.seed).fork(((epoch as u64) << 32) | step as u64);
        let mut lefts = Vec::new();
        let mut rights = Vec::new();
        let mut gts = Vec::new();
        let mut masks = Vec::new();
        let use_stored = self.cfg.uses_goat_masks(epoch);
        let pretraining = self.cfg.is_pretraining(epoch);
        // a flipped sample has no ground truth (see `data`): pretraining never flips
        let augment = if pretraining {
            AugmentConfig {
                flip: 0.0,
                ..self.cfg.augment.clone()
            }
        } else {
            self.cfg.augment.clone()
        };
        for &i in idx {
            let s = self.train.get(i)?;
            let p = data::prepare(&s, self.cfg.crop(), &augment, &mut rng);
            if use_stored {
                let m = self.masks.get(i, p.flipped).ok_or_else(|| {
                    ModelError::Invalid(format!(
                        "no GOAT mask for sample {i} (flipped {})",
                        p.flipped
                    ))
                })?;
                if m.width != s.left.width() as usize || m.height != s.left.height() as usize {
                    return Err(ModelError::Shape(format!(
                        "GOAT mask of sample {i} is {}x{}, the sample {}x{}",
                        m.width,
                        m.height,
                        s.left.width(),
                        s.left.height()
                    )));
                }
                masks.push(crop_plane(m, p.window));
            }
            lefts.push(rgb_to_tensor(&p.left, &self.device)?);
            rights.push(rgb_to_tensor(&p.right, &self.device)?);
            gts.push(p.gt);
        }
        let left = Tensor::cat(&lefts, 0)?;
        let right = Tensor::cat(&rights, 0)?;
        let stages = self.net.forward(&left, &right, self.cfg.last_stage, true)?;
        let (_, _, h, w) = left.dims4()?;
        if self.cfg.mask_mode == MaskMode::PerIteration && epoch >= 2 {
            let last = stage_to_full(&stages[stages.len() - 1].detach(), h, w)?;
            let params = OcclusionParams::default();
            for b in 0..idx.len() {
                let d = net::tensor_to_disparity(&last.narrow(0, b, 1)?)?;
                let mut m = Mask::new(w, h);
                occlusion_mask(&d, &params, &mut m);
                masks.push(m);
            }
        }
        // the batch's ground truth, when every image has some (batch 1 in the paper)
        let gt = if gts.iter().all(Option::is_some) {
            let ts: Vec<Tensor> = gts
                .iter()
                .flatten()
                .map(|g| crate::loss::plane_to_tensor(g, &self.device))
                .collect::<Result<_>>()?;
            Some(Tensor::cat(&ts, 0)?)
        } else {
            None
        };
        let (total, parts) = if pretraining {
            let g = gt.as_ref().ok_or_else(|| {
                ModelError::Invalid(format!(
                    "supervised pretraining: a sample of {idx:?} has no ground truth"
                ))
            })?;
            match self.loss.supervised_only(&stages, g)? {
                Some(r) => r,
                // no pixel with a value (all sky): nothing to learn from this step
                None => return Ok(LossParts::default()),
            }
        } else {
            let masks_opt = (!masks.is_empty()).then_some(masks.as_slice());
            let sup = gt.as_ref().filter(|_| self.cfg.supervised);
            self.loss.compute(&left, &right, &stages, masks_opt, sup)?
        };
        if !parts.total.is_finite() {
            return Err(ModelError::Invalid(format!(
                "non-finite loss {} at epoch {epoch} step {step} (samples {idx:?})",
                parts.total
            )));
        }
        let grads = total.backward()?;
        self.opt.step(&grads).map_err(|e| {
            ModelError::Invalid(format!("{e} (epoch {epoch} step {step}, samples {idx:?})"))
        })?;
        Ok(parts)
    }

    /// Validation on the configured set (None without one or without GT).
    pub fn validate(&self) -> Result<Option<Validation>> {
        match &self.val {
            Some(v) if v.has_gt() => Ok(Some(validate(
                &self.net,
                self.cfg.last_stage,
                v,
                self.cfg.data.val_max,
                self.cfg.goapp_neighbours,
                &self.device,
            )?)),
            _ => Ok(None),
        }
    }

    /// Runs the remaining epochs. `on` receives progress events.
    pub fn run(&mut self, on: &mut dyn FnMut(Event)) -> Result<()> {
        let t_start = Instant::now();
        let base_seconds = self.state.train_seconds;
        let steps = self.steps_per_epoch();
        while self.state.epoch < self.cfg.epochs {
            let epoch = self.state.epoch + 1;
            let t_epoch = Instant::now();
            let order = self.order(epoch, steps * self.cfg.batch)?;
            if self.cfg.uses_goat_masks(epoch) && self.masks.epoch != epoch {
                let (n, secs) = self.update_masks_of(epoch, &order)?;
                on(Event::MasksUpdated {
                    epoch,
                    samples: n,
                    masked_fraction: self.masks.masked_fraction(),
                    seconds: secs,
                });
            }
            let start = self.state.step_in_epoch;
            on(Event::EpochStart {
                epoch,
                steps,
                start_step: start,
            });
            let mut loss_sum = 0.0f64;
            for step in start..steps {
                let idx = &order[step * self.cfg.batch..(step + 1) * self.cfg.batch];
                let lr = self.opt.learning_rate();
                let parts = self.train_step(epoch, step, idx)?;
                loss_sum += parts.total as f64;
                self.state.step_in_epoch = step + 1;
                self.state.global_step += 1;
                on(Event::Step {
                    step,
                    parts: &parts,
                    lr,
                });
                let elapsed = base_seconds + t_start.elapsed().as_secs_f64();
                self.state.train_seconds = elapsed;
                let limit_hit =
                    self.cfg.time_limit_s > 0 && elapsed >= self.cfg.time_limit_s as f64;
                if limit_hit
                    || (self.cfg.checkpoint_every > 0
                        && (step + 1) % self.cfg.checkpoint_every == 0
                        && step + 1 < steps)
                {
                    let p = self.save_checkpoint()?;
                    on(Event::Checkpoint { path: &p });
                }
                if limit_hit {
                    on(Event::TimeLimit { seconds: elapsed });
                    return Ok(());
                }
            }
            let val = self.validate()?;
            if let Some(v) = &val {
                on(Event::Validation {
                    epoch,
                    plain: &v.plain,
                    goapp: &v.goapp,
                });
            }
            let n = (steps - start).max(1);
            let log = EpochLog {
                epoch,
                steps: steps - start,
                mean_loss: loss_sum / n as f64,
                masked_fraction: if self.cfg.uses_goat_masks(epoch) {
                    self.masks.masked_fraction()
                } else {
                    0.0
                },
                seconds: t_epoch.elapsed().as_secs_f64(),
                val_d1_all: val.as_ref().map(|v| v.plain.all.d1),
                val_epe_all: val.as_ref().map(|v| v.plain.all.epe),
                val_epe_noc: val.as_ref().map(|v| v.plain.noc.epe),
                val_epe_occ: val.as_ref().map(|v| v.plain.occ.epe),
            };
            self.state.epoch = epoch;
            self.state.step_in_epoch = 0;
            self.state.train_seconds = base_seconds + t_start.elapsed().as_secs_f64();
            self.state.history.push(log.clone());
            on(Event::EpochEnd { log: &log });
            let p = self.save_checkpoint()?;
            on(Event::Checkpoint { path: &p });
        }
        Ok(())
    }
}

/// Initial weights for `init`: `"default"` (the embedded default weights) or a safetensors file;
/// either must describe `cfg`.
fn load_init(w: &str, cfg: &GousmConfig, dev: &Device) -> Result<(Gousm, VarMap)> {
    let src = if w == "default" {
        net::WeightsSource::Embedded
    } else {
        net::WeightsSource::File(PathBuf::from(w))
    };
    match src.saved_config()? {
        Some(c) if c == *cfg => src.load(cfg, dev),
        // A local correlation added to the saved network: its new inputs start at zero.
        Some(c) if c.grows_into(cfg) => src.load_grown(cfg, dev),
        Some(c) => Err(ModelError::Invalid(format!(
            "init = \"{w}\": {} holds the {} network, the run's network is {} (set preset or net to match)",
            src.describe(),
            c.name,
            cfg.name
        ))),
        None => src.load(cfg, dev),
    }
}

/// Full-size prediction of stage `last_stage` (inference mode).
pub fn predict(
    net: &dyn StereoNet,
    last_stage: usize,
    left: &image::RgbImage,
    right: &image::RgbImage,
    dev: &Device,
) -> Result<DisparityMap> {
    let l = rgb_to_tensor(left, dev)?;
    let r = rgb_to_tensor(right, dev)?;
    let (_, _, h, w) = l.dims4()?;
    let stages = net.infer(&l, &r, last_stage)?;
    let d = stage_to_full(&stages[stages.len() - 1], h, w)?.to_dtype(DType::F32)?;
    Ok(net::tensor_to_disparity(&d)?)
}

/// Re-estimates the batch norms' running statistics of `net` on `crops` crops of `crop` size
/// (cycling over `set`, no flip, no photometric change): forward passes in training mode, no
/// gradient step, so only the statistics move. The batch norms average with momentum 0.1, so
/// the last 20 or so crops decide.
///
/// Why: batch-1 training leaves the statistics to the last few crops of an epoch, and they
/// switch the network between domains. The default weights' statistics re-estimated on 9 real
/// pairs took the disagreement with the classical matcher on 3 held-out pairs of the same
/// camera from 24.1 % to 15.4 % (and the previous default's from 62.1 % to 26.3 %), while the
/// synthetic D1 went the other way (`model/weights/README.md`, "Batch-norm statistics"): the
/// statistics belong to the camera. Not in the paper.
pub fn adapt_batch_norms(
    net: &Gousm,
    set: &Dataset,
    crops: usize,
    crop: (usize, usize),
    seed: u64,
    device: &Device,
) -> Result<()> {
    if set.is_empty() {
        return Err(ModelError::Invalid(format!("{}: no pairs", set.name)));
    }
    let aug = data::AugmentConfig {
        flip: 0.0,
        photometric: false,
        grey: 0.0,
        ..Default::default()
    };
    let mut rng = gousm_model::rng::Rng::new(seed);
    for k in 0..crops {
        let s = set.get(k % set.len())?;
        let p = data::prepare(&s, Some(crop), &aug, &mut rng);
        let l = rgb_to_tensor(&p.left, device)?;
        let r = rgb_to_tensor(&p.right, device)?;
        net.forward(&l, &r, net::STAGES - 1, true)?;
    }
    Ok(())
}

/// D1 / EPE / depth metrics on all, non-occluded and occluded pixels, without and with GOAPP
/// (the GOAPP mask comes from the prediction itself, as at run time).
pub fn validate(
    net: &dyn StereoNet,
    last_stage: usize,
    set: &Dataset,
    max: usize,
    neighbours: usize,
    dev: &Device,
) -> Result<Validation> {
    validate_with(set, max, neighbours, |l, r| {
        predict(net, last_stage, l, r, dev)
    })
}

/// Where `predict`'s D1 outliers lie on `set` ([`regions`]): by kind of pixel and by disparity,
/// without GOAPP. The occlusion mask is the sample's own, or the one its ground truth implies.
pub fn regions_with(
    set: &Dataset,
    max: usize,
    mut predict: impl FnMut(&image::RgbImage, &image::RgbImage) -> Result<DisparityMap>,
) -> Result<regions::RegionBreakdown> {
    let n = samples_to_use(set, max);
    let mut b = regions::RegionBreakdown::default();
    for i in 0..n {
        let s = set.get(i)?;
        let Some(gt) = &s.gt else { continue };
        let occ = sample_occlusion(&s, gt);
        let d = predict(&s.left, &s.right)?;
        b.add(&d, gt, &occ, &s.left)?;
    }
    Ok(b)
}

/// How many of `set`'s samples a validation with `max` (0: all) reads.
fn samples_to_use(set: &Dataset, max: usize) -> usize {
    if max > 0 {
        max.min(set.len())
    } else {
        set.len()
    }
}

/// The sample's occlusion mask, or the one `occlusion_mask` derives from its ground truth.
fn sample_occlusion(s: &data::Sample, gt: &DisparityMap) -> Mask {
    match &s.occ {
        Some(o) => o.clone(),
        None => {
            let mut m = Mask::new(gt.width, gt.height);
            occlusion_mask(gt, &OcclusionParams::default(), &mut m);
            m
        }
    }
}

/// [`validate`] of any matcher: `predict(left, right)` gives the full-resolution disparity.
pub fn validate_with(
    set: &Dataset,
    max: usize,
    neighbours: usize,
    mut predict: impl FnMut(&image::RgbImage, &image::RgbImage) -> Result<DisparityMap>,
) -> Result<Validation> {
    let n = samples_to_use(set, max);
    let mut plain = Evaluator::default();
    let mut post = Evaluator::default();
    let params = OcclusionParams::default();
    for i in 0..n {
        let s = set.get(i)?;
        let Some(gt) = &s.gt else { continue };
        let occ = sample_occlusion(&s, gt);
        let mut d = predict(&s.left, &s.right)?;
        plain.add(&d, gt, &occ, s.calib)?;
        let mut m = Mask::new(d.width, d.height);
        occlusion_mask(&d, &params, &mut m);
        Goapp::new(d.width, neighbours).apply(&mut d, &m);
        post.add(&d, gt, &occ, s.calib)?;
    }
    Ok(Validation {
        plain: plain.report(),
        goapp: post.report(),
    })
}
