//! Point clouds from the synthetic world's exact disparity land on the world's known geometry,
//! and the PLY file reads back (header and binary data parsed here, independently of the writer).

use glam::{Mat3, Vec3};
use gousm_model::io::ply::{self, StereoRig};
use gousm_model::rng::Rng;
use gousm_model::synth::{Ground, Object, Scene, Shape, SynthConfig, render_scene, world};
use gousm_tests::read_ply;

const W: usize = 320;
const H: usize = 96;
const CAMERA_HEIGHT: f32 = 1.65;

fn config() -> SynthConfig {
    let d = SynthConfig::default();
    SynthConfig {
        width: W,
        height: H,
        // The default rig's field of view at this width: 370 px per 640 px.
        focal_px: d.focal_px * W as f32 / d.width as f32,
        camera_height_m: CAMERA_HEIGHT,
        ..d
    }
    .without_nuisance()
}

/// The ground plane and one axis-aligned box whose front face is the plane z = 14.5 m,
/// x in -1..1, y in -0.35..1.65 (the box stands on the ground; y is down).
fn scene() -> Scene {
    let mut rng = Rng::new(7);
    Scene {
        objects: vec![Object {
            shape: Shape::Cuboid {
                centre: Vec3::new(0.0, 0.65, 15.0),
                half: Vec3::new(1.0, 1.0, 0.5),
                rot: Mat3::IDENTITY,
            },
            material: world::random_material(&mut rng),
        }],
        ground: Some(Ground {
            height: CAMERA_HEIGHT,
            z_offset: 0.0,
            seed: 3,
        }),
        ..Scene::empty()
    }
}

#[test]
fn cloud_of_exact_disparity_lies_on_the_ground_and_the_box_face() {
    let cfg = config();
    let s = render_scene(&cfg, &scene(), 1);
    let rig = StereoRig::synthetic(W, H);
    assert_eq!(rig.focal_px, cfg.focal_px);
    assert_eq!(rig.baseline_m, cfg.baseline_m);
    let points = ply::cloud(&s.disparity, &s.left, &rig, f32::INFINITY).unwrap();
    let valid = s.disparity.data.iter().filter(|d| **d > 0.0).count();
    assert_eq!(points.len(), valid, "one point per pixel with a disparity");
    let (mut ground, mut face) = (0, 0);
    for p in &points {
        let [x, y, z] = p.xyz;
        // f32 rounding of d = fB/Z and back: relative error of a few 1e-7, i.e. well under a
        // millimetre per metre of depth.
        let tol = 2e-5 * z;
        if (y - CAMERA_HEIGHT).abs() <= tol {
            ground += 1;
        } else {
            assert!(
                (z - 14.5).abs() <= tol
                    && x.abs() <= 1.0 + tol
                    && (-0.35 - tol..=1.65 + tol).contains(&y),
                "point {:?} is neither on the ground (y = {CAMERA_HEIGHT}) nor on the box face",
                p.xyz
            );
            face += 1;
        }
    }
    // The face covers 2 m x 2 m at 14.5 m: about (185 * 2 / 14.5)^2 = 650 pixels.
    assert!((550..750).contains(&face), "{face} points on the box face");
    assert!(ground > W * H / 4, "{ground} ground points");
    // Colours are the left image's.
    let first = s.disparity.data.iter().position(|d| *d > 0.0).unwrap();
    assert_eq!(points[0].rgb, s.left.as_raw()[first * 3..first * 3 + 3]);
}

#[test]
fn the_road_comes_out_at_the_camera_height_in_a_drive() {
    // A drive keeps the ego lane clear: the middle of the bottom rows sees the road, about 6.4 m
    // ahead, where the lane spans about 100 px around the image centre.
    let cfg = config();
    let rig = StereoRig::synthetic(W, H);
    let drive = gousm_model::synth::Drive::new(cfg, 5);
    for frame in [0, 40] {
        let s = drive.frame(frame);
        for v in H - 4..H {
            for u in 0..W {
                let d = s.disparity.get(u, v);
                let [_, y, z] = rig.point(u as f32, v as f32, d).unwrap();
                let on_ground = (y - CAMERA_HEIGHT).abs() <= 2e-5 * z;
                if (120..200).contains(&u) {
                    assert!(
                        on_ground,
                        "frame {frame} ({u}, {v}): y = {y} m at z = {z} m"
                    );
                } else {
                    // Anything else there stands on the road: above it.
                    assert!(
                        on_ground || y < CAMERA_HEIGHT,
                        "({u}, {v}): y = {y} below the road"
                    );
                }
            }
        }
    }
}

#[test]
fn ply_file_reads_back_exactly() {
    let cfg = config();
    let s = render_scene(&cfg, &scene(), 2);
    let rig = StereoRig::synthetic(W, H);
    let points = ply::cloud(&s.disparity, &s.left, &rig, 50.0).unwrap();
    assert!(points.iter().all(|p| p.xyz[2] <= 50.0));
    let dir = std::env::temp_dir().join(format!("gousm-ply-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("cloud.ply");
    ply::write_ply(&path, &points).unwrap();
    let back = read_ply(&std::fs::read(&path).unwrap());
    assert_eq!(back, points);
    let e = ply::write_ply(dir.join("no/such/dir.ply"), &points).unwrap_err();
    assert!(e.to_string().contains("dir.ply"), "{e}");
}
