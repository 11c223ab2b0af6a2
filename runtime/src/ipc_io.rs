//! The pipeline's ends over iceoryx2 (gousm-ipc): stereo frames in, disparity out.
//!
//! Each end creates its own node and port inside the thread that uses it (iceoryx2 `ipc::Service`
//! ports are not `Send`). The receive end copies the newest frame out of shared memory into the
//! slot row by row (the sample is released at once, so the camera never waits on the network);
//! the publish end loans a disparity sample and writes f16 disparity, mask, confidence and depth
//! into it.
//! When the stream's size changes, the receive end resizes the slot to it and the publish end
//! replaces its disparity publisher with one of the new size (subscribers see a new publisher).

use std::time::Duration;

use gousm_ipc::service::IpcNode;
use gousm_ipc::{
    DisparityMeta, DisparityPublisher, FrameSubscriber, PixelFormat, ServiceNames, Wait, WakeMode,
    create_node, stage,
};

use crate::error::{Result, RuntimeError};
use crate::frame::{FrameFormat, FrameSlot, RowPixels};
use crate::pipeline::{FrameSink, FrameSource, Receive, SinkFactory, SourceFactory};

fn ipc_err(what: &str, e: impl std::fmt::Display) -> RuntimeError {
    RuntimeError::io(what, e)
}

/// The service names under `prefix` and a new node named `node_name` to open them on.
fn open_node(prefix: &str, node_name: &str) -> Result<(ServiceNames, IpcNode)> {
    let names = ServiceNames::new(prefix).map_err(|e| ipc_err("service prefix", e))?;
    let (node, _) = create_node(node_name).map_err(|e| ipc_err("iceoryx2 node", e))?;
    Ok((names, node))
}

/// Both ends of a pipeline on the services under `prefix`, as the factories
/// [`crate::pipeline::Pipeline::start`] calls in the threads that use them: frames received by
/// node `rx_node` in `wake` mode, disparity of `format` published by node `tx_node`.
pub fn ipc_ends(
    prefix: &str,
    rx_node: String,
    tx_node: String,
    wake: WakeMode,
    format: FrameFormat,
) -> (SourceFactory, SinkFactory) {
    let (rx_prefix, tx_prefix) = (prefix.to_string(), prefix.to_string());
    let source: SourceFactory =
        Box::new(move || Ok(Box::new(IpcFrameSource::new(&rx_prefix, &rx_node, wake)?) as _));
    let sink: SinkFactory =
        Box::new(move || Ok(Box::new(IpcDisparitySink::new(&tx_prefix, &tx_node, format)?) as _));
    (source, sink)
}

/// Stereo frames from the `{prefix}/gousm/v2/stereo` service.
pub struct IpcFrameSource {
    _node: Box<dyn std::any::Any>,
    sub: FrameSubscriber,
    name: String,
    last_superseded: u64,
}

impl IpcFrameSource {
    pub fn new(prefix: &str, node_name: &str, wake: WakeMode) -> Result<Self> {
        let (names, node) = open_node(prefix, node_name)?;
        let mut sub =
            FrameSubscriber::new(&node, &names).map_err(|e| ipc_err("stereo frame service", e))?;
        sub.set_wake_mode(wake);
        // gousm-ipc logs a missing camera after this long; the pipeline's own watchdog decides
        // when to give up.
        sub.set_watchdog(Duration::from_secs(2));
        Ok(Self {
            _node: Box::new(node),
            sub,
            name: format!("iceoryx2 service '{}'", names.stereo.as_str()),
            last_superseded: 0,
        })
    }

    /// Waits up to `timeout` for the first frame and returns its format, focal length and
    /// baseline (used to size the pipeline before it starts).
    pub fn probe(&mut self, timeout: Duration) -> Result<Option<(FrameFormat, f32, f32)>> {
        let t = std::time::Instant::now();
        while t.elapsed() < timeout {
            if let Wait::Sample(f) = self
                .sub
                .wait_latest(Duration::from_millis(100))
                .map_err(|e| ipc_err(&self.name, e))?
            {
                let g = f.geometry();
                return Ok(Some((
                    FrameFormat {
                        width: g.width as usize,
                        height: g.height as usize,
                    },
                    g.focal_px,
                    g.baseline_m,
                )));
            }
        }
        Ok(None)
    }

    pub fn stats(&self) -> gousm_ipc::ReceiveStats {
        self.sub.stats()
    }
}

impl FrameSource for IpcFrameSource {
    fn name(&self) -> String {
        self.name.clone()
    }

