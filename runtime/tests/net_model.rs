//! The network behind the forward stage: weights saved by the model crate load through the
//! runtime's model choice, every anytime stage has the size the contract gives, and the values
//! equal the network's own forward pass; in both precisions the pipeline publishes the
//! confidence the model crate computes offline for the same frame and weights.

use std::time::Duration;

use candle_core::{Device, Tensor};
use gousm_model::confidence::{ConfidenceParams, confidence_map_with_mask, confidence_to_gray};
use gousm_model::net::{self, WeightsSource};
use gousm_model::occlusion::{OcclusionParams, occlusion_mask};
use gousm_model::quant::Precision;
use gousm_model::{DisparityMap, Mask};
use gousm_runtime::frame::{FrameFormat, FrameSlot, rgb8_to_planar};
use gousm_runtime::inproc::{FirstFrames, PacedSource};
use gousm_runtime::model::{ForwardBuffers, ModelChoice, StereoInput};
use gousm_runtime::pipeline::{Pipeline, PipelineConfig, SinkFactory, SourceFactory};
use gousm_runtime::post::GousmRefine;

mod common;

/// A deterministic planar CHW 8-bit pair (the right view a shifted pattern of the left).
fn planar_pair(w: usize, h: usize) -> (Vec<u8>, Vec<u8>) {
    let pattern = |shift: usize| -> Vec<u8> {
        (0..3 * w * h)
            .map(|i| ((i * 37 + shift) % 101 * 2) as u8)
            .collect()
    };
    (pattern(0), pattern(3))
}

/// The network's `(1, 3, h, w)` input of planar 8-bit values: `v / 255`, as
/// `gousm_model::net::rgb_to_tensor` scales them.
fn input_tensor(v: &[u8], w: usize, h: usize) -> Tensor {
    let f: Vec<f32> = v.iter().map(|&x| x as f32 * (1.0 / 255.0)).collect();
    Tensor::from_vec(f, (1, 3, h, w), &Device::Cpu).unwrap()
}

