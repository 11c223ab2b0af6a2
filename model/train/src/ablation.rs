//! The ablation of paper Table 6 on a fixed synthetic train/validation split with one budget:
//! Baseline (every pixel, no post-processing), Baseline+GOAPP, Baseline+GOAT, GOAT+GOAPP.
//!
//! Two trainings with the same config, seed and number of steps (`mask_mode = none` and
//! `goat`); each trained model is validated without and with GOAPP (the GOAPP mask comes from the
//! model's own prediction, as at run time). Metrics: Sec 5.1 (Abs Rel, Sq Rel, RMSE, RMSE log and
//! the delta thresholds on depth from the synthetic focal length and baseline; D1 and EPE on all,
//! non-occluded and occluded pixels, occlusion from the renderer's exact ray-cast mask).
//!
//! [`run_seeds`] repeats the pair of trainings for several seeds (network initialisation, sample
//! order, augmentation and the scenes all follow the seed) and reports the mean and the sample
//! standard deviation of each row's headline figures: one seed cannot tell a 0.3-point effect.

use std::path::Path;

use crate::goat::MaskMode;
use crate::{Event, TrainConfig, Trainer};
use gousm_model::error::{ModelError, Result};
use gousm_model::metrics::Report;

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
    let (rows, secs) = run_rows(cfg, out, on)?;
    Ok(header(cfg, &secs) + &markdown(&rows))
}

/// The ablation for every seed of `seeds` (runs under `out/seed-S/`): each seed's table, then the
/// mean and spread over the seeds ([`summary`]).
pub fn run_seeds(
    cfg: &TrainConfig,
    seeds: &[u64],
    out: &Path,
    on: &mut dyn FnMut(&str, Event),
) -> Result<String> {
    if seeds.is_empty() {
        return Err(ModelError::Invalid("ablation over zero seeds".into()));
    }
    let mut all = Vec::new();
    let mut text = String::new();
    for &seed in seeds {
        let mut c = cfg.clone();
        c.seed = seed;
        let (rows, secs) = run_rows(&c, &out.join(format!("seed-{seed}")), on)?;
        text += &format!(
            "### Seed {seed}\n\n{}{}\n",
            header(&c, &secs),
            markdown(&rows)
        );
        all.push(rows);
    }
    Ok(format!(
        "### Mean and sample standard deviation over {} seeds ({seeds:?})\n\n{}\n{text}",
        seeds.len(),
        summary(&all)
    ))
}

/// Mean and sample standard deviation (`n - 1`; 0 for one seed) of `values`.
pub fn mean_std(values: &[f64]) -> (f64, f64) {
    let n = values.len() as f64;
    let mean = values.iter().sum::<f64>() / n;
    if values.len() < 2 {
        return (mean, 0.0);
    }
    let var = values.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / (n - 1.0);
    (mean, var.sqrt())
}

/// Markdown table of mean +- std over seeds of D1 (all, noc, occ) and EPE (all, noc, occ) per row
/// name; `per_seed[k]` are the rows of seed `k`, in the same order for every seed.
pub fn summary(per_seed: &[Vec<Row>]) -> String {
    let mut s = String::from(
        "| approach | D1-all % | D1 noc % | D1 occ % | EPE all | EPE noc | EPE occ |\n\
         |---|---|---|---|---|---|---|\n",
    );
    let Some(first) = per_seed.first() else {
        return s;
    };
    let metrics: [fn(&Report) -> f64; 6] = [
        |r| r.all.d1 * 100.0,
        |r| r.noc.d1 * 100.0,
        |r| r.occ.d1 * 100.0,
        |r| r.all.epe,
        |r| r.noc.epe,
        |r| r.occ.epe,
    ];
    for (i, row) in first.iter().enumerate() {
        s.push_str(&format!("| {} |", row.name));
        for m in metrics {
            let v: Vec<f64> = per_seed.iter().map(|rows| m(&rows[i].report)).collect();
            let (mean, sd) = mean_std(&v);
            s.push_str(&format!(" {mean:.2} ± {sd:.2} |"));
        }
        s.push('\n');
    }
    s
}

/// Trains both variants and returns the four rows and the two training times.
fn run_rows(
    cfg: &TrainConfig,
    out: &Path,
    on: &mut dyn FnMut(&str, Event),
) -> Result<(Vec<Row>, Vec<f64>)> {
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
    Ok((rows, secs))
}

/// The line above a table: data, budget, seed and training times.
fn header(cfg: &TrainConfig, secs: &[f64]) -> String {
    format!(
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
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn summary_is_mean_and_sample_std_per_row() {
        let (m, sd) = mean_std(&[1.0, 2.0, 6.0]);
        assert!((m - 3.0).abs() < 1e-12);
        assert!((sd - 7f64.sqrt()).abs() < 1e-12); // ((4 + 1 + 9) / 2)^0.5
        assert_eq!(mean_std(&[4.0]), (4.0, 0.0));
        let row = |name: &str, d1: f64, epe: f64| {
            let mut r = Report::default();
            r.all.d1 = d1;
            r.occ.epe = epe;
            Row {
                name: name.into(),
                report: r,
            }
        };
        let t = summary(&[
            vec![row("Baseline", 0.50, 10.0), row("GOAT", 0.40, 8.0)],
            vec![row("Baseline", 0.54, 14.0), row("GOAT", 0.42, 8.0)],
        ]);
        let lines: Vec<&str> = t.lines().collect();
        assert_eq!(lines.len(), 4, "{t}");
        // Baseline: D1 52 +- 2.83 (std of 50, 54), EPE occ 12 +- 2.83
        assert!(lines[2].starts_with("| Baseline | 52.00 ± 2.83 |"), "{t}");
        assert!(lines[2].ends_with("| 12.00 ± 2.83 |"), "{t}");
        assert!(lines[3].starts_with("| GOAT | 41.00 ± 1.41 |"), "{t}");
    }
}
