//! Unit tests of the synthetic world against analytic ground truth.

use glam::Vec3;

use super::render::{Rig, occlusion_by_right_ray};
use super::*;

/// Small rig for tests: 160x64, f = 100 px, B = 0.5 m.
fn small() -> SynthConfig {
    SynthConfig {
        width: 160,
        height: 64,
        focal_px: 100.0,
        baseline_m: 0.5,
        max_disp: 64.0,
        clutter: 10,
        ..SynthConfig::default()
    }
}

fn flat(c: [f32; 3]) -> Material {
    Material::flat(Vec3::from_array(c))
}

fn wall(z: f32) -> Object {
    Object {
        shape: Shape::Rect {
            centre: Vec3::new(0.0, 0.0, z),
            a: Vec3::X,
            b: Vec3::Y,
            ha: 1000.0,
            hb: 1000.0,
        },
        material: Material {
            pattern: Pattern::Noise,
            c0: Vec3::splat(0.1),
            c1: Vec3::splat(0.9),
            scale: 0.5,
            dir: Vec3::X,
            detail: 0.2,
            seed: 3,
        },
    }
}

#[test]
fn render_pair_is_deterministic_and_seed_dependent() {
    let cfg = small();
    let a = render_pair(&cfg, 11);
    let b = render_pair(&cfg, 11);
    assert_eq!(a.left, b.left);
    assert_eq!(a.right, b.right);
    assert_eq!(a.disparity, b.disparity);
    assert_eq!(a.occlusion, b.occlusion);
    let c = render_pair(&cfg, 12);
    assert_ne!(a.left, c.left);
    assert_ne!(a.disparity, c.disparity);
}

#[test]
fn drive_frames_are_random_access_and_move_forward() {
    let cfg = small();
    let d1 = Drive::new(cfg.clone(), 5);
    let d2 = Drive::new(cfg.clone(), 5);
    let late = d1.frame(37);
    let _ = d2.frame(0);
    let again = d2.frame(37);
    assert_eq!(late.left, again.left);
    assert_eq!(late.disparity, again.disparity);
    assert_eq!(late.occlusion, again.occlusion);
    assert_ne!(d1.frame(36).left, late.left);
    // Every object of frame 37 that was generated in a chunk also present at frame 36 is the
    // same object, `drive_speed_m` nearer.
    let s36 = d1.scene(36);
    let s37 = d1.scene(37);
    let step = cfg.drive_speed_m;
    let mut matched = 0;
    for o in &s37.objects {
        let back = o.shape.translated(Vec3::new(0.0, 0.0, step));
        if s36.objects.iter().any(|p| {
            (p.shape.aabb().min - back.aabb().min).abs().max_element() < 1e-3
                && p.material == o.material
        }) {
            matched += 1;
        }
    }
    assert!(
        matched * 10 >= s37.objects.len() * 8,
        "{matched} of {}",
        s37.objects.len()
    );
}

/// Only the ground: d(v) = B (v - cy) / h below the horizon, 0 (sky) above; the mask is 1
/// exactly where u - d < 0.
#[test]
fn ground_plane_rows_have_the_analytic_disparity() {
    let cfg = small();
    let mut scene = Scene::empty();
    scene.ground = Some(Ground {
        height: 1.65,
        z_offset: 0.0,
        seed: 1,
    });
    let s = render_scene(&cfg, &scene, 0);
    let cy = (cfg.height as f32 - 1.0) / 2.0;
    for v in 0..cfg.height {
        for u in 0..cfg.width {
            let d = s.disparity.get(u, v);
            let expect = if v as f32 > cy {
                cfg.baseline_m * (v as f32 - cy) / 1.65
            } else {
                0.0
            };
            assert!(
                (d - expect).abs() <= 1e-5 * expect.max(1.0),
                "({u},{v}) {d} vs {expect}"
            );
            let m = s.occlusion.get(u, v);
            assert_eq!(m, (expect > 0.0 && (u as f32) - d < 0.0) as u8, "({u},{v})");
        }
    }
}