/// Tiny random weights saved in a fresh folder `tag` (seed `seed`), the network itself, and
/// the runtime's f32 model of that file for `w x h` frames; the caller removes the folder.
fn tiny_saved(
    tag: &str,
    seed: u64,
    (w, h): (usize, usize),
) -> (
    std::path::PathBuf,
    gousm_model::net::Gousm,
    Box<dyn gousm_runtime::model::DepthModel>,
) {
    let dir = std::env::temp_dir().join(format!("gousm-runtime-{tag}-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("tiny.safetensors");
    let reference = common::tiny_weights(&path, seed);
    let choice =
        ModelChoice::from_flags(Some(path.clone()), false, "edge", false, Precision::F32).unwrap();
    let model = choice
        .load(FrameFormat {
            width: w,
            height: h,
        })
        .unwrap();
    (dir, reference, model)
}

#[test]
fn saved_weights_load_and_match_the_network() {
    let (w, h) = (40usize, 24usize);
    let (dir, reference, mut model) = tiny_saved("net", 5, (w, h));
    assert!(model.describe().contains("tiny"), "{}", model.describe());
    let (left, right) = planar_pair(w, h);
    let mut out = ForwardBuffers::new(w, h);
    let (l, r) = (input_tensor(&left, w, h), input_tensor(&right, w, h));
    let want = reference.forward(&l, &r, 3, false).unwrap();
    for (stage, f) in [(0usize, 8usize), (1, 4), (2, 2), (3, 1)] {
        let (sw, sh) = model
            .forward(
                StereoInput::new(&left, &right, w, h).unwrap(),
                stage,
                out.out(),
            )
            .unwrap();
        assert_eq!((sw, sh), (w.div_ceil(f), h.div_ceil(f)), "stage {stage}");
        let v = want[stage].flatten_all().unwrap().to_vec1::<f32>().unwrap();
        assert_eq!(&out.disparity[..sw * sh], &v[..], "stage {stage}");
        assert!(
            out.confidence.iter().all(|c| (0.0..=1.0).contains(c)),
            "stage {stage}: confidence outside [0, 1]"
        );
    }
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn consecutive_frames_of_other_content_and_size_match_the_network() {
    // The model converts each frame into the input tensors of the previous one, in place:
    // frames of other content and of another size give the network's own outputs. (The int8
    // model's activations kept between frames are tested in the model crate.)
    let (dir, reference, mut model) = tiny_saved("seq", 6, (40, 24));
    let shifted = |(l, r): (Vec<u8>, Vec<u8>)| (r, l);
    let frames = [
        (40usize, 24usize, planar_pair(40, 24)),
        (40, 24, shifted(planar_pair(40, 24))),
        (48, 32, planar_pair(48, 32)),
        // not a multiple of 8: the network pads, and its outputs are views of padded ones
        (44, 26, planar_pair(44, 26)),
        (40, 24, planar_pair(40, 24)),
    ];
    for (k, (w, h, (left, right))) in frames.iter().enumerate() {
        let (w, h) = (*w, *h);
        let mut out = ForwardBuffers::new(w, h);
        let (sw, sh) = model
            .forward(StereoInput::new(left, right, w, h).unwrap(), 3, out.out())
            .unwrap();
        let (l, r) = (input_tensor(left, w, h), input_tensor(right, w, h));
        let want = reference.forward(&l, &r, 3, false).unwrap();
        let v = want[3].flatten_all().unwrap().to_vec1::<f32>().unwrap();
        assert_eq!(&out.disparity[..sw * sh], &v[..], "frame {k} ({w}x{h})");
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
    let left: Vec<u8> = (0..3 * w * h).map(|i| ((i * 13) % 29 * 9) as u8).collect();
    let mut out = ForwardBuffers::new(w, h);
    out.disparity.fill(f32::NAN);
    out.confidence.fill(f32::NAN);
    let (sw, sh) = model
        .forward(StereoInput::new(&left, &left, w, h).unwrap(), 3, out.out())
        .unwrap();
    assert_eq!((sw, sh), (w, h));
    assert!(out.disparity.iter().all(|d| d.is_finite() && *d >= 0.0));
    assert!(out.confidence.iter().all(|c| (0.0..=1.0).contains(c)));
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
    let (mut fa, mut fb) = (ForwardBuffers::new(w, h), ForwardBuffers::new(w, h));
    for stage in 0..4 {
        let input = StereoInput::new(&left, &right, w, h).unwrap();
        let sa = f32m.forward(input, stage, fa.out()).unwrap();
        let sb = int8m.forward(input, stage, fb.out()).unwrap();
        assert_eq!(sa, sb, "stage {stage}");
        // both precisions give a confidence, and not a constant one
        for c in [&fa.confidence, &fb.confidence] {
            assert!(c.iter().all(|v| (0.0..=1.0).contains(v)), "stage {stage}");
            assert!(
                c.iter().any(|v| *v != c[0]),
                "stage {stage}: constant confidence"
            );
        }
        let (a, b) = (&fa.disparity, &fb.disparity);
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

/// The confidence `gousm infer` would write for this frame, computed offline with the model
/// crate alone: the network's own forward pass, the occlusion mask of its full-resolution
/// disparity, `confidence_map_with_mask` with the default parameters, 8 bits.
fn offline_confidence(
    net: &dyn net::StereoNet,
    left: &[u8],
    right: &[u8],
    (w, h): (usize, usize),
) -> (Vec<u8>, Vec<u8>) {
    let (l, r) = (input_tensor(left, w, h), input_tensor(right, w, h));
    let params = ConfidenceParams::default();
    let (stages, conf) = net.infer_with_confidence(&l, &r, 3, params.kind).unwrap();
    let d = stages[3].flatten_all().unwrap().to_vec1::<f32>().unwrap();
    let disp = DisparityMap::from_vec(w, h, d).unwrap();
    let mut mask = Mask::new(w, h);
    occlusion_mask(&disp, &OcclusionParams::default(), &mut mask);
    let c = confidence_map_with_mask(&conf, &stages, &disp, Some(&mask), &params).unwrap();
    (confidence_to_gray(&c).into_raw(), mask.data)
}

/// Runs the real pipeline (network, occlusion mask, GOAPP) over three frames of the pair.
fn pipeline_outputs(
    precision: Precision,
    f: FrameFormat,
    (l, r): (Vec<u8>, Vec<u8>),
) -> Vec<(u64, Vec<u8>, Vec<u8>)> {
    let choice = ModelChoice::Net {
        weights: WeightsSource::Embedded,
        preset: "edge".into(), // ignored: the embedded weights carry their config
        precision,
    };
    let model = choice.load(f).unwrap();
    // (frame id, published confidence, mask) of the first frames.
    let keep = FirstFrames::new(3, |s: &FrameSlot| {
        (
            s.meta.frame_id,
            {
                // as the IPC sink publishes it
                let mut c = vec![0u8; s.confidence.len()];
                s.confidence_u8_into(&mut c).unwrap();
                c
            },
            s.mask.data.clone(),
        )
    });
    let seen = keep.kept.clone();
    let source: SourceFactory =
        Box::new(move || Ok(Box::new(PacedSource::with_images(f, l, r, 0.0, Some(3))) as _));
    let sink: SinkFactory = Box::new(move || Ok(Box::new(keep) as _));
    let mut pc = PipelineConfig::new(f);
    pc.poll = Duration::from_millis(5);
    pc.stats_ring = 64;
    pc.calib_reps = 1;
    let refine = GousmRefine::new(f.width, OcclusionParams::default(), 10);
    let p = Pipeline::start(pc, model, Box::new(refine), source, sink).unwrap();
    p.wait_accounted(3, Duration::from_secs(60));
    let rep = p.stop();
    assert!(rep.error.is_none(), "{:?}", rep.error);
    seen.lock().unwrap().clone()
}

#[test]
fn published_confidence_equals_the_library_in_both_precisions() {
    let scene = gousm_model::synth::SynthConfig {
        width: 64,
        height: 40,
        ..Default::default()
    };
    let sample = gousm_model::synth::render_pair(&scene, 5);
    let (w, h) = (scene.width, scene.height);
    let f = FrameFormat {
        width: w,
        height: h,
    };
    let (l, r) = (sample.left.into_raw(), sample.right.into_raw());
    for precision in [Precision::F32, Precision::Int8] {
        // the same trained network as the pipeline's (random weights are not confident anywhere)
        let weights = WeightsSource::Embedded;
        let cfg = weights.saved_config().unwrap().unwrap();
        let (reference, _) =
            gousm_model::quant::calib::load_net(precision, &weights, &cfg, (w, h)).unwrap();
        let seen = pipeline_outputs(precision, f, (l.clone(), r.clone()));
        assert!(!seen.is_empty(), "{precision:?}: nothing published");
        for (id, conf, mask) in &seen {
            // the frame as the source sent it: its id in the first red byte
            let mut left_rgb = l.clone();
            left_rgb[0] = (id % 256) as u8;
            let (mut lp, mut rp) = (vec![0; 3 * w * h], vec![0; 3 * w * h]);
            rgb8_to_planar(&left_rgb, &mut lp, w * h);
            rgb8_to_planar(&r, &mut rp, w * h);
            let (want, want_mask) = offline_confidence(reference.as_ref(), &lp, &rp, (w, h));
            assert_eq!(mask, &want_mask, "{precision:?} frame {id}: mask");
            assert!(
                want.iter().any(|&c| c != want[0]),
                "{precision:?}: the reference confidence is constant"
            );
            let worst = conf
                .iter()
                .zip(&want)
                .map(|(&a, &b)| a.abs_diff(b))
                .max()
                .unwrap();
            assert!(
                worst <= 1,
                "{precision:?} frame {id}: published confidence differs by {worst} / 255"
            );
        }
    }
}
