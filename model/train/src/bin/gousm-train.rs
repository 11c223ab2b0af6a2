//! `gousm-train`: unsupervised GOAT training (paper Alg 1, Sec 4.3 losses) and the Table 6 ablation.
//!
//! ```text
//! gousm-train [--config F.toml] [--data synthetic|DIR] [--val synthetic|DIR|none] [--out RUN]
//!             [--resume RUN|CKPT] [--epochs N] [--set loss.k=8 ...] [--export W.safetensors]
//! gousm-train ablation [--config F.toml] [--out DIR] [--set ...]
//! gousm-train validate --weights W [--config F.toml] [--set ...]
//! gousm-train finetune --from default|W --data DIR [--out RUN] [--epochs N] [--time-limit S]
//! ```
//! Settings: the TOML file (every field optional; `--print-config` shows them all), then every
//! `--set key.path=value` (TOML values), then the dedicated flags.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, Result, bail};
use clap::{Args, Parser, Subcommand};
use gousm_train::{Event, TrainConfig, Trainer, ablation, goat::MaskMode};
use indicatif::{ProgressBar, ProgressStyle};

#[derive(Parser, Debug)]
#[command(
    name = "gousm-train",
    about = "Train the GOUSM stereo network without ground truth (GOAT, paper Alg 1), or run the Table 6 ablation",
    args_conflicts_with_subcommands = true
)]
struct Cli {
    #[command(subcommand)]
    cmd: Option<Cmd>,
    #[command(flatten)]
    train: TrainArgs,
}

#[derive(Subcommand, Debug)]
enum Cmd {
    /// Table 6: Baseline, +GOAPP, +GOAT, GOAT+GOAPP on a fixed synthetic split with one budget.
    Ablation(AblationArgs),
    /// Validate weights on the config's validation set (Sec 5.1 metrics, without and with GOAPP).
    Validate(ValidateArgs),
    /// Self-adaptation: GOAT (unsupervised) from existing weights on your own unlabelled pairs.
    Finetune(FinetuneArgs),
    /// Post-training int8 quantisation: writes W.int8.safetensors beside W (calibration on
    /// synthetic pairs), which `gousm run` / `gousm infer --precision int8` then load directly.
    Quantize(QuantizeArgs),
    /// Re-estimate the batch norms' statistics on your own unlabelled pairs (seconds, no
    /// training) and write weights that normalise by them; the default weights normalise each
    /// frame by its own statistics and need none of this (model/weights/README.md).
    AdaptBn(AdaptBnArgs),
}

#[derive(Args, Debug, Clone)]
struct AdaptBnArgs {
    /// Weights to start from: "default" (the embedded default weights) or W.safetensors.
    #[arg(long, default_value = "default")]
    from: String,
    /// Folder of unlabelled pairs from the camera (left/ + right/ PNGs, or a KITTI raw drive).
    #[arg(long)]
    data: PathBuf,
    /// Crops passed through the network (cycling over the pairs); the last 20 or so decide.
    #[arg(long, default_value_t = 40)]
    crops: usize,
    /// Crop WxH (smaller images are used whole).
    #[arg(long, default_value = "512x256")]
    crop: String,
    /// Where to write the adapted weights (safetensors, with its JSON beside).
    #[arg(long)]
    out: PathBuf,
}

#[derive(Args, Debug, Clone)]
struct QuantizeArgs {
    /// f32 weights (safetensors with W.json beside).
    #[arg(long)]
    weights: PathBuf,
    /// Output [default: W.int8.safetensors beside the weights].
    #[arg(long)]
    out: Option<PathBuf>,
    /// Synthetic calibration pairs.
    #[arg(long, default_value_t = 16)]
    pairs: usize,
    /// Size of the calibration pairs, WxH (the size the network will mostly run at).
    #[arg(long, default_value = "1248x384")]
    size: String,
}

#[derive(Args, Debug, Clone)]
struct Common {
    /// TOML training config (see --print-config for every field and its default).
    #[arg(long)]
    config: Option<PathBuf>,
    /// Override any config field: --set loss.k=8 --set optim.lr=5e-4 (repeatable).
    #[arg(long = "set", value_name = "KEY=VALUE")]
    set: Vec<String>,
    /// Training data: "synthetic" or a folder (KITTI 2012/2015 training, KITTI raw drive, left/+right/).
    #[arg(long)]
    data: Option<String>,
    /// Validation data: "synthetic" (held-out scenes), a folder, or "none".
    #[arg(long)]
    val: Option<String>,
    /// Network preset: edge, wide, wide-corr, wide-sgm, wide-plain, paper or tiny; or a network
    /// JSON as written beside weights (NAME.json), to train a network that is no preset.
    #[arg(long)]
    preset: Option<String>,
    #[arg(long)]
    epochs: Option<usize>,
    /// Optimiser steps per epoch (0 = one pass over the training set).
    #[arg(long)]
    steps_per_epoch: Option<usize>,
    #[arg(long)]
    batch: Option<usize>,
    /// Random crop WxH, e.g. 512x256 (0x0 = whole images).
    #[arg(long)]
    crop: Option<String>,
    /// Initial learning rate.
    #[arg(long)]
    lr: Option<f64>,
    #[arg(long)]
    seed: Option<u64>,
    /// Stop (after checkpointing) once training has run this many seconds: the run's whole
    /// training time, GOAT masks included, so a resumed run needs more than it has had.
    #[arg(long)]
    time_limit: Option<u64>,
    /// No progress bar (log lines only).
    #[arg(long)]
    no_progress: bool,
}