/// A fronto-parallel box face at depth Z has d = f B / Z over its whole interior.
#[test]
fn fronto_parallel_box_has_constant_disparity() {
    let cfg = small();
    let mut scene = Scene::empty();
    let z0 = 7.3;
    scene.objects.push(Object {
        shape: Shape::aligned_box(Vec3::new(-1.0, -0.8, z0), Vec3::new(1.2, 0.6, z0 + 2.0)),
        material: flat([0.5, 0.4, 0.3]),
    });
    let s = render_scene(&cfg, &scene, 0);
    let (cx, cy, f) = (
        (cfg.width as f32 - 1.0) / 2.0,
        (cfg.height as f32 - 1.0) / 2.0,
        cfg.focal_px,
    );
    let expect = f * cfg.baseline_m / z0;
    let mut n = 0;
    for v in 0..cfg.height {
        for u in 0..cfg.width {
            let x = (u as f32 - cx) / f * z0;
            let y = (v as f32 - cy) / f * z0;
            let inside = x > -1.0 + 1e-3 && x < 1.2 - 1e-3 && y > -0.8 + 1e-3 && y < 0.6 - 1e-3;
            let outside = !(-1.0 - 1e-3..=1.2 + 1e-3).contains(&x)
                || !(-0.8 - 1e-3..=0.6 + 1e-3).contains(&y);
            let d = s.disparity.get(u, v);
            if inside {
                assert!((d - expect).abs() < 1e-4, "({u},{v}) {d}");
                n += 1;
            } else if outside && y.abs() < 0.5 {
                // Rows the box spans: beside the front face only the side face or sky.
                assert!(d < expect + 1e-4);
            }
        }
    }
    assert!(n > 200);
}

/// A thin fronto-parallel pole (width w) at Z1 in front of a wall at Z2: the hidden band on
/// the wall is exactly as wide as the pole (in pixels, f w / Z1) and sits d1 - d2 to the left
/// of it, and the left border band u < d2 is exclusive. Checked pixel by pixel.
#[test]
fn thin_pole_hides_a_band_exactly_as_wide_as_the_pole() {
    let cfg = small();
    let (f, b) = (cfg.focal_px, cfg.baseline_m);
    let cx = (cfg.width as f32 - 1.0) / 2.0;
    let (z1, z2, x0, w) = (2.5f32, 10.0f32, 0.031f32, 0.2f32);
    let mut scene = Scene::empty();
    scene.objects.push(wall(z2));
    scene.objects.push(Object {
        shape: Shape::Rect {
            centre: Vec3::new(x0 + 0.5 * w, 0.0, z1),
            a: Vec3::X,
            b: Vec3::Y,
            ha: 0.5 * w,
            hb: 100.0,
        },
        material: flat([0.9, 0.1, 0.1]),
    });
    let s = render_scene(&cfg, &scene, 0);
    let (d1, d2) = (f * b / z1, f * b / z2);
    let u0 = cx + f * x0 / z1;
    let u1 = cx + f * (x0 + w) / z1;
    let band = (u0 - (d1 - d2), u1 - (d1 - d2));
    for v in 0..cfg.height {
        let mut hidden = 0;
        for u in 0..cfg.width {
            let uf = u as f32;
            let on_pole = uf >= u0 && uf <= u1;
            let d = s.disparity.get(u, v);
            assert!(
                (d - if on_pole { d1 } else { d2 }).abs() < 1e-4,
                "({u},{v}) {d}"
            );
            let expect = if on_pole {
                0
            } else {
                (uf < d2 || (uf > band.0 && uf < band.1)) as u8
            };
            assert_eq!(s.occlusion.get(u, v), expect, "({u},{v})");
            hidden += (!on_pole && uf >= d2 && s.occlusion.get(u, v) == 1) as usize;
        }
        // The band: 8 px, as the pole (f w / Z1 = 8 px).
        assert_eq!(hidden, 8, "row {v}");
    }
}

