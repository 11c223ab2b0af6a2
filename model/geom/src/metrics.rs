//! Evaluation metrics of the paper (Sec 5.1), each over all valid, non-occluded and occluded pixels.
//!
//! Disparity: D1 (error > 3 px *and* > 5 % of the ground truth, the KITTI 2015 outlier), EPE (mean
//! absolute error, px), bad-2 and bad-3 (error > 2 / > 3 px). Shares are fractions in [0, 1].
//!
//! Depth (Godard et al.'s KITTI protocol, as the paper's Tables 2 and 6): depth = f·B/d in metres,
//! both prediction and ground truth clamped to [[`MIN_DEPTH`], [`MAX_DEPTH`]] = [1e-3, 80] m (a
//! prediction of 0 or less becomes 80 m); Abs Rel = mean |z - z*| / z*, Sq Rel = mean (z - z*)² / z*,
//! RMSE = sqrt(mean (z - z*)²), RMSE log = sqrt(mean (ln z - ln z*)²), a1/a2/a3 = share of pixels with
//! max(z/z*, z*/z) below 1.25, 1.25², 1.25³. Depth metrics need the focal length (px) and baseline (m);
//! without them they are `None`.
//!
//! Valid pixels: ground truth finite and > 0. A non-finite prediction counts as disparity 0.

use serde::Serialize;

use crate::error::{GeomError, Result};
use crate::plane::{DisparityMap, Mask};

pub const MAX_DEPTH: f64 = 80.0;
pub const MIN_DEPTH: f64 = 1e-3;

#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize)]
pub struct RegionMetrics {
    pub d1: f64,
    pub epe: f64,
    pub bad2: f64,
    pub bad3: f64,
    pub abs_rel: Option<f64>,
    pub sq_rel: Option<f64>,
    pub rmse: Option<f64>,
    pub rmse_log: Option<f64>,
    pub a1: Option<f64>,
    pub a2: Option<f64>,
    pub a3: Option<f64>,
    /// Number of pixels the figures are over.
    pub n: u64,
}

#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize)]
pub struct Report {
    pub all: RegionMetrics,
    pub noc: RegionMetrics,
    pub occ: RegionMetrics,
}

/// Sums over one region; merged across images by adding (so a dataset's figures are pixel-weighted,
/// as KITTI's are).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Accumulator {
    n: u64,
    d1: u64,
    bad2: u64,
    bad3: u64,
    abs_err: f64,
    abs_rel: f64,
    sq_rel: f64,
    sq: f64,
    sq_log: f64,
    a: [u64; 3],
}

fn depth(focal_baseline: f64, d: f64) -> f64 {
    if d > 0.0 {
        (focal_baseline / d).clamp(MIN_DEPTH, MAX_DEPTH)
    } else {
        MAX_DEPTH
    }
}

impl Accumulator {
    pub fn add(&mut self, pred: f32, gt: f32, focal_baseline: Option<f64>) {
        let p = if pred.is_finite() { pred as f64 } else { 0.0 };
        let g = gt as f64;
        let e = (p - g).abs();
        self.n += 1;
        self.abs_err += e;
        self.d1 += u64::from(e > 3.0 && e > 0.05 * g);
        self.bad2 += u64::from(e > 2.0);
        self.bad3 += u64::from(e > 3.0);
        if let Some(fb) = focal_baseline {
            let (z, zg) = (depth(fb, p), depth(fb, g));
            let dz = z - zg;
            self.abs_rel += dz.abs() / zg;
            self.sq_rel += dz * dz / zg;
            self.sq += dz * dz;
            self.sq_log += (z.ln() - zg.ln()).powi(2);
            let ratio = (z / zg).max(zg / z);
            for (k, t) in [1.25f64, 1.25 * 1.25, 1.25 * 1.25 * 1.25]
                .iter()
                .enumerate()
            {
                self.a[k] += u64::from(ratio < *t);
            }
        }
    }

    pub fn merge(&mut self, o: &Accumulator) {
        self.n += o.n;
        self.d1 += o.d1;
        self.bad2 += o.bad2;
        self.bad3 += o.bad3;
        self.abs_err += o.abs_err;
        self.abs_rel += o.abs_rel;
        self.sq_rel += o.sq_rel;
        self.sq += o.sq;
        self.sq_log += o.sq_log;
        for k in 0..3 {
            self.a[k] += o.a[k];
        }
    }