#[derive(Args, Debug, Clone)]
struct TrainArgs {
    #[command(flatten)]
    common: Common,
    /// Run folder: checkpoint/, log.txt, config.toml [default: runs/train; when resuming, the
    /// resumed run's own folder].
    #[arg(long)]
    out: Option<PathBuf>,
    /// Continue a run from its folder or checkpoint folder (config taken from the checkpoint;
    /// --epochs may raise the total, --time-limit replaces the limit, counting all training time).
    /// New checkpoints go back into that run unless --out says otherwise.
    #[arg(long)]
    resume: Option<PathBuf>,
    /// Epochs of supervised pretraining on the samples with ground truth before GOAT.
    #[arg(long)]
    supervised_epochs: Option<usize>,
    /// Start from these weights ("default" = the embedded default weights) instead of random ones.
    #[arg(long)]
    init: Option<String>,
    /// Occlusion masks: none (baseline), goat (Alg 1, per epoch) or per-iteration.
    #[arg(long)]
    mask_mode: Option<String>,
    /// Combined mode: add the supervised L1 where ground truth exists (paper Sec 5.5).
    #[arg(long)]
    supervised: bool,
    /// After training, also write the weights (safetensors + JSON config beside) here.
    #[arg(long)]
    export: Option<PathBuf>,
    /// Print the effective config as TOML and exit.
    #[arg(long)]
    print_config: bool,
}

#[derive(Args, Debug, Clone)]
struct AblationArgs {
    #[command(flatten)]
    common: Common,
    /// Output folder: one run per variant and ablation.md.
    #[arg(long, default_value = "runs/ablation")]
    out: PathBuf,
    /// Repeat for these seeds (comma-separated) and report mean and spread; default: the
    /// config's seed alone.
    #[arg(long, value_delimiter = ',')]
    seeds: Vec<u64>,
}

#[derive(Args, Debug, Clone)]
struct FinetuneArgs {
    /// Weights to start from: "default" (the embedded default weights) or W.safetensors.
    #[arg(long, default_value = "default")]
    from: String,
    /// Folder of unlabelled pairs (left/ + right/ PNGs, or a KITTI raw drive).
    #[arg(long)]
    data: PathBuf,
    /// Synthetic scenes of the default recipe's world trained beside your pairs, with their
    /// ground truth (the combined loss), so that adapting to your camera does not unlearn
    /// matching; your pairs are repeated to as many samples. 0: your pairs alone (GOAT only).
    #[arg(long, default_value_t = 200)]
    replay: usize,
    /// Run folder.
    #[arg(long, default_value = "runs/finetune")]
    out: PathBuf,
    /// Validation data: "synthetic", a folder with ground truth, or "none" (default).
    #[arg(long, default_value = "none")]
    val: String,
    /// GOAT epochs (the first trains on all pixels, later ones on the masks of Alg 1).
    #[arg(long, default_value_t = 4)]
    epochs: usize,
    /// Optimiser steps per epoch (0 = one pass over the pairs).
    #[arg(long, default_value_t = 0)]
    steps_per_epoch: usize,
    /// Random crop WxH.
    #[arg(long, default_value = "384x192")]
    crop: String,
    /// Learning rate (smaller than from scratch: the weights are already trained).
    #[arg(long, default_value_t = 2e-4)]
    lr: f64,
    /// Stop (after checkpointing) once training has run this many seconds: the run's whole
    /// training time, GOAT masks included, so a resumed run needs more than it has had.
    #[arg(long)]
    time_limit: Option<u64>,
    /// Label your pairs with the classical matcher's left-right-checked disparities (proxy
    /// labels, `data.proxy_labels`), which the default weights' last training step used on
    /// real pairs. Off by default: the before/after table of the weights' README was measured
    /// without them.
    #[arg(long)]
    proxy_labels: bool,
    /// Override any config field (repeatable), e.g. --set augment.grey=0.5.
    #[arg(long = "set", value_name = "KEY=VALUE")]
    set: Vec<String>,
    /// Write the adapted weights (safetensors + JSON) here when done.
    #[arg(long)]
    export: Option<PathBuf>,
    /// No progress bar (log lines only).
    #[arg(long)]
    no_progress: bool,
}

