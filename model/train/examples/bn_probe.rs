// Probe: batch-norm running statistics re-estimated on one domain's crops (train-mode forward
// passes, no optimiser step; momentum 0.1, so the last ~20 crops dominate). Not committed.
use gousm_model::net;
use gousm_model::rng::Rng;
use gousm_train::data::{self, AugmentConfig, Dataset};
use std::path::Path;

fn main() {
    let a: Vec<String> = std::env::args().collect();
    let (w, dir, n, out) = (&a[1], &a[2], a[3].parse::<usize>().unwrap(), &a[4]);
    let w = Path::new(w);
    let cfg = net::load_config(&net::config_path(w)).unwrap();
    let dev = candle_core::Device::Cpu;
    let (model, vm) = net::load_weights(w, &cfg, &dev).unwrap();
    let real = Dataset::folder(Path::new(dir.trim_start_matches("mix:"))).unwrap();
    let synth = Dataset::synthetic_rigs(
        gousm_model::synth::SynthConfig {
            max_disp: 192.0,
            clutter: 24,
            natural_textures: 0.5,
            ..Default::default()
        },
        &[[640, 192], [1248, 384]],
        7919,
        1000,
        true,
    )
    .unwrap();
    let mix = dir.starts_with("mix:");
    let aug = AugmentConfig {
        flip: 0.0,
        ..Default::default()
    };
    let mut rng = Rng::new(7);
    for k in 0..n {
        let s = if mix && k % 2 == 1 {
            synth.get(k).unwrap()
        } else {
            real.get(k % real.len()).unwrap()
        };
        let p = data::prepare(&s, Some((512, 256)), &aug, &mut rng);
        let l = net::rgb_to_tensor(&p.left, &dev).unwrap();
        let r = net::rgb_to_tensor(&p.right, &dev).unwrap();
        let _ = model.forward(&l, &r, 3, true).unwrap();
    }
    net::save(Path::new(out), &vm, &cfg).unwrap();
    eprintln!("wrote {out}");
}