/// The exact mask agrees with an independent test: cast the right-camera ray through the
/// sub-pixel position (u - d, v) and check that it reaches the same depth.
#[test]
fn occlusion_mask_agrees_with_right_ray_depth_test() {
    let cfg = small();
    let mut checked = 0usize;
    let mut disagree = 0usize;
    let drive = Drive::new(cfg.clone(), 3);
    let scenes = (0..10)
        .map(|seed| scene_for_seed(&cfg, seed))
        .chain([5, 50, 500, 5000].map(|i| drive.scene(i)));
    for (seed, scene) in scenes.enumerate() {
        let seed = seed as u64;
        let s = render_scene(&cfg, &scene, seed);
        let rig = Rig::new(&cfg, &scene);
        for v in 0..cfg.height {
            for u in 0..cfg.width {
                let d = s.disparity.get(u, v);
                if d == 0.0 {
                    assert_eq!(s.occlusion.get(u, v), 0);
                    continue;
                }
                if (u as f32) - d < 0.0 {
                    assert_eq!(s.occlusion.get(u, v), 1);
                    continue;
                }
                checked += 1;
                let reference = occlusion_by_right_ray(&rig, u, v, d);
                disagree += (reference != s.occlusion.get(u, v)) as usize;
            }
        }
    }
    assert!(checked > 50000);
    // Measured: 0 of 112k (10 pairs, 4 drive frames). Only pixels whose ray grazes a
    // silhouette within f32 rounding may differ.
    assert!(disagree * 10000 <= checked, "{disagree} of {checked}");
}

#[test]
fn disparities_never_exceed_max_disp_and_sky_is_unmasked() {
    for max_disp in [16.0f32, 64.0] {
        let cfg = SynthConfig {
            max_disp,
            ..small()
        };
        for seed in 0..4 {
            let s = render_pair(&cfg, seed);
            let mut valid = 0;
            for (i, &d) in s.disparity.data.iter().enumerate() {
                assert!(d.is_finite() && d >= 0.0 && d <= max_disp + 1e-3, "{d}");
                if d == 0.0 {
                    assert_eq!(s.occlusion.data[i], 0);
                } else {
                    valid += 1;
                }
            }
            assert!(valid > s.disparity.data.len() / 3);
        }
    }
}

/// Warping the clean right view with GT reproduces the left view on visible pixels and fails
/// on occluded ones.
#[test]
fn gt_warp_is_photometrically_consistent_only_where_visible() {
    let cfg = small().without_nuisance();
    let t = table1(&cfg, 100, 4);
    let (occ, noc) = (t.occluded.mean(), t.non_occluded.mean());
    assert!(t.occluded.pixels > 500 && t.non_occluded.pixels > 10000);
    assert!(noc < 3.0, "non-occluded mean error {noc}");
    assert!(occ > 5.0 * noc && occ > 10.0, "occluded {occ} vs {noc}");
}

/// Nuisance changes only the right view.
#[test]
fn nuisance_touches_only_the_right_view() {
    let cfg = small();
    let a = render_pair(&cfg, 3);
    let b = render_pair(&cfg.clone().without_nuisance(), 3);
    assert_eq!(a.left, b.left);
    assert_eq!(a.disparity, b.disparity);
    assert_eq!(a.occlusion, b.occlusion);
    assert_ne!(a.right, b.right);
}

#[test]
fn supersampling_keeps_the_ground_truth() {
    let cfg = small();
    let a = render_pair(&cfg, 9);
    let b = render_pair(
        &SynthConfig {
            supersample: 2,
            ..cfg.clone()
        },
        9,
    );
    assert_eq!(a.disparity, b.disparity);
    assert_eq!(a.occlusion, b.occlusion);
    assert_ne!(a.left, b.left);
}

