//! The runtime's post stage against the library, on a synthetic scene with exact ground truth.
//!
//! An oracle model (it "predicts" the ground-truth disparity) feeds the real pipeline; what the
//! pipeline publishes must equal, bit for bit, the occlusion mask (Eq 7-8) of the ground truth,
//! GOAPP (Alg 2) applied to it, and depth = focal * baseline / d, computed directly with the
//! model crate. This checks the stage wiring (buffers, order of mask and fill, no mixing of
//! frames), not the algorithms themselves (their own tests do that).

use std::time::Duration;

use gousm_model::goapp::Goapp;
use gousm_model::occlusion::{OcclusionParams, occlusion_mask};
use gousm_model::synth::{SynthConfig, render_pair};
use gousm_model::{DisparityMap, Mask};
use gousm_runtime::frame::{FrameFormat, FrameSlot};
use gousm_runtime::inproc::{FirstFrames, PacedSource};
use gousm_runtime::model::{DepthModel, ForwardOut, StereoInput};
use gousm_runtime::pipeline::{Pipeline, PipelineConfig, SinkFactory, SourceFactory};
use gousm_runtime::post::GousmRefine;

struct Oracle(DisparityMap);

impl DepthModel for Oracle {
    fn num_stages(&self) -> usize {
        4
    }
    fn min_size(&self) -> usize {
        1
    }
    fn forward(
        &mut self,
        input: StereoInput<'_>,
        _stage: usize,
        out: ForwardOut<'_>,
    ) -> gousm_runtime::Result<(usize, usize)> {
        let (w, h) = input.size();
        out.disparity[..w * h].copy_from_slice(&self.0.data);
        // certain everywhere: the published confidence is then the occlusion term alone
        out.confidence[..w * h].fill(1.0);
        Ok((w, h))
    }
    fn describe(&self) -> String {
        "oracle".into()
    }
}

#[test]
fn published_outputs_equal_the_library_on_ground_truth() {
    let cfg = SynthConfig {
        width: 160,
        height: 64,
        ..Default::default()
    };
    let sample = render_pair(&cfg, 11);
    let f = FrameFormat {
        width: cfg.width,
        height: cfg.height,
    };
    let gt = sample.disparity.clone();

    // the reference, straight from the model crate
    let mut mask_ref = Mask::new(f.width, f.height);
    occlusion_mask(&gt, &OcclusionParams::default(), &mut mask_ref);
    assert!(
        mask_ref.data.contains(&1),
        "the scene should have occlusions"
    );
    let mut disp_ref = gt.clone();
    assert!(Goapp::new(f.width, 10).apply(&mut disp_ref, &mask_ref));
    let fb = sample.focal_px * sample.baseline_m;

    let keep = FirstFrames::new(3, |s: &FrameSlot| {
        (
            s.meta.frame_id,
            s.disparity.data.clone(),
            s.mask.data.clone(),
            {
                // as the IPC sink writes it into the published sample
                let mut depth = vec![0.0; s.disparity.data.len()];
                s.depth_into(&mut depth);
                depth
            },
            {
                // as the IPC sink writes it into the published sample
                let mut c = vec![0u8; s.confidence.len()];
                s.confidence_u8_into(&mut c).unwrap();
                c
            },
        )
    });
    let seen = keep.kept.clone();
    let (l, r) = (
        sample.left.clone().into_raw(),
        sample.right.clone().into_raw(),
    );
    let (focal, baseline) = (sample.focal_px, sample.baseline_m);
    let source: SourceFactory = Box::new(move || {
        let mut s = PacedSource::with_images(f, l, r, 0.0, Some(5));
        s.focal_px = focal;
        s.baseline_m = baseline;
        Ok(Box::new(s) as _)
    });
    let sink: SinkFactory = Box::new(move || Ok(Box::new(keep) as _));
    let mut pc = PipelineConfig::new(f);
    pc.poll = Duration::from_millis(5);
    pc.stats_ring = 256;
    pc.calib_reps = 1;
    let p = Pipeline::start(
        pc,
        Box::new(Oracle(gt)),
        Box::new(GousmRefine::new(f.width, OcclusionParams::default(), 10)),
        source,
        sink,
    )
    .unwrap();
    p.wait_accounted(5, Duration::from_secs(10));
    let rep = p.stop();
    assert!(rep.error.is_none(), "{:?}", rep.error);
    let seen = seen.lock().unwrap();
    assert!(!seen.is_empty());
    // a confident oracle's published confidence: 255, times the occlusion factor where masked
    let factor = gousm_model::confidence::ConfidenceParams::default().occluded_factor;
    let low = gousm_model::confidence::confidence_to_u8(factor);
    for (id, disp, mask, depth, conf) in seen.iter() {
        assert_eq!(mask, &mask_ref.data, "frame {id}: mask");
        for (&c, &m) in conf.iter().zip(&mask_ref.data) {
            assert_eq!(c, if m != 0 { low } else { 255 }, "frame {id}: confidence");
        }
        assert_eq!(disp, &disp_ref.data, "frame {id}: GOAPP-filled disparity");
        for (&z, &d) in depth.iter().zip(&disp_ref.data) {
            let want = if d > 0.0 { fb / d } else { 0.0 };
            assert_eq!(z, want, "frame {id}: depth");
        }
    }
}