    fn receive(&mut self, slot: &mut FrameSlot, timeout: Duration) -> Result<Receive> {
        let frame = match self
            .sub
            .wait_latest(timeout)
            .map_err(|e| ipc_err(&self.name, e))?
        {
            Wait::Sample(f) => f,
            Wait::Timeout | Wait::Missing { .. } => return Ok(Receive::Timeout),
        };
        slot.meta.t_receive_start = crate::clock::now_ns();
        let st = self.sub.stats();
        let superseded = st.superseded - self.last_superseded.min(st.superseded);
        self.last_superseded = st.superseded;
        let g = *frame.geometry();
        let (w, h) = (g.width as usize, g.height as usize);
        // A new stream size: the slot follows it (the pipeline reconfigures behind it).
        slot.reformat(FrameFormat {
            width: w,
            height: h,
        });
        let hdr = *frame.header();
        // Straight from the loaned sample into the network's input: no copy of the images.
        let px = match g.pixel_format {
            PixelFormat::Rgb8 => RowPixels::Rgb8,
            PixelFormat::Gray8 => RowPixels::Gray8,
        };
        for y in 0..h {
            slot.write_row(y, frame.left_row(y), frame.right_row(y), px);
        }
        drop(frame);
        let m = &mut slot.meta;
        m.frame_id = hdr.frame_id;
        m.capture_ns = hdr.capture_time_ns;
        m.focal_px = hdr.focal_px;
        m.baseline_m = hdr.baseline_m;
        (m.cx, m.cy) = (hdr.cx, hdr.cy);
        Ok(Receive::Frame { superseded })
    }

    fn rejected(&self) -> gousm_ipc::RejectCounts {
        self.sub.stats().rejected_by
    }
}

/// Disparity, occlusion mask, confidence and depth to the `{prefix}/gousm/v2/disparity` service.
pub struct IpcDisparitySink {
    // Declared before the node: dropped first.
    publisher: Option<DisparityPublisher>,
    node: IpcNode,
    names: ServiceNames,
    format: FrameFormat,
}

impl IpcDisparitySink {
    pub fn new(prefix: &str, node_name: &str, format: FrameFormat) -> Result<Self> {
        let (names, node) = open_node(prefix, node_name)?;
        let mut sink = Self {
            publisher: None,
            node,
            names,
            format,
        };
        sink.open(format)?;
        Ok(sink)
    }

    /// (Re)creates the publisher for frames of `format` (the old one is dropped first).
    fn open(&mut self, format: FrameFormat) -> Result<()> {
        self.publisher = None;
        self.publisher = Some(
            DisparityPublisher::new(
                &self.node,
                &self.names,
                format.width as u32,
                format.height as u32,
                true,
            )
            .map_err(|e| ipc_err("disparity service", e))?,
        );
        self.format = format;
        Ok(())
    }
}

impl FrameSink for IpcDisparitySink {
    fn publish(&mut self, slot: &FrameSlot) -> Result<()> {
        if slot.format != self.format || self.publisher.is_none() {
            self.open(slot.format)?;
        }
        let Some(publisher) = self.publisher.as_mut() else {
            return Err(ipc_err("disparity service", "no publisher"));
        };
        let m = &slot.meta;
        let mut stamps = [0u64; gousm_ipc::MAX_STAGE_STAMPS];
        stamps[stage::RECEIVED] = m.t_received;
        stamps[stage::PREPROCESSED] = m.t_preprocessed;
        stamps[stage::FORWARD] = m.t_forward_done;
        stamps[stage::POSTPROCESSED] = m.t_post_done;
        let meta = DisparityMeta {
            source_frame_id: m.frame_id,
            capture_time_ns: m.capture_ns,
            stage_done_ns: stamps,
            anytime_stage: m.stage as u32,
            focal_px: m.focal_px,
            baseline_m: m.baseline_m,
            cx: m.cx,
            cy: m.cy,
        };
        let mut loaned = publisher
            .loan(&meta)
            .map_err(|e| ipc_err("disparity loan", e))?;
        loaned.header_mut().flags |=
            gousm_ipc::DISPARITY_HAS_MASK | gousm_ipc::DISPARITY_HAS_CONFIDENCE;
        let s = loaned
            .sections_mut()
            .map_err(|e| ipc_err("disparity sample", e))?;
        slot.disparity_f16_into(s.disparity);
        s.mask.copy_from_slice(&slot.mask.data);
        slot.confidence_u8_into(s.confidence)?;
        if let Some(depth) = s.depth {
            slot.depth_into(depth);
        }
        loaned
            .publish()
            .map_err(|e| ipc_err("disparity publish", e))
    }
}