#[test]
fn config_validation_and_serde() {
    assert!(SynthConfig::default().validate().is_ok());
    let bad = [
        SynthConfig {
            width: 0,
            ..small()
        },
        SynthConfig {
            focal_px: -1.0,
            ..small()
        },
        SynthConfig {
            max_disp: f32::NAN,
            ..small()
        },
        SynthConfig {
            supersample: 0,
            ..small()
        },
    ];
    for c in bad {
        let e = c.validate().unwrap_err().to_string();
        assert!(e.contains("synth:"), "{e}");
    }
    let json = serde_json::to_string(&small()).unwrap();
    let back: SynthConfig = serde_json::from_str(&json).unwrap();
    assert_eq!(back, small());
    let partial: SynthConfig = serde_json::from_str(r#"{"width": 320}"#).unwrap();
    assert_eq!(partial.width, 320);
    assert_eq!(partial.height, SynthConfig::default().height);
}

/// A box reaching nearer than the max-disparity depth is cut there: its cut face has exactly
/// d = max_disp, and the mask still agrees with the right-ray reference everywhere.
#[test]
fn objects_nearer_than_max_disp_are_clipped_at_the_near_plane() {
    let cfg = small();
    let z_clip = cfg.min_depth_m();
    let mut scene = scene_for_seed(&cfg, 2);
    scene.objects.push(Object {
        shape: Shape::aligned_box(
            Vec3::new(-0.9, -0.3, -1.0),
            Vec3::new(-0.2, 0.8, z_clip + 1.5),
        ),
        material: flat([0.3, 0.6, 0.9]),
    });
    let s = render_scene(&cfg, &scene, 0);
    let rig = Rig::new(&cfg, &scene);
    let (cx, cy, f) = (
        (cfg.width as f32 - 1.0) / 2.0,
        (cfg.height as f32 - 1.0) / 2.0,
        cfg.focal_px,
    );
    let mut cut = 0;
    for v in 0..cfg.height {
        for u in 0..cfg.width {
            let d = s.disparity.get(u, v);
            assert!(d <= cfg.max_disp * (1.0 + 1e-6), "{d}");
            let (x, y) = ((u as f32 - cx) / f * z_clip, (v as f32 - cy) / f * z_clip);
            if x > -0.9 + 1e-3 && x < -0.2 - 1e-3 && y > -0.3 + 1e-3 && y < 0.8 - 1e-3 {
                assert!((d - cfg.max_disp).abs() < 1e-3, "({u},{v}) {d}");
                cut += 1;
            }
            if d > 0.0 && (u as f32) >= d {
                assert_eq!(
                    s.occlusion.get(u, v),
                    occlusion_by_right_ray(&rig, u, v, d),
                    "({u},{v})"
                );
            }
        }
    }
    assert!(cut > 100, "{cut}");
}

/// Rooms: every pixel has a finite depth inside the room (no sky), large textureless regions
/// exist at finite depth, the exact mask agrees with the right-ray test, the GT warp is
/// photometrically consistent where visible, and the street scenes of a world with rooms are
/// those of the same seeds without them.
#[test]
fn rooms_have_finite_depth_everywhere_plain_walls_and_exact_ground_truth() {
    let cfg = SynthConfig {
        indoor: 0.5,
        plain_walls: 1.0,
        ..small()
    };
    let street = SynthConfig {
        indoor: 0.0,
        ..cfg.clone()
    };
    let (mut rooms, mut streets) = (0, 0);
    let (mut checked, mut disagree, mut plain) = (0usize, 0usize, 0usize);
    for seed in 0..16 {
        let scene = scene_for_seed(&cfg, seed);
        if scene.ground.is_some() {
            streets += 1;
            assert_eq!(scene, scene_for_seed(&street, seed));
            continue;
        }
        rooms += 1;
        let s = render_scene(&cfg.clone().without_nuisance(), &scene, seed);
        let rig = Rig::new(&cfg, &scene);
        let far = cfg.focal_px * cfg.baseline_m / 40.0; // no room is deeper than 19 m + near
        for v in 0..cfg.height {
            for u in 0..cfg.width {
                let d = s.disparity.get(u, v);
                assert!(d >= far && d <= cfg.max_disp + 1e-3, "({u},{v}) d = {d}");
                // textureless: the 3x3 neighbourhood has one colour
                if u > 0 && v > 0 && u + 1 < cfg.width && v + 1 < cfg.height {
                    let c = s.left.get_pixel(u as u32, v as u32);
                    plain += usize::from((0..9).all(|k| {
                        let (x, y) = (u + k % 3 - 1, v + k / 3 - 1);
                        s.left.get_pixel(x as u32, y as u32) == c
                    }));
                }
                if (u as f32) - d >= 0.0 {
                    checked += 1;
                    let reference = occlusion_by_right_ray(&rig, u, v, d);
                    disagree += (reference != s.occlusion.get(u, v)) as usize;
                }
            }
        }
    }
    assert!(
        rooms >= 4 && streets >= 4,
        "{rooms} rooms, {streets} streets"
    );
    assert!(checked > 20000);
    assert!(disagree * 10000 <= checked, "{disagree} of {checked}");
    // plain walls and ceilings show as large uniform regions
    let pixels = rooms * cfg.width * cfg.height;
    assert!(
        plain * 10 > pixels,
        "{plain} of {pixels} pixels in uniform 3x3 blocks"
    );
    // GT warp: consistent where visible, not where occluded
    let t = table1(&cfg.clone().without_nuisance(), 0, 16);
    assert!(t.non_occluded.mean() < 3.0, "{}", t.non_occluded.mean());
}