#[derive(Args, Debug, Clone)]
struct ValidateArgs {
    #[command(flatten)]
    common: Common,
    /// Weights to validate (safetensors; the config beside them, `W.json`, names the network).
    #[arg(long, required_unless_present = "classical")]
    weights: Option<PathBuf>,
    /// Validate the classical baseline instead of a network: census + semi-global matching,
    /// no training (`gousm_model::classical`), over the config's `data.synth.max_disp` levels.
    #[arg(long, conflicts_with_all = ["weights", "stages", "precision"])]
    classical: bool,
    /// Also write the first N samples' left image, ground truth and prediction (colour,
    /// 0..max_disp, `i.left.png`, `i.gt.png`, `i.pred.png`) into this folder.
    #[arg(long, value_name = "DIR")]
    dump: Option<PathBuf>,
    /// How many samples --dump writes.
    #[arg(long, value_name = "N", default_value_t = 8)]
    dump_count: usize,
    /// Also print one row per anytime stage (0 = 1/8 ... 3 = full resolution), without GOAPP.
    #[arg(long)]
    stages: bool,
    /// Also print where the D1 outliers lie (`gousm_train::regions`): out of view, occluded,
    /// beside a depth edge, textureless, elsewhere, and by ground-truth disparity; without GOAPP.
    #[arg(long)]
    regions: bool,
    /// Arithmetic: f32, or int8 (W.int8.safetensors beside W if present, else quantised now
    /// with a calibration at the first validation sample's size).
    #[arg(long)]
    precision: Option<String>,
}

fn set_path(table: &mut toml::Table, key: &str, value: &str) -> Result<()> {
    let parsed: toml::Value = match toml::from_str::<toml::Table>(&format!("v = {value}")) {
        Ok(mut t) => t.remove("v").unwrap_or(toml::Value::String(value.into())),
        Err(_) => toml::Value::String(value.to_string()),
    };
    let parts: Vec<&str> = key.split('.').collect();
    let mut cur = table;
    for p in &parts[..parts.len() - 1] {
        let entry = cur
            .entry(p.to_string())
            .or_insert_with(|| toml::Value::Table(toml::Table::new()));
        cur = match entry {
            toml::Value::Table(t) => t,
            _ => bail!("--set {key}={value}: '{p}' is not a table"),
        };
    }
    cur.insert(parts[parts.len() - 1].to_string(), parsed);
    Ok(())
}

/// `cfg` with `--set KEY=VALUE` overrides applied (for a resumed run).
fn override_config(cfg: &TrainConfig, set: &[String]) -> Result<TrainConfig> {
    let mut table: toml::Table =
        toml::from_str(&toml::to_string(cfg).context("config not printable")?)
            .context("config not readable")?;
    for kv in set {
        let Some((k, v)) = kv.split_once('=') else {
            bail!("--set {kv}: expected KEY=VALUE");
        };
        set_path(&mut table, k.trim(), v.trim())?;
    }
    toml::Value::Table(table)
        .try_into()
        .context("--set values: not a training config")
}

fn load_config(c: &Common) -> Result<TrainConfig> {
    let table = match &c.config {
        Some(p) => {
            let s = std::fs::read_to_string(p)
                .with_context(|| format!("{}: cannot read", p.display()))?;
            toml::from_str::<toml::Table>(&s)
                .with_context(|| format!("{}: not valid TOML", p.display()))?
        }
        None => toml::Table::new(),
    };
    load_config_over(table, c)
}

/// [`load_config`] starting from `table` instead of a file: `--set` and the flags go on top.
fn load_config_over(mut table: toml::Table, c: &Common) -> Result<TrainConfig> {
    for kv in &c.set {
        let Some((k, v)) = kv.split_once('=') else {
            bail!("--set {kv}: expected KEY=VALUE");
        };
        set_path(&mut table, k.trim(), v.trim())?;
    }
    let origin = c
        .config
        .as_ref()
        .map_or("--set values".to_string(), |p| p.display().to_string());
    let mut cfg: TrainConfig = toml::Value::Table(table)
        .try_into()
        .with_context(|| format!("{origin}: not a training config"))?;
    if let Some(d) = &c.data {
        cfg.data.train = d.clone();
    }
    if let Some(v) = &c.val {
        cfg.data.val = if v == "none" {
            String::new()
        } else {
            v.clone()
        };
    }
    if let Some(p) = &c.preset {
        apply_preset(&mut cfg, p)?;
    }
    cfg.epochs = c.epochs.unwrap_or(cfg.epochs);
    cfg.steps_per_epoch = c.steps_per_epoch.unwrap_or(cfg.steps_per_epoch);
    cfg.batch = c.batch.unwrap_or(cfg.batch);
    if let Some(cr) = &c.crop {
        let (w, h) = parse_size(cr).with_context(|| format!("--crop {cr}"))?;
        cfg.crop = [w, h];
    }
    cfg.optim.lr = c.lr.unwrap_or(cfg.optim.lr);
    cfg.seed = c.seed.unwrap_or(cfg.seed);
    cfg.time_limit_s = c.time_limit.unwrap_or(cfg.time_limit_s);
    Ok(cfg)
}

