//! The occlusion mask derived from the exact left disparity (paper Eq 7-8, `occlusion` module)
//! against the exact ray-cast occlusion of the synthetic world.

use glam::Vec3;
use gousm_model::occlusion::{OcclusionParams, occlusion_mask};
use gousm_model::rng::Rng;
use gousm_model::synth::{self, Object, Scene, Shape, SynthConfig};
use gousm_model::{DisparityMap, Mask};

/// Confusion counts over pixels with a ground-truth value.
#[derive(Default, Debug, Clone, Copy)]
struct Confusion {
    tp: u64,
    fp: u64,
    fn_: u64,
}

impl Confusion {
    fn add(&mut self, disp: &DisparityMap, truth: &Mask, ours: &Mask) {
        for i in 0..disp.data.len() {
            if disp.data[i] <= 0.0 {
                continue;
            }
            match (truth.data[i] != 0, ours.data[i] != 0) {
                (true, true) => self.tp += 1,
                (false, true) => self.fp += 1,
                (true, false) => self.fn_ += 1,
                _ => {}
            }
        }
    }
    fn f1(&self) -> f64 {
        2.0 * self.tp as f64 / (2 * self.tp + self.fp + self.fn_).max(1) as f64
    }
}

fn test_rig() -> SynthConfig {
    SynthConfig {
        max_disp: 64.0,
        ..SynthConfig::sized(320, 96).without_nuisance()
    }
}

/// The running-minimum shortcut the issue warns against: occluded whenever any pixel to the right
/// projects at or left of this one.
fn shortcut_mask(disp: &DisparityMap) -> Mask {
    let mut m = Mask::new(disp.width, disp.height);
    for y in 0..disp.height {
        let mut min_x = f32::INFINITY;
        for u in (0..disp.width).rev() {
            let d = disp.get(u, y);
            if d <= 0.0 {
                continue;
            }
            let x = u as f32 - d;
            m.set(u, y, u8::from(x < 0.0 || x >= min_x));
            min_x = min_x.min(x);
        }
    }
    m
}

fn f1_over_scenes(params: &OcclusionParams, seeds: std::ops::Range<u64>) -> (f64, f64) {
    let cfg = test_rig();
    let (mut ours, mut shortcut) = (Confusion::default(), Confusion::default());
    for seed in seeds {
        let s = synth::render_pair(&cfg, seed);
        let mut m = Mask::new(cfg.width, cfg.height);
        occlusion_mask(&s.disparity, params, &mut m);
        ours.add(&s.disparity, &s.occlusion, &m);
        shortcut.add(&s.disparity, &s.occlusion, &shortcut_mask(&s.disparity));
    }
    (ours.f1(), shortcut.f1())
}

#[test]
fn f1_against_ray_cast_over_50_scenes() {
    let (f1, shortcut) = f1_over_scenes(&OcclusionParams::default(), 1000..1050);
    println!(
        "occlusion F1 over 50 synthetic scenes: z-buffer {f1:.4}, running-minimum shortcut {shortcut:.4}"
    );
    assert!(f1 >= 0.95, "F1 {f1}");
    assert!(f1 > shortcut, "z-buffer {f1} vs shortcut {shortcut}");
}

/// A 0.15 m pole 6 m away in front of a wall 30 m away, nothing else.
fn pole_scene() -> Scene {
    let mut rng = Rng::new(9);
    let mut scene = Scene::empty();
    let wall = Shape::Rect {
        centre: Vec3::new(0.0, 0.0, 30.0),
        a: Vec3::X,
        b: Vec3::Y,
        ha: 60.0,
        hb: 40.0,
    };
    let pole = Shape::Pole {
        x: 0.4,
        z: 6.0,
        radius: 0.075,
        y_top: -10.0,
        y_bottom: 10.0,
    };
    for shape in [wall, pole] {
        scene.objects.push(Object {
            shape,
            material: synth::world::random_material(&mut rng),
        });
    }
    scene
}

#[test]
fn thin_pole_equals_ray_cast_but_for_boundary_pixels() {
    let cfg = test_rig();
    let s = synth::render_scene(&cfg, &pole_scene(), 0);
    let (w, h) = (cfg.width, cfg.height);
    let mut m = Mask::new(w, h);
    occlusion_mask(&s.disparity, &OcclusionParams::default(), &mut m);
    let truth = &s.occlusion;
    // Boundary: a horizontal neighbour differs in the true mask or by more than 1 px of disparity.
    let boundary = |x: usize, y: usize| {
        [x.wrapping_sub(1), x + 1].iter().any(|&n| {
            n < w
                && (truth.get(n, y) != truth.get(x, y)
                    || (s.disparity.get(n, y) - s.disparity.get(x, y)).abs() > 1.0)
        })
    };
    let mut hidden_band = 0;
    for y in 0..h {
        for x in 0..w {
            if truth.get(x, y) != 0 && x as f32 >= s.disparity.get(x, y) {
                hidden_band += 1;
            }
            if m.get(x, y) != truth.get(x, y) {
                assert!(
                    boundary(x, y),
                    "({x}, {y}): ours {} truth {}",
                    m.get(x, y),
                    truth.get(x, y)
                );
            }
        }
    }
    // The pole really hides a band (about 4-5 px per row at this rig), and the shortcut marks more.
    assert!(hidden_band >= 3 * h, "hidden band of {hidden_band} pixels");
    let shortcut = shortcut_mask(&s.disparity);
    let count = |m: &Mask| m.data.iter().filter(|&&v| v != 0).count();
    assert!(
        count(&shortcut) > count(&m) + 5 * h,
        "{} vs {}",
        count(&shortcut),
        count(&m)
    );
}

/// The chosen footprint (sub-cells) and margin against the alternatives, on scenes other than the
/// 50 of the F1 test. `cargo test -p gousm-tests --test occlusion_vs_raycast -- --ignored --nocapture`
#[test]
#[ignore = "parameter sweep, about a minute; run by hand"]
fn parameter_sweep_default_is_within_a_hair_of_the_best() {
    let mut best = 0.0f64;
    let mut default_f1 = 0.0;
    for subcells in [1, 2, 4] {
        for margin in [0.0, 0.25, 0.5, 1.0, 2.0] {
            let p = OcclusionParams { subcells, margin };
            let (f1, shortcut) = f1_over_scenes(&p, 2000..2040);
            println!("| {subcells} | {margin} | {f1:.4} | {shortcut:.4} |");
            best = best.max(f1);
            if p == OcclusionParams::default() {
                default_f1 = f1;
            }
        }
    }
    assert!(
        default_f1 >= best - 0.005,
        "default {default_f1} best {best}"
    );
}
