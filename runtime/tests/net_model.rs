//! The network behind the forward stage: weights saved by the model crate load through the
//! runtime's model choice, every anytime stage has the size the contract gives, and the values
//! equal the network's own forward pass.

use candle_core::{Device, Tensor};
use gousm_model::net::{self, GousmConfig};
use gousm_model::quant::Precision;
use gousm_runtime::frame::FrameFormat;
use gousm_runtime::model::ModelChoice;

/// A deterministic planar CHW pair in [0, 1] (the right view a shifted pattern of the left).
fn planar_pair(w: usize, h: usize) -> (Vec<f32>, Vec<f32>) {
    let pattern = |shift: usize| -> Vec<f32> {
        (0..3 * w * h)
            .map(|i| ((i * 37 + shift) % 101) as f32 / 100.0)
            .collect()
    };
    (pattern(0), pattern(3))
}

#[test]
fn saved_weights_load_and_match_the_network() {
    let dir = std::env::temp_dir().join(format!("gousm-runtime-net-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("tiny.safetensors");
    let cfg = GousmConfig::tiny();
    let (reference, vm) = net::build(&cfg, 5, &Device::Cpu).unwrap();
    net::save(&path, &vm, &cfg).unwrap();

    let (w, h) = (40usize, 24usize);
    let choice =
        ModelChoice::from_flags(Some(path.clone()), false, "edge", false, Precision::F32).unwrap();
    let mut model = choice
        .load(FrameFormat {
            width: w,
            height: h,
        })
        .unwrap();
    assert!(model.describe().contains("tiny"), "{}", model.describe());
    let (left, right) = planar_pair(w, h);
    let mut out = vec![0.0f32; w * h];
    let l = Tensor::from_slice(&left, (1, 3, h, w), &Device::Cpu).unwrap();
    let r = Tensor::from_slice(&right, (1, 3, h, w), &Device::Cpu).unwrap();
    let want = reference.forward(&l, &r, 3, false).unwrap();
    for (stage, f) in [(0usize, 8usize), (1, 4), (2, 2), (3, 1)] {
        let (sw, sh) = model.forward(&left, &right, w, h, stage, &mut out).unwrap();
        assert_eq!((sw, sh), (w.div_ceil(f), h.div_ceil(f)), "stage {stage}");
        let v = want[stage].flatten_all().unwrap().to_vec1::<f32>().unwrap();
        assert_eq!(&out[..sw * sh], &v[..], "stage {stage}");
    }
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn unreadable_weights_are_a_clear_error() {
    let dir = std::env::temp_dir().join(format!("gousm-runtime-net-bad-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("w.safetensors");
    std::fs::write(&path, b"not safetensors").unwrap();
    let choice =
        ModelChoice::from_flags(Some(path.clone()), false, "edge", false, Precision::F32).unwrap();
    let e = choice
        .load(FrameFormat {
            width: 32,
            height: 32,
        })
        .err()
        .unwrap();
    assert!(e.to_string().contains("w.safetensors"), "{e}");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn the_embedded_default_weights_run_without_any_file() {
    let choice = ModelChoice::Net {
        weights: net::WeightsSource::Embedded,
        preset: "paper".into(), // ignored: the embedded weights carry their config
        precision: Precision::F32,
    };
    let (w, h) = (64usize, 32usize);
    let mut model = choice
        .load(FrameFormat {
            width: w,
            height: h,
        })
        .unwrap();
    assert!(
        model.describe().contains("embedded"),
        "{}",
        model.describe()
    );
    let left: Vec<f32> = (0..3 * w * h)
        .map(|i| ((i * 13) % 29) as f32 / 28.0)
        .collect();
    let mut out = vec![f32::NAN; w * h];
    let (sw, sh) = model.forward(&left, &left, w, h, 3, &mut out).unwrap();
    assert_eq!((sw, sh), (w, h));
    assert!(out.iter().all(|d| d.is_finite() && *d >= 0.0));
}

#[test]
fn int8_precision_reaches_the_forward_stage() {
    // The runtime's int8 model is the quantised network, with stage sizes as the contract says,
    // and its disparity close to the f32 network's on the same (random) weights.
    let (w, h) = (48usize, 32usize);
    let load = |precision| {
        ModelChoice::from_flags(None, true, "tiny", false, precision)
            .unwrap()
            .load(FrameFormat {
                width: w,
                height: h,
            })
            .unwrap()
    };
    let (mut f32m, mut int8m) = (load(Precision::F32), load(Precision::Int8));
    assert!(int8m.describe().contains("int8"), "{}", int8m.describe());
    let (left, right) = planar_pair(w, h);
    let (mut a, mut b) = (vec![0.0f32; w * h], vec![0.0f32; w * h]);
    for stage in 0..4 {
        let sa = f32m.forward(&left, &right, w, h, stage, &mut a).unwrap();
        let sb = int8m.forward(&left, &right, w, h, stage, &mut b).unwrap();
        assert_eq!(sa, sb, "stage {stage}");
        let n = sa.0 * sa.1;
        let mean_abs = a[..n]
            .iter()
            .zip(&b[..n])
            .map(|(x, y)| (x - y).abs())
            .sum::<f32>()
            / n as f32;
        let scale = a[..n].iter().map(|x| x.abs()).sum::<f32>() / n as f32;
        assert!(
            mean_abs <= 0.1 * scale.max(1.0),
            "stage {stage}: {mean_abs} vs {scale}"
        );
    }
}