/// `--preset P`: a preset name, or a path ending in `.json` holding a network configuration.
fn apply_preset(cfg: &mut TrainConfig, p: &str) -> Result<()> {
    if !p.ends_with(".json") {
        cfg.preset = p.to_string();
        cfg.net = None;
        return Ok(());
    }
    let net = gousm_model::net::load_config(Path::new(p)).context("--preset")?;
    cfg.preset.clone_from(&net.name);
    cfg.net = Some(net);
    Ok(())
}

fn fmt_opt(v: Option<f64>) -> String {
    v.map_or("-".into(), |v| format!("{v:.3}"))
}

/// Progress bar + log-line sink for the training events.
struct Reporter {
    bar: Option<ProgressBar>,
    log: Option<std::fs::File>,
    t_epoch: Instant,
    pairs: usize,
    batch: usize,
    loss_ema: f64,
}

impl Reporter {
    fn new(progress: bool, log_path: Option<&Path>, batch: usize) -> Self {
        let log = log_path.and_then(|p| {
            std::fs::OpenOptions::new()
                .create(true)
                .append(true)
                .open(p)
                .ok()
        });
        let _ = progress;
        Self {
            bar: None,
            log,
            t_epoch: Instant::now(),
            pairs: 0,
            batch,
            loss_ema: f64::NAN,
        }
    }

    fn line(&mut self, s: &str) {
        match &self.bar {
            Some(b) => b.println(s),
            None => eprintln!("{s}"),
        }
        if let Some(f) = &mut self.log {
            use std::io::Write;
            let _ = writeln!(f, "{s}");
        }
    }

    fn handle(&mut self, e: Event, progress: bool) {
        match e {
            Event::EpochStart { epoch, steps, start_step } => {
                self.t_epoch = Instant::now();
                self.pairs = 0;
                if progress {
                    let b = ProgressBar::new(steps as u64);
                    b.set_style(
                        ProgressStyle::with_template(
                            "epoch {prefix} [{bar:30}] {pos}/{len} {msg} eta {eta}",
                        )
                        .unwrap_or_else(|_| ProgressStyle::default_bar())
                        .progress_chars("=> "),
                    );
                    b.set_prefix(epoch.to_string());
                    b.set_position(start_step as u64);
                    self.bar = Some(b);
                }
                self.line(&format!("epoch {epoch}: {steps} steps (from step {start_step})"));
            }
            Event::MasksUpdated { epoch, samples, masked_fraction, seconds } => self.line(&format!(
                "epoch {epoch}: GOAT masks of {samples} sample orientations updated in {seconds:.1} s, {:.1}% masked",
                masked_fraction * 100.0
            )),
            Event::Step { step, parts, lr } => {
                self.pairs += self.batch;
                let l = parts.total as f64;
                self.loss_ema = if self.loss_ema.is_nan() { l } else { 0.95 * self.loss_ema + 0.05 * l };
                let rate = self.pairs as f64 / self.t_epoch.elapsed().as_secs_f64().max(1e-9);
                if let Some(b) = &self.bar {
                    b.set_position(step as u64 + 1);
                    b.set_message(format!("loss {:.4} (rec {:.4} smooth {:.4}) lr {lr:.2e} {rate:.2} pairs/s", self.loss_ema, parts.reconstruction, parts.smoothness));
                } else if (step + 1) % 50 == 0 {
                    self.line(&format!("step {}: loss {:.4} lr {lr:.2e} {rate:.2} pairs/s", step + 1, self.loss_ema));
                }
            }
            Event::Validation { epoch, plain, goapp } => self.line(&format!(
                "epoch {epoch} validation: D1-all {:.2}% EPE all/noc/occ {:.3}/{:.3}/{:.3} px | +GOAPP D1-all {:.2}% EPE {:.3}/{:.3}/{:.3}",
                plain.all.d1 * 100.0, plain.all.epe, plain.noc.epe, plain.occ.epe,
                goapp.all.d1 * 100.0, goapp.all.epe, goapp.noc.epe, goapp.occ.epe
            )),
            Event::Checkpoint { path } => {
                if let Some(b) = &self.bar {
                    b.set_message(format!("checkpoint {}", path.display()));
                }
            }
            Event::EpochEnd { log } => {
                if let Some(b) = self.bar.take() {
                    b.finish_and_clear();
                }
                self.line(&format!(
                    "epoch {} done: {} steps, mean loss {:.4}, {:.0} s, val D1 {} EPE {}",
                    log.epoch, log.steps, log.mean_loss, log.seconds,
                    fmt_opt(log.val_d1_all.map(|v| v * 100.0)), fmt_opt(log.val_epe_all)
                ));
            }
            Event::TimeLimit { seconds } => {
                if let Some(b) = self.bar.take() {
                    b.finish_and_clear();
                }
                self.line(&format!("time limit reached after {seconds:.0} s; checkpoint written"));
            }
        }
    }
}

