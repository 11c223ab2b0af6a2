//! The synthetic world through its public API: exact GT invariants over many scenes and drive
//! frames, the file round trip of a rendered pair, and the photometric consistency that the
//! paper's Table 1 relies on.

use glam::Vec3;
use gousm_model::io;
use gousm_model::synth::{self, Drive, Ground, Material, Object, Scene, Shape, SynthConfig};

fn rig() -> SynthConfig {
    SynthConfig {
        width: 160,
        height: 64,
        focal_px: 120.0,
        baseline_m: 0.54,
        max_disp: 48.0,
        ..SynthConfig::default()
    }
}

/// Every rendered GT pixel satisfies: 0 <= d <= max_disp, sky (d = 0) unmasked, and u - d < 0
/// implies masked (left-exclusive); the mask is 1 exactly on the exclusive pixels plus the
/// occluded ones, and the exclusive pixels are exactly those with u - d < 0.
fn check_invariants(s: &synth::StereoSample, cfg: &SynthConfig) -> (usize, usize) {
    let (mut excl, mut occ) = (0, 0);
    for v in 0..cfg.height {
        for u in 0..cfg.width {
            let d = s.disparity.get(u, v);
            let m = s.occlusion.get(u, v);
            assert!(
                d.is_finite() && (0.0..=cfg.max_disp + 1e-3).contains(&d),
                "{d}"
            );
            if d == 0.0 {
                assert_eq!(m, 0, "sky pixel ({u},{v}) masked");
            } else if (u as f32) - d < 0.0 {
                assert_eq!(m, 1, "exclusive pixel ({u},{v}) d={d} not masked");
                excl += 1;
            } else {
                occ += m as usize;
            }
        }
    }
    (excl, occ)
}

#[test]
fn pairs_and_drive_frames_keep_the_gt_invariants() {
    let cfg = rig();
    let (mut excl, mut occ) = (0, 0);
    for seed in 0..5 {
        let (e, o) = check_invariants(&synth::render_pair(&cfg, seed), &cfg);
        excl += e;
        occ += o;
    }
    let drive = Drive::new(cfg.clone(), 77);
    for i in [0u64, 3, 250, 10_000] {
        let (e, o) = check_invariants(&drive.frame(i), &cfg);
        excl += e;
        occ += o;
    }
    assert!(excl > 100 && occ > 100, "{excl} {occ}");
}

#[test]
fn drive_is_random_access_across_instances() {
    let cfg = rig();
    let a = Drive::new(cfg.clone(), 9).frame(123);
    let b = Drive::new(cfg, 9).frame(123);
    assert_eq!(a.left, b.left);
    assert_eq!(a.right, b.right);
    assert_eq!(a.disparity, b.disparity);
    assert_eq!(a.occlusion, b.occlusion);
}

/// On a drive (rig moved forward along the road), the ground row disparity is still the
/// analytic B (v - cy) / h wherever the ground is seen.
#[test]
fn ground_rows_of_a_drive_frame_follow_the_plane_formula() {
    let cfg = rig();
    let s = Drive::new(cfg.clone(), 1).frame(40);
    let cy = (cfg.height as f32 - 1.0) / 2.0;
    let mut ground = 0;
    for v in 0..cfg.height {
        let expect = cfg.baseline_m * (v as f32 - cy) / cfg.camera_height_m;
        for u in 0..cfg.width {
            let d = s.disparity.get(u, v);
            if expect > 0.0 && (d - expect).abs() <= 1e-4 * expect {
                ground += 1;
            }
        }
    }
    // The road and verges fill much of the lower half.
    assert!(ground > cfg.width * cfg.height / 5, "{ground}");
}

#[test]
fn rendered_pair_survives_the_file_formats() {
    let cfg = rig();
    let s = synth::render_pair(&cfg, 21);
    let dir = std::env::temp_dir().join(format!("gousm-synth-world-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    io::write_disparity_png(dir.join("d.png"), &s.disparity).unwrap();
    io::write_mask_png(dir.join("m.png"), &s.occlusion).unwrap();
    let d = io::read_disparity(dir.join("d.png")).unwrap();
    for (a, b) in d.data.iter().zip(&s.disparity.data) {
        assert!((a - b).abs() <= 0.5 / 256.0 + 1e-6);
        assert_eq!(*a == 0.0, *b == 0.0);
    }
    assert_eq!(io::read_mask_png(dir.join("m.png")).unwrap(), s.occlusion);
    let _ = std::fs::remove_dir_all(&dir);
}

/// A box in front of a textured wall, no nuisance: warping the right view with the GT
/// disparity reproduces the left view within a grey level or two where the mask is 0, and
/// fails badly where it is 1.
#[test]
fn gt_warp_reproduces_left_only_where_visible() {
    let cfg = rig().without_nuisance();
    let mut scene = Scene::empty();
    let textured = |seed: u32, c0: [f32; 3], c1: [f32; 3], scale: f32| Material {
        pattern: synth::Pattern::Noise,
        c0: Vec3::from_array(c0),
        c1: Vec3::from_array(c1),
        scale,
        dir: Vec3::X,
        detail: 0.3,
        seed,
    };
    scene.objects.push(Object {
        shape: Shape::Rect {
            centre: Vec3::new(0.0, 0.0, 12.0),
            a: Vec3::X,
            b: Vec3::Y,
            ha: 100.0,
            hb: 100.0,
        },
        material: textured(1, [0.1, 0.2, 0.8], [0.9, 0.9, 0.2], 0.6),
    });
    scene.objects.push(Object {
        shape: Shape::aligned_box(Vec3::new(-0.6, -0.5, 3.0), Vec3::new(0.4, 1.0, 3.5)),
        material: textured(2, [0.8, 0.1, 0.1], [0.2, 0.9, 0.3], 0.2),
    });
    scene.ground = Some(Ground {
        height: cfg.camera_height_m,
        z_offset: 0.0,
        seed: 4,
    });
    let s = synth::render_scene(&cfg, &scene, 0);
    let mut t = synth::Table1::default();
    t.add(&s.left, &s.right, &s.disparity, &s.occlusion);
    let (occ, noc) = (t.occluded.mean(), t.non_occluded.mean());
    assert!(t.occluded.pixels > 200, "{}", t.occluded.pixels);
    assert!(
        noc < 2.0,
        "visible pixels reconstruct with mean error {noc}"
    );
    assert!(occ > 15.0, "occluded pixels reconstruct too well: {occ}");
}
