//! How much of the depth-edge error an upsampling that picks the right 1/8 neighbour could
//! remove: stage 0 bilinearly upsampled, stage 0 with each pixel given the value of the one of
//! its 3x3 coarse neighbours nearest the ground truth (the oracle), and stage 3, all by region.
//! `cargo run --release -p gousm-train --example upsample_oracle -- CONFIG.toml WEIGHTS`
use anyhow::Context;
use gousm_model::net::{self, WeightsSource, rgb_to_tensor};
use gousm_model::ops::stage_to_full;
use gousm_model::plane::DisparityMap;
use gousm_train::regions::{Region, RegionBreakdown};

fn main() -> anyhow::Result<()> {
    let a: Vec<String> = std::env::args().collect();
    let [_, config, weights] = &a[..] else {
        anyhow::bail!("usage: upsample_oracle CONFIG.toml WEIGHTS.safetensors");
    };
    let text = std::fs::read_to_string(config).with_context(|| format!("{config}: cannot read"))?;
    let cfg: gousm_train::TrainConfig =
        toml::from_str(&text).with_context(|| format!("{config}: not a training config"))?;
    let w = std::path::PathBuf::from(weights);
    let ncfg = net::load_config(&net::config_path(&w))?;
    let dev = gousm_train::Device::Cpu;
    let (model, _) = WeightsSource::File(w).load(&ncfg, &dev)?;
    let (_, val) = gousm_train::datasets(&cfg)?;
    let val = val.context("the config has no validation set")?;
    let mut b = [
        RegionBreakdown::default(),
        RegionBreakdown::default(),
        RegionBreakdown::default(),
    ];
    for i in 0..val.len() {
        let s = val.get(i)?;
        let (Some(gt), Some(occ)) = (s.gt.as_ref(), s.occ.clone()) else {
            anyhow::bail!("sample {i}: no exact ground truth (use the synthetic set)");
        };
        let l = rgb_to_tensor(&s.left, &dev)?;
        let r = rgb_to_tensor(&s.right, &dev)?;
        let (h, wd) = (gt.height, gt.width);
        let st = model.forward(&l, &r, 3, false)?;
        let up0 = net::tensor_to_disparity(&stage_to_full(&st[0], h, wd)?)?;
        let s3 = net::tensor_to_disparity(&stage_to_full(&st[3], h, wd)?)?;
        let c = st[0].squeeze(0)?.squeeze(0)?;
        let (ch, cw) = c.dims2()?;
        let cv: Vec<f32> = c.flatten_all()?.to_vec1()?;
        let mut oracle = DisparityMap::new(wd, h);
        for y in 0..h {
            for x in 0..wd {
                let g = gt.get(x, y);
                let (cy, cx) = ((y / 8) as isize, (x / 8) as isize);
                let mut best = up0.get(x, y);
                for dy in -1..=1 {
                    for dx in -1..=1 {
                        let (yy, xx) = (cy + dy, cx + dx);
                        if yy < 0 || xx < 0 || yy >= ch as isize || xx >= cw as isize {
                            continue;
                        }
                        let v = cv[yy as usize * cw + xx as usize];
                        if (v - g).abs() < (best - g).abs() {
                            best = v;
                        }
                    }
                }
                oracle.set(x, y, best);
            }
        }
        b[0].add(&up0, gt, &occ, &s.left)?;
        b[1].add(&oracle, gt, &occ, &s.left)?;
        b[2].add(&s3, gt, &occ, &s.left)?;
    }
    for (name, x) in ["stage 0 bilinear", "stage 0 3x3 oracle", "stage 3"]
        .iter()
        .zip(&b)
    {
        print!("{name}: D1-all {:.2} %", x.d1_all());
        for r in Region::ALL {
            let (_, d1, pts) = x.region(r);
            print!(" | {} {d1:.1} % ({pts:.2} pts)", r.name());
        }
        println!();
    }
    Ok(())
}