fn run_train(a: TrainArgs) -> Result<()> {
    let progress = !a.common.no_progress;
    let mut trainer = if let Some(r) = &a.resume {
        let mut t = Trainer::resume(r, a.out.as_deref(), a.common.epochs)
            .with_context(|| format!("cannot resume from {}", r.display()))?;
        if let Some(limit) = a.common.time_limit {
            // A run stopped by its time limit continues only with a new one (0 = none).
            // The limit counts the whole run's training time: one at or below what the run has
            // trained already would stop it after a single step (and its GOAT masks).
            let done = t.state.train_seconds;
            if limit > 0 && limit as f64 <= done {
                bail!(
                    "--time-limit {limit}: {} has trained {done:.0} s already, and the limit \
                     counts the whole run's training time; give more than {done:.0}",
                    r.display()
                );
            }
            t.cfg.time_limit_s = limit;
        }
        if !a.common.set.is_empty() {
            let cfg = override_config(&t.cfg, &a.common.set)?;
            t.reconfigure(cfg)
                .with_context(|| format!("--resume {} with --set", r.display()))?;
        }
        eprintln!(
            "resumed {} at epoch {} step {} ({} epochs in total)",
            r.display(),
            t.state.epoch,
            t.state.step_in_epoch,
            t.cfg.epochs
        );
        t
    } else {
        let mut cfg = load_config(&a.common)?;
        if let Some(m) = &a.mask_mode {
            cfg.mask_mode = match m.as_str() {
                "none" => MaskMode::None,
                "goat" => MaskMode::Goat,
                "per-iteration" => MaskMode::PerIteration,
                _ => bail!("--mask-mode {m}: expected none, goat or per-iteration"),
            };
        }
        if a.supervised {
            cfg.supervised = true;
        }
        cfg.supervised_epochs = a.supervised_epochs.unwrap_or(cfg.supervised_epochs);
        if let Some(w) = &a.init {
            cfg.init = Some(w.clone());
        }
        if a.print_config {
            print!("{}", toml::to_string(&cfg).context("config not printable")?);
            return Ok(());
        }
        let out = a.out.clone().unwrap_or_else(|| PathBuf::from("runs/train"));
        start_run(cfg, &out)?
    };
    train_and_export(
        trainer_run(&mut trainer, progress),
        &trainer,
        a.export.as_deref(),
    )
}

/// A fresh run in `out`, with its effective config written beside the checkpoints.
fn start_run(cfg: TrainConfig, out: &Path) -> Result<Trainer> {
    std::fs::create_dir_all(out).with_context(|| format!("{}: cannot create", out.display()))?;
    let t = Trainer::new(cfg, out).context("cannot start training")?;
    let recipe = out.join("config.toml");
    std::fs::write(
        &recipe,
        toml::to_string(&t.cfg).context("config not printable")?,
    )
    .with_context(|| format!("{}: cannot write", recipe.display()))?;
    Ok(t)
}

/// Runs the trainer's remaining epochs with progress output into its run folder.
fn trainer_run(trainer: &mut Trainer, progress: bool) -> Result<()> {
    if trainer.train.is_empty() {
        bail!("training set {} is empty", trainer.train.name);
    }
    eprintln!(
        "training {} on {} ({} samples), validation {}, mask mode {:?}, out {}",
        trainer.net_cfg.name,
        trainer.train.name,
        trainer.train.len(),
        trainer
            .val
            .as_ref()
            .map_or("none".to_string(), |v| v.name.clone()),
        trainer.cfg.mask_mode,
        trainer.out.display()
    );
    let log = trainer.out.join("log.txt");
    let mut rep = Reporter::new(progress, Some(&log), trainer.cfg.batch);
    let result = trainer.run(&mut |e| rep.handle(e, progress));
    if let Some(b) = rep.bar.take() {
        b.abandon();
    }
    if let Err(e) = result {
        let ck = trainer.checkpoint_dir();
        let last = if ck.join("state.json").is_file() {
            format!("the last good checkpoint is {}", ck.display())
        } else {
            "no checkpoint was written yet".to_string()
        };
        bail!("training stopped: {e}; {last}");
    }
    Ok(())
}

/// After a run: the summary line and the export of the weights (only once every epoch is done;
/// a run stopped by its time limit is continued with --resume).
fn train_and_export(run: Result<()>, trainer: &Trainer, export: Option<&Path>) -> Result<()> {
    run?;
    let done = trainer.state.epoch >= trainer.cfg.epochs;
    eprintln!(
        "{} {} of {} epochs in {:.0} s of training; checkpoint {}",
        if done { "finished" } else { "stopped after" },
        trainer.state.epoch,
        trainer.cfg.epochs,
        trainer.state.train_seconds,
        trainer.checkpoint_dir().display()
    );
    if let Some(x) = export {
        if !done {
            eprintln!(
                "not exporting to {}: the run is not finished (resume it with --resume {})",
                x.display(),
                trainer.out.display()
            );
            return Ok(());
        }
        gousm_model::net::save(x, &trainer.varmap, &trainer.net_cfg)
            .with_context(|| format!("{}: cannot export weights", x.display()))?;
        eprintln!("weights exported to {}", x.display());
    }
    Ok(())
}

