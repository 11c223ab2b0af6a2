//! The ablation of paper Table 6 on a fixed synthetic train/validation split with one budget:
//! Baseline (every pixel, no post-processing), Baseline+GOAPP, Baseline+GOAT, GOAT+GOAPP.
//!
//! Two trainings with the same config, seed and number of steps (`mask_mode = none` and
//! `goat`); each trained model is validated without and with GOAPP (the GOAPP mask comes from the
//! model's own prediction, as at run time). Metrics: Sec 5.1 (Abs Rel, Sq Rel, RMSE, RMSE log and
//! the delta thresholds on depth from the synthetic focal length and baseline; D1 and EPE on all,
//! non-occluded and occluded pixels, occlusion from the renderer's exact ray-cast mask).

use std::path::Path;

use crate::error::{ModelError, Result};
use crate::metrics::Report;
use crate::train::goat::MaskMode;
use crate::train::{Event, TrainConfig, Trainer};

/// One row of the table.
pub struct Row {
    pub name: String,
    pub report: Report,
}

fn f(v: Option<f64>) -> String {
    v.map_or("-".to_string(), |v| format!("{v:.4}"))
}

/// Markdown table of the rows (Table 6's columns, then EPE/D1 by region).
pub fn markdown(rows: &[Row]) -> String {
    let mut s = String::from(
        "| approach | Abs Rel | Sq Rel | RMSE | RMSE log | D1-all % | δ<1.25 | δ<1.25² | δ<1.25³ | EPE all | EPE noc | EPE occ | D1 noc % | D1 occ % |\n\
         |---|---|---|---|---|---|---|---|---|---|---|---|---|---|\n",
    );
    for r in rows {
        let (a, n, o) = (&r.report.all, &r.report.noc, &r.report.occ);
        s.push_str(&format!(
            "| {} | {} | {} | {} | {} | {:.3} | {} | {} | {} | {:.3} | {:.3} | {:.3} | {:.3} | {:.3} |\n",
            r.name,
            f(a.abs_rel),
            f(a.sq_rel),
            f(a.rmse),
            f(a.rmse_log),
            a.d1 * 100.0,
            f(a.a1),
            f(a.a2),
            f(a.a3),
            a.epe,
            n.epe,
            o.epe,
            n.d1 * 100.0,
            o.d1 * 100.0
        ));
    }
    s
}

/// Trains both variants under `out/{baseline,goat}` and returns the markdown table (with a
/// header naming the budget).
pub fn run(cfg: &TrainConfig, out: &Path, on: &mut dyn FnMut(&str, Event)) -> Result<String> {
    if cfg.data.train != "synthetic" || cfg.data.val != "synthetic" {
        return Err(ModelError::Invalid(format!(
            "the ablation runs on the synthetic split (data.train = data.val = \"synthetic\"), got train = \"{}\", val = \"{}\"",
            cfg.data.train, cfg.data.val
        )));
    }
    let mut rows = Vec::new();
    let mut secs = Vec::new();
    for (name, mode) in [("baseline", MaskMode::None), ("goat", MaskMode::Goat)] {
        let mut c = cfg.clone();
        c.mask_mode = mode;
        c.time_limit_s = 0;
        let dir = out.join(name);
        std::fs::create_dir_all(&dir).map_err(|e| ModelError::io(&dir, e))?;
        let mut t = Trainer::new(c, &dir)?;
        t.run(&mut |e| on(name, e))?;
        let v = t
            .validate()?
            .ok_or_else(|| ModelError::Invalid("validation set without ground truth".into()))?;
        secs.push(t.state.train_seconds);
        let (plain_name, post_name) = match mode {
            MaskMode::None => ("Baseline", "Baseline+GOAPP"),
            _ => ("Baseline+GOAT", "GOAT+GOAPP (GOUSM)"),
        };
        rows.push(Row {
            name: plain_name.into(),
            report: v.plain,
        });
        rows.push(Row {
            name: post_name.into(),
            report: v.goapp,
        });
    }
    // Table 6 order: Baseline, +GOAPP, +GOAT, GOAT+GOAPP
    let header = format!(
        "Ablation (paper Table 6) on synthetic scenes: {} training scenes {}x{}, {} validation scenes, \
         preset {}, {} epochs x {} steps, batch {}, crop {:?}, seed {}; training time baseline {:.0} s, GOAT {:.0} s.\n\n",
        cfg.data.synth_train,
        cfg.data.synth.width,
        cfg.data.synth.height,
        cfg.data.synth_val,
        cfg.net
            .as_ref()
            .map_or(cfg.preset.as_str(), |n| n.name.as_str()),
        cfg.epochs,
        if cfg.steps_per_epoch > 0 {
            cfg.steps_per_epoch.to_string()
        } else {
            "one pass".into()
        },
        cfg.batch,
        cfg.crop,
        cfg.seed,
        secs[0],
        secs[1]
    );
    Ok(header + &markdown(&rows))
}
