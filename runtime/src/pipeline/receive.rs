//! The receive stage's loop: takes the newest frame from the source into a free slot, stamps it,
//! and does the drop accounting of the frame ids between frames (skipped at the source,
//! rejected, lost upstream, camera restarts, resolution changes).

use std::sync::atomic::Ordering;
use std::time::{Duration, Instant};

use gousm_ipc::RejectCounts;

use super::{Counters, FrameSource, Link, Receive, Wiring};
use crate::clock::now_ns;
use crate::error::RuntimeError;
use crate::frame::{FrameFormat, FrameSlot};
use crate::stats::LatencyRecorder;

/// What the receive stage remembers between frames (for the drop accounting).
pub(super) struct ReceiveState {
    last_frame: Instant,
    last_id: Option<u64>,
    /// Rejections seen so far, and how many since the last frame (their ids are not lost).
    rejected: RejectCounts,
    rejected_since_frame: u64,
    format: FrameFormat,
    pub(super) cap: LatencyRecorder,
    pub(super) rec: LatencyRecorder,
}

impl ReceiveState {
    pub(super) fn new(format: FrameFormat, ring: usize) -> Self {
        Self {
            last_frame: Instant::now(),
            last_id: None,
            rejected: RejectCounts::default(),
            rejected_since_frame: 0,
            format,
            cap: LatencyRecorder::new(ring),
            rec: LatencyRecorder::new(ring),
        }
    }

    /// Counts the source's new rejections by cause.
    fn count_rejections(&mut self, now: RejectCounts, c: &Counters) {
        let new = now.since(&self.rejected);
        self.rejected = now;
        for (cause, n) in new.iter().filter(|&(_, n)| n > 0) {
            c.rejected[cause as usize].fetch_add(n, Ordering::AcqRel);
        }
        self.rejected_since_frame += new.total();
    }

    /// Stamps a received frame and accounts for the frame ids between it and the last one.
    fn frame(&mut self, s: &mut FrameSlot, superseded: u64, c: &Counters) {
        let now = now_ns();
        self.last_frame = Instant::now();
        let m = &mut s.meta;
        m.t_received = now;
        // The source wrote the network's input itself: the frame is ready for the forward.
        m.t_preprocessed = now;
        if m.t_receive_start == 0 {
            m.t_receive_start = now;
        }
        if m.capture_ns == 0 || m.capture_ns > now {
            m.capture_ns = m.t_receive_start;
        }
        c.skipped_at_source.fetch_add(superseded, Ordering::AcqRel);
        // Frame ids taken by rejected frames are not lost: they are counted as rejected.
        let explained = superseded + std::mem::take(&mut self.rejected_since_frame);
        let lost = match self.last_id {
            Some(prev) if m.frame_id <= prev => {
                // A restarted camera numbers from 0 again: ids below this one were sent by
                // the new camera before we saw any of them.
                c.camera_restarts.fetch_add(1, Ordering::AcqRel);
                m.frame_id.saturating_sub(explained)
            }
            Some(prev) => (m.frame_id - prev - 1).saturating_sub(explained),
            None => {
                let first = m.frame_id.saturating_sub(explained);
                c.first_frame_id.store(first, Ordering::Release);
                0
            }
        };
        c.lost_upstream.fetch_add(lost, Ordering::AcqRel);
        self.last_id = Some(m.frame_id);
        self.cap.record_ns(m.capture_ns, now);
        self.rec.record_ns(m.t_receive_start, now);
        if s.format != self.format {
            c.resolution_changes.fetch_add(1, Ordering::AcqRel);
            eprintln!(
                "gousm run: the stream changed size from {}x{} to {}x{} at frame {}: \
                 reconfiguring buffers, calibration and deadline (frames in flight finish at \
                 the old size)",
                self.format.width,
                self.format.height,
                s.format.width,
                s.format.height,
                s.meta.frame_id
            );
            self.format = s.format;
        }
        c.received.fetch_add(1, Ordering::AcqRel);
    }
}

pub(super) fn receive_loop(
    w: &Wiring,
    mut source: Box<dyn FrameSource>,
    out: &Link,
    watchdog: Option<Duration>,
    rx: &mut ReceiveState,
) {
    let c = &w.shared.counters;
    let mut slot: Option<Box<FrameSlot>> = None;
    while !w.shared.stop.load(Ordering::Acquire) {
        let mut s = match slot.take().or_else(|| w.free.pop()) {
            Some(s) => s,
            None => {
                c.slot_waits.fetch_add(1, Ordering::AcqRel);
                std::thread::sleep(Duration::from_millis(1));
                continue;
            }
        };
        s.meta = crate::frame::FrameMeta::default();
        let received = source.receive(&mut s, w.poll);
        rx.count_rejections(source.rejected(), c);
        match received {
            Ok(Receive::Frame { superseded }) => {
                rx.frame(&mut s, superseded, c);
                // Newest wins in front of the forward stage.
                out.replace(s, &w.free, c);
            }
            Ok(Receive::WrongSize { .. }) => {
                c.wrong_size.fetch_add(1, Ordering::AcqRel);
                rx.last_frame = Instant::now();
                slot = Some(s);
            }
            Ok(Receive::Timeout) => {
                slot = Some(s);
                if let Some(wd) = watchdog
                    && rx.last_frame.elapsed() >= wd
                {
                    w.shared.fail(RuntimeError::NoCamera {
                        source_name: source.name(),
                        seconds: wd.as_secs_f64(),
                    });
                }
            }
            Err(e) => {
                slot = Some(s);
                w.shared.fail(e);
            }
        }
    }
    if let Some(s) = slot {
        let _ = w.free.push(s);
    }
}