/// `gousm-train finetune`: GOAT from `--from` on the unlabelled pairs of `--data`, in the network
/// of those weights.
fn run_finetune(a: FinetuneArgs) -> Result<()> {
    let base = if a.replay > 0 {
        replay_base(&a.data, a.replay, a.proxy_labels)?
    } else {
        toml::Table::new()
    };
    let common = Common {
        config: None,
        set: a.set.clone(),
        data: (a.replay == 0).then(|| a.data.display().to_string()),
        val: Some(a.val.clone()),
        preset: None,
        epochs: Some(a.epochs),
        steps_per_epoch: Some(a.steps_per_epoch),
        batch: None,
        crop: Some(a.crop.clone()),
        lr: Some(a.lr),
        seed: None,
        time_limit: a.time_limit,
        no_progress: a.no_progress,
    };
    let mut cfg = load_config_over(base, &common)?;
    cfg.data.proxy_labels |= a.proxy_labels;
    let src = weights_source(&a.from);
    let net = src
        .saved_config()
        .with_context(|| format!("--from {}", a.from))?
        .with_context(|| {
            format!(
                "--from {}: no configuration beside the weights (W.json)",
                a.from
            )
        })?;
    cfg.net = Some(net);
    cfg.init = Some(a.from.clone());
    cfg.mask_mode = MaskMode::Goat;
    cfg.supervised_epochs = 0;
    let mut trainer = start_run(cfg, &a.out)?;
    train_and_export(
        trainer_run(&mut trainer, !a.no_progress),
        &trainer,
        a.export.as_deref(),
    )
}

/// The recipe of the default weights, whose synthetic world a finetune replays.
const DEFAULT_RECIPE: &str = include_str!("../../../weights/default.recipe.toml");

/// The finetune's data when it replays the synthetic world: `replay` scenes of the default
/// recipe's world (its rigs, objects, textures and augmentation) with the combined loss, and
/// the user's pairs of `dir`, repeated to about as many samples, with the unsupervised loss
/// (they have no ground truth). Measured on a synthetic domain the default weights never saw:
/// GOAT on the new pairs alone made D1 worse, with the replay it improved (model/weights/README.md).
fn replay_base(dir: &std::path::Path, replay: usize, proxy_labels: bool) -> Result<toml::Table> {
    let recipe: toml::Table = toml::from_str(DEFAULT_RECIPE).context("the default recipe")?;
    let pairs = gousm_model::io::datasets::detect(dir)
        .with_context(|| format!("--data {}", dir.display()))?
        .len();
    if pairs == 0 {
        bail!("--data {}: no stereo pairs found", dir.display());
    }
    let mut data = recipe
        .get("data")
        .and_then(toml::Value::as_table)
        .cloned()
        .context("the default recipe has no [data]")?;
    data.insert("train".into(), "synthetic".into());
    data.insert("synth_train".into(), (replay as i64).into());
    let folder = toml::Value::String(dir.display().to_string());
    data.insert("extra_train".into(), toml::Value::Array(vec![folder]));
    data.insert(
        "extra_repeat".into(),
        (replay.div_ceil(pairs) as i64).into(),
    );
    data.insert("proxy_labels".into(), proxy_labels.into());
    let mut base = toml::Table::new();
    base.insert("data".into(), data.into());
    if let Some(aug) = recipe.get("augment") {
        base.insert("augment".into(), aug.clone());
    }
    base.insert("supervised".into(), true.into());
    Ok(base)
}

fn run_ablation(a: AblationArgs) -> Result<()> {
    let cfg = load_config(&a.common)?;
    std::fs::create_dir_all(&a.out)
        .with_context(|| format!("{}: cannot create", a.out.display()))?;
    let progress = !a.common.no_progress;
    let mut on = |name: &str, e: Event| {
        if let Event::EpochEnd { log } = &e {
            eprintln!(
                "[{name}] epoch {} mean loss {:.4} val D1 {} EPE {} ({:.0} s)",
                log.epoch,
                log.mean_loss,
                fmt_opt(log.val_d1_all.map(|v| v * 100.0)),
                fmt_opt(log.val_epe_all),
                log.seconds
            );
        } else if let Event::MasksUpdated {
            masked_fraction, ..
        } = &e
            && progress
        {
            eprintln!(
                "[{name}] GOAT masks updated, {:.1}% masked",
                masked_fraction * 100.0
            );
        }
    };
    let table = if a.seeds.is_empty() {
        ablation::run(&cfg, &a.out, &mut on)
    } else {
        ablation::run_seeds(&cfg, &a.seeds, &a.out, &mut on)
    }
    .context("ablation failed")?;
    let md = a.out.join("ablation.md");
    std::fs::write(&md, &table).with_context(|| format!("{}: cannot write", md.display()))?;
    println!("{table}");
    eprintln!("written to {}", md.display());
    Ok(())
}