    pub fn finish(&self, with_depth: bool) -> RegionMetrics {
        let n = self.n.max(1) as f64;
        let depth = |v: f64| (with_depth && self.n > 0).then_some(v);
        RegionMetrics {
            d1: self.d1 as f64 / n,
            epe: self.abs_err / n,
            bad2: self.bad2 as f64 / n,
            bad3: self.bad3 as f64 / n,
            abs_rel: depth(self.abs_rel / n),
            sq_rel: depth(self.sq_rel / n),
            rmse: depth((self.sq / n).sqrt()),
            rmse_log: depth((self.sq_log / n).sqrt()),
            a1: depth(self.a[0] as f64 / n),
            a2: depth(self.a[1] as f64 / n),
            a3: depth(self.a[2] as f64 / n),
            n: self.n,
        }
    }
}

/// Accumulates all / non-occluded / occluded regions over one or many images.
#[derive(Clone, Debug, Default)]
pub struct Evaluator {
    pub all: Accumulator,
    pub noc: Accumulator,
    pub occ: Accumulator,
    with_depth: bool,
}

impl Evaluator {
    /// `calib`: (focal length in px, baseline in m) for the depth metrics.
    pub fn add(
        &mut self,
        pred: &DisparityMap,
        gt: &DisparityMap,
        occ: &Mask,
        calib: Option<(f32, f32)>,
    ) -> Result<()> {
        if !pred.same_size(gt) || !occ.same_size(gt) {
            return Err(GeomError::Shape(format!(
                "prediction {}x{}, ground truth {}x{}, occlusion mask {}x{}",
                pred.width, pred.height, gt.width, gt.height, occ.width, occ.height
            )));
        }
        let fb = calib.map(|(f, b)| f as f64 * b as f64);
        self.with_depth = fb.is_some();
        for ((&p, &g), &m) in pred.data.iter().zip(&gt.data).zip(&occ.data) {
            if !(g.is_finite() && g > 0.0) {
                continue;
            }
            self.all.add(p, g, fb);
            if m != 0 {
                self.occ.add(p, g, fb);
            } else {
                self.noc.add(p, g, fb);
            }
        }
        Ok(())
    }

    pub fn report(&self) -> Report {
        Report {
            all: self.all.finish(self.with_depth),
            noc: self.noc.finish(self.with_depth),
            occ: self.occ.finish(self.with_depth),
        }
    }
}

/// Metrics of one prediction; `occ` splits non-occluded from occluded pixels.
pub fn evaluate(
    pred: &DisparityMap,
    gt: &DisparityMap,
    occ: &Mask,
    calib: Option<(f32, f32)>,
) -> Result<Report> {
    let mut e = Evaluator::default();
    e.add(pred, gt, occ, calib)?;
    Ok(e.report())
}

