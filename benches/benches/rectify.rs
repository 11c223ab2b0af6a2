//! Rectification of an unrectified 1248x384 RGB pair (KITTI-like lenses: about 0.5 degree of
//! relative rotation, radial-tangential distortion): building the remap tables (once per
//! calibration) and remapping one pair, the two cameras on two threads (`rectify_pair`, what a
//! camera process calls) and one after the other on one thread.
//!
//! `cargo bench -p gousm-benches --bench rectify`

use criterion::{Criterion, black_box, criterion_group};
use gousm_model::rectify::{Camera, DMat3, DVec3, Distortion, Rectifier, StereoCalib};

const W: usize = 1248;
const H: usize = 384;

fn calib() -> StereoCalib {
    let cam = |f: f64, cx: f64, cy: f64, k1: f64| Camera {
        k: DMat3::from_cols(
            DVec3::new(f, 0.0, 0.0),
            DVec3::new(0.0, f * 1.003, 0.0),
            DVec3::new(cx, cy, 1.0),
        ),
        dist: Distortion {
            k1,
            k2: 0.2,
            p1: 2e-3,
            p2: 1.4e-3,
            k3: -0.07,
        },
    };
    StereoCalib {
        left: cam(721.0, 625.0, 190.0, -0.37),
        right: cam(725.0, 618.0, 194.0, -0.36),
        extrinsics: Some((
            DMat3::from_rotation_z(0.0186)
                * DMat3::from_rotation_y(-0.0308)
                * DMat3::from_rotation_x(0.0085),
            DVec3::new(-0.537, 0.0048, -0.0125),
        )),
        image_size: Some((W, H)),
        rectified_size: None,
        rectification: None,
        source: "bench".into(),
        size_field: "size".into(),
    }
}

fn bench(c: &mut Criterion) {
    let cal = calib();
    c.bench_function("rectify tables 1248x384 (once per calibration)", |b| {
        b.iter(|| Rectifier::new(black_box(&cal), (W, H)).expect("tables"))
    });
    let rect = Rectifier::new(&cal, (W, H)).expect("tables");
    let left: Vec<u8> = (0..W * H * 3).map(|i| (i * 7 % 251) as u8).collect();
    let right: Vec<u8> = (0..W * H * 3).map(|i| (i * 13 % 241) as u8).collect();
    let (mut lo, mut ro) = (vec![0u8; W * H * 3], vec![0u8; W * H * 3]);
    c.bench_function("rectify_pair 1248x384 RGB (2 threads)", |b| {
        b.iter(|| {
            rect.rectify_pair(black_box(&left), black_box(&right), 3, &mut lo, &mut ro)
                .expect("pair")
        })
    });
    let (lt, rt) = rect.tables();
    c.bench_function("rectify pair 1248x384 RGB (1 thread)", |b| {
        b.iter(|| {
            lt.remap(black_box(&left), 3, &mut lo).expect("left");
            rt.remap(black_box(&right), 3, &mut ro).expect("right");
        })
    });
    c.bench_function("copy of a 1248x384 RGB pair (memory floor)", |b| {
        b.iter(|| {
            lo.copy_from_slice(black_box(&left));
            ro.copy_from_slice(black_box(&right));
        })
    });
}

criterion_group! {
    name = benches;
    config = Criterion::default().sample_size(30).measurement_time(std::time::Duration::from_secs(3));
    targets = bench
}
fn main() {
    println!("{}", gousm_benches::where_run());
    benches();
    Criterion::default().configure_from_args().final_summary();
}