/// Validates `--weights` on the validation set the config names (the held-out synthetic scenes of
/// a recipe, or a folder with ground truth) and prints the markdown table.
fn run_validate(a: ValidateArgs) -> Result<()> {
    use gousm_model::net;
    let cfg = load_config(&a.common)?;
    let (_, val) = gousm_train::datasets(&cfg).context("building the validation set")?;
    let val = val.context("the config has no validation set (data.val is empty)")?;
    if !val.has_gt() {
        bail!("{}: no ground truth to validate against", val.name);
    }
    if a.classical {
        let p = gousm_model::classical::CensusSgmParams {
            max_disp: cfg.data.synth.max_disp.ceil() as usize,
            ..Default::default()
        };
        let predict =
            |l: &image::RgbImage, r: &image::RgbImage| gousm_model::classical::census_sgm(l, r, &p);
        if let Some(dir) = &a.dump {
            dump_samples(&val, a.dump_count, dir, cfg.data.synth.max_disp, predict)?;
        }
        let v = gousm_train::validate_with(&val, cfg.data.val_max, cfg.goapp_neighbours, predict)
            .context("validation failed")?;
        println!(
            "classical census + SGM ({p:?}) on {} (GOAPP N = {}):\n",
            val.name, cfg.goapp_neighbours
        );
        let rows = [
            ablation::Row {
                name: "census + SGM".into(),
                report: v.plain,
            },
            ablation::Row {
                name: "+ GOAPP".into(),
                report: v.goapp,
            },
        ];
        print!("{}", ablation::markdown(&rows));
        if a.regions {
            print_regions(&val, cfg.data.val_max, "census + SGM", predict)?;
        }
        return Ok(());
    }
    let weights = a
        .weights
        .context("--weights is required (or --classical)")?;
    let cp = net::config_path(&weights);
    let net_cfg = net::load_config(&cp)
        .with_context(|| format!("reading the config beside the weights ({})", cp.display()))?;
    let dev = gousm_train::Device::Cpu;
    let precision = a.precision.as_deref().unwrap_or("f32");
    let precision: gousm_model::quant::Precision = precision
        .parse()
        .map_err(|e| anyhow::anyhow!("--precision {precision}: {e}"))?;
    let first = val.get(0).context("reading the first validation sample")?;
    let size = (first.left.width() as usize, first.left.height() as usize);
    let (model, loaded) = gousm_model::quant::calib::load_net(
        precision,
        &net::WeightsSource::File(weights.clone()),
        &net_cfg,
        size,
    )
    .with_context(|| format!("loading {}", weights.display()))?;
    eprintln!("{loaded}");
    let model = model.as_ref();
    if let Some(dir) = &a.dump {
        dump_samples(&val, a.dump_count, dir, cfg.data.synth.max_disp, |l, r| {
            gousm_train::predict(model, cfg.last_stage, l, r, &dev)
        })?;
    }
    let v = gousm_train::validate(
        model,
        cfg.last_stage,
        &val,
        cfg.data.val_max,
        cfg.goapp_neighbours,
        &dev,
    )
    .context("validation failed")?;
    println!(
        "{} on {} (stage {}, GOAPP N = {}):\n",
        weights.display(),
        val.name,
        cfg.last_stage,
        cfg.goapp_neighbours
    );
    let mut rows = vec![
        ablation::Row {
            name: "network".into(),
            report: v.plain,
        },
        ablation::Row {
            name: "+ GOAPP".into(),
            report: v.goapp,
        },
    ];
    if a.stages {
        for stage in 0..=cfg.last_stage {
            let s = gousm_train::validate(
                model,
                stage,
                &val,
                cfg.data.val_max,
                cfg.goapp_neighbours,
                &dev,
            )
            .with_context(|| format!("validation of stage {stage} failed"))?;
            rows.push(ablation::Row {
                name: format!("stage {stage}"),
                report: s.plain,
            });
        }
    }
    print!("{}", ablation::markdown(&rows));
    if a.regions {
        print_regions(
            &val,
            cfg.data.val_max,
            &format!("stage {}", cfg.last_stage),
            |l, r| gousm_train::predict(model, cfg.last_stage, l, r, &dev),
        )?;
    }
    Ok(())
}

/// Prints where `predict`'s D1 outliers lie on `set` (`--regions`).
fn print_regions(
    set: &gousm_train::data::Dataset,
    max: usize,
    what: &str,
    predict: impl FnMut(
        &image::RgbImage,
        &image::RgbImage,
    ) -> gousm_model::Result<gousm_model::DisparityMap>,
) -> Result<()> {
    let b = gousm_train::regions_with(set, max, predict).context("region breakdown failed")?;
    println!("\nwhere the D1 outliers lie ({what}, without GOAPP):\n");
    print!("{}", b.markdown());
    Ok(())
}