impl Report {
    /// Markdown table: one row per region.
    pub fn to_markdown(&self) -> String {
        let f = |v: Option<f64>| v.map_or("-".to_string(), |v| format!("{v:.4}"));
        let mut s = String::from(
            "| region | n | D1 % | EPE px | bad-2 % | bad-3 % | Abs Rel | Sq Rel | RMSE m | RMSE log | δ<1.25 | δ<1.25² | δ<1.25³ |\n|---|---|---|---|---|---|---|---|---|---|---|---|---|\n",
        );
        for (name, r) in [("all", &self.all), ("noc", &self.noc), ("occ", &self.occ)] {
            s += &format!(
                "| {name} | {} | {:.2} | {:.3} | {:.2} | {:.2} | {} | {} | {} | {} | {} | {} | {} |\n",
                r.n,
                100.0 * r.d1,
                r.epe,
                100.0 * r.bad2,
                100.0 * r.bad3,
                f(r.abs_rel),
                f(r.sq_rel),
                f(r.rmse),
                f(r.rmse_log),
                f(r.a1),
                f(r.a2),
                f(r.a3)
            );
        }
        s
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn plane(v: &[f32]) -> DisparityMap {
        DisparityMap::from_vec(v.len(), 1, v.to_vec()).unwrap()
    }

    #[test]
    fn disparity_metrics_by_hand() {
        // errors: 0.5, 2.5, 3.5 (gt 100: 3.5 < 5 % -> not D1), 4 (gt 20: D1), gt 0 ignored.
        let gt = plane(&[10.0, 10.0, 100.0, 20.0, 0.0]);
        let pred = plane(&[10.5, 7.5, 103.5, 24.0, 5.0]);
        let occ = Mask::from_vec(5, 1, vec![0, 0, 1, 1, 1]).unwrap();
        let r = evaluate(&pred, &gt, &occ, None).unwrap();
        assert_eq!(r.all.n, 4);
        assert!((r.all.epe - (0.5 + 2.5 + 3.5 + 4.0) / 4.0).abs() < 1e-12);
        assert_eq!(r.all.d1, 0.25);
        assert_eq!(r.all.bad2, 0.75);
        assert_eq!(r.all.bad3, 0.5);
        assert_eq!((r.noc.n, r.occ.n), (2, 2));
        assert_eq!(r.noc.epe, 1.5);
        assert_eq!(r.occ.d1, 0.5);
        assert_eq!(r.all.abs_rel, None);
    }

    #[test]
    fn depth_metrics_by_hand() {
        // f*B = 100: gt depths 10 m and 50 m; predictions 12.5 m and 40 m; a zero prediction -> 80 m.
        let gt = plane(&[10.0, 2.0, 1.0]);
        let pred = plane(&[8.0, 2.5, 0.0]);
        let occ = Mask::new(3, 1);
        let r = evaluate(&pred, &gt, &occ, Some((100.0, 1.0))).unwrap().all;
        let (z, zg) = ([12.5f64, 40.0, 80.0], [10.0f64, 50.0, 80.0]);
        let abs_rel = (0..3).map(|i| (z[i] - zg[i]).abs() / zg[i]).sum::<f64>() / 3.0;
        let sq_rel = (0..3).map(|i| (z[i] - zg[i]).powi(2) / zg[i]).sum::<f64>() / 3.0;
        let rmse = ((2.5f64 * 2.5 + 100.0) / 3.0).sqrt();
        let rmse_log = (((1.25f64).ln().powi(2) * 2.0) / 3.0).sqrt();
        assert!((r.abs_rel.unwrap() - abs_rel).abs() < 1e-12);
        assert!((r.sq_rel.unwrap() - sq_rel).abs() < 1e-12);
        assert!((r.rmse.unwrap() - rmse).abs() < 1e-12);
        assert!((r.rmse_log.unwrap() - rmse_log).abs() < 1e-9);
        // ratios 1.25, 1.25, 1: only the exact one is strictly below 1.25; all below 1.5625.
        assert!((r.a1.unwrap() - 1.0 / 3.0).abs() < 1e-12);
        assert_eq!(r.a2, Some(1.0));
        assert_eq!(r.a3, Some(1.0));
    }

    #[test]
    fn gt_beyond_80_m_is_capped() {
        let gt = plane(&[0.5]); // 200 m at f*B = 100 -> 80 m
        let pred = plane(&[1.25]); // 80 m
        let r = evaluate(&pred, &gt, &Mask::new(1, 1), Some((100.0, 1.0)))
            .unwrap()
            .all;
        assert_eq!(r.abs_rel, Some(0.0));
    }

    #[test]
    fn size_mismatch_is_an_error_and_merge_is_pixel_weighted() {
        let e = evaluate(&plane(&[1.0]), &plane(&[1.0, 2.0]), &Mask::new(2, 1), None);
        assert!(e.unwrap_err().to_string().contains("1x1"));
        let mut ev = Evaluator::default();
        ev.add(&plane(&[1.0]), &plane(&[2.0]), &Mask::new(1, 1), None)
            .unwrap();
        ev.add(
            &plane(&[4.0, 4.0, 4.0]),
            &plane(&[4.0; 3]),
            &Mask::new(3, 1),
            None,
        )
        .unwrap();
        assert_eq!(ev.report().all.epe, 0.25);
        assert!(ev.report().to_markdown().contains("| all | 4 |"));
    }
}
