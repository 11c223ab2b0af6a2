//! The pipeline both allocation tests count: the stub model and the real post stage (occlusion
//! and GOAPP), with a statistics ring large enough for every measured frame, so that only the
//! ends (in process or over iceoryx2) differ between them.

use std::time::Duration;

use gousm_runtime::frame::FrameFormat;
use gousm_runtime::model::StubModel;
use gousm_runtime::pipeline::{Pipeline, PipelineConfig, SinkFactory, SourceFactory};
use gousm_runtime::post::GousmRefine;

pub fn start(f: FrameFormat, source: SourceFactory, sink: SinkFactory) -> Pipeline {
    let mut cfg = PipelineConfig::new(f);
    cfg.stats_ring = 4096;
    cfg.poll = Duration::from_millis(2);
    cfg.calib_reps = 1;
    Pipeline::start(
        cfg,
        Box::new(StubModel::default()),
        Box::new(GousmRefine::new(f.width, Default::default(), 10)),
        source,
        sink,
    )
    .unwrap()
}