/// Writes the first `n` samples of `set` with ground truth: left image, ground truth and
/// `predict`'s disparity in colour over `0..max_disp` (`i.left.png`, `i.gt.png`, `i.pred.png`).
fn dump_samples(
    set: &gousm_train::data::Dataset,
    n: usize,
    dir: &Path,
    max_disp: f32,
    mut predict: impl FnMut(
        &image::RgbImage,
        &image::RgbImage,
    ) -> gousm_model::Result<gousm_model::DisparityMap>,
) -> Result<()> {
    use gousm_model::io::colormap::{DisparityRange, colorize};
    std::fs::create_dir_all(dir).with_context(|| format!("{}: cannot create", dir.display()))?;
    let range = DisparityRange::up_to(max_disp)?;
    for i in 0..n.min(set.len()) {
        let s = set.get(i).with_context(|| format!("reading sample {i}"))?;
        let Some(gt) = &s.gt else { continue };
        let d = predict(&s.left, &s.right).with_context(|| format!("predicting sample {i}"))?;
        for (name, img) in [
            ("left", s.left.clone()),
            ("gt", colorize(gt, &range)),
            ("pred", colorize(&d, &range)),
        ] {
            let p = dir.join(format!("{i}.{name}.png"));
            img.save(&p)
                .with_context(|| format!("{}: cannot write", p.display()))?;
        }
    }
    eprintln!("wrote {} samples to {}", n.min(set.len()), dir.display());
    Ok(())
}

fn run_adapt_bn(a: AdaptBnArgs) -> Result<()> {
    let crop = parse_size(&a.crop).with_context(|| format!("--crop {}", a.crop))?;
    let src = weights_source(&a.from);
    let cfg = src
        .saved_config()
        .with_context(|| format!("--from {}", a.from))?
        .with_context(|| format!("--from {}: no W.json beside it", a.from))?;
    let dev = gousm_train::Device::Cpu;
    let (net, vm) = src
        .load(&cfg, &dev)
        .with_context(|| format!("--from {}", a.from))?;
    let set = gousm_train::data::Dataset::folder(&a.data)
        .with_context(|| format!("--data {}", a.data.display()))?;
    gousm_train::adapt_batch_norms(&net, &set, a.crops, crop, 1, &dev)
        .with_context(|| format!("adapting on {}", a.data.display()))?;
    // The re-estimated statistics are what the output is for: it normalises by them even where
    // the input normalised each frame by its own.
    let out_cfg = gousm_model::net::GousmConfig {
        norm_stats: gousm_model::net::NormStats::Running,
        ..cfg.clone()
    };
    if cfg.norm_stats != out_cfg.norm_stats {
        eprintln!(
            "note: {} normalises each frame by its own statistics; {} uses the re-estimated ones",
            a.from,
            a.out.display()
        );
    }
    gousm_model::net::save(&a.out, &vm, &out_cfg)
        .with_context(|| format!("{}: cannot write", a.out.display()))?;
    eprintln!(
        "batch-norm statistics of {} re-estimated on {} crops of {} written to {}",
        a.from,
        a.crops,
        set.name,
        a.out.display()
    );
    Ok(())
}

/// `--from`: "default" (the embedded default weights) or a weights file.
fn weights_source(from: &str) -> gousm_model::net::WeightsSource {
    if from == "default" {
        gousm_model::net::WeightsSource::Embedded
    } else {
        gousm_model::net::WeightsSource::File(PathBuf::from(from))
    }
}

/// `WxH` as (width, height).
fn parse_size(s: &str) -> Result<(usize, usize)> {
    s.split_once('x')
        .and_then(|(w, h)| Some((w.parse::<usize>().ok()?, h.parse::<usize>().ok()?)))
        .with_context(|| format!("{s:?}: expected WxH, e.g. 512x256"))
}

fn run_quantize(a: QuantizeArgs) -> Result<()> {
    let (w, h) = parse_size(&a.size).with_context(|| format!("--size {}", a.size))?;
    let out = gousm_model::quant::calib::quantize_file(&a.weights, a.out.as_deref(), a.pairs, w, h)
        .with_context(|| format!("quantising {}", a.weights.display()))?;
    eprintln!(
        "int8 weights written to {} ({} synthetic {w}x{h} calibration pairs)",
        out.display(),
        a.pairs
    );
    Ok(())
}

fn main() -> std::process::ExitCode {
    let cli = Cli::parse();
    let r = match cli.cmd {
        Some(Cmd::Ablation(a)) => run_ablation(a),
        Some(Cmd::Validate(a)) => run_validate(a),
        Some(Cmd::Finetune(a)) => run_finetune(a),
        Some(Cmd::Quantize(a)) => run_quantize(a),
        Some(Cmd::AdaptBn(a)) => run_adapt_bn(a),
        None => run_train(cli.train),
    };
    match r {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("gousm-train: {e:#}");
            std::process::ExitCode::FAILURE
        }
    }
}
