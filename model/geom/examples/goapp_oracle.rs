//! How well GOAPP (paper Alg 2) fills occluded pixels from correct neighbours: on held-out
//! synthetic scenes of both runtime rigs, the exact disparity on every visible pixel and 0 on
//! the occluded ones, then GOAPP (`N` = 10) on the exact occlusion mask and on the mask that
//! `occlusion_mask` derives from the exact disparity. Prints D1 on the occluded pixels: the
//! floor of what GOAPP can do there, against the network's own (`gousm-train validate`).
//!
//! `cargo run --release -p gousm-geom --example goapp_oracle [SCENES]` (default 20 per rig).

use gousm_geom::goapp::{DEFAULT_NEIGHBOURS, goapp};
use gousm_geom::metrics::Evaluator;
use gousm_geom::occlusion::{OcclusionParams, occlusion_mask};
use gousm_geom::plane::Mask;
use gousm_geom::synth::{SynthConfig, render_pair};

/// The seeds of the held-out scenes (disjoint from the training world's).
const FIRST_SEED: u64 = 3_000_000;

fn main() {
    let scenes: u64 = match std::env::args().nth(1).map(|a| a.parse()) {
        None => 20,
        Some(Ok(n)) if n > 0 => n,
        Some(_) => {
            eprintln!("goapp_oracle: SCENES must be a positive whole number");
            std::process::exit(2);
        }
    };
    for (w, h) in [(640, 192), (1248, 384)] {
        let cfg = SynthConfig::sized(w, h);
        let (mut exact_mask, mut derived_mask) = (Evaluator::default(), Evaluator::default());
        let (mut occluded, mut total) = (0usize, 0usize);
        for i in 0..scenes {
            let s = render_pair(&cfg, FIRST_SEED + i);
            let (gt, occ) = (&s.disparity, &s.occlusion);
            occluded += occ.data.iter().filter(|&&m| m != 0).count();
            total += occ.data.len();
            // The exact disparity where visible; nothing known where occluded.
            let mut known = gt.clone();
            for (d, &m) in known.data.iter_mut().zip(&occ.data) {
                if m != 0 {
                    *d = 0.0;
                }
            }
            let mut filled = known.clone();
            goapp(&mut filled, occ, DEFAULT_NEIGHBOURS);
            exact_mask.add(&filled, gt, occ, None).expect("one size");
            let mut mask = Mask::new(w, h);
            occlusion_mask(gt, &OcclusionParams::default(), &mut mask);
            let mut filled = known;
            goapp(&mut filled, &mask, DEFAULT_NEIGHBOURS);
            derived_mask.add(&filled, gt, occ, None).expect("one size");
        }
        println!(
            "{w}x{h}, {scenes} scenes: {:.1} % of the pixels occluded; D1 on them after GOAPP: \
             exact mask {:.1} %, mask derived from the exact disparity {:.1} %",
            100.0 * occluded as f64 / total as f64,
            100.0 * exact_mask.report().occ.d1,
            100.0 * derived_mask.report().occ.d1
        );
    }
}
