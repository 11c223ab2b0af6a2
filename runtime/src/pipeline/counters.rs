//! The pipeline's frame counters (atomics shared by the stages) and their snapshot: every frame
//! the camera sent is, at the end, published or counted in exactly one of them.

use std::sync::atomic::{AtomicU64, Ordering};

use gousm_ipc::{RejectCause, RejectCounts};
use serde::{Deserialize, Serialize};

use crate::deadline::MAX_STAGES;

/// Frame counters shared by the stages (atomics; read any time).
#[derive(Debug, Default)]
pub struct Counters {
    /// Frames the receive stage put into a slot.
    pub received: AtomicU64,
    /// Frames the source skipped because a newer one was already there (before a slot).
    pub skipped_at_source: AtomicU64,
    /// Frame ids never seen (gaps in the camera's numbering, e.g. overflow in the IPC buffer).
    pub lost_upstream: AtomicU64,
    /// Frames of a size the model cannot take (or the source cannot follow), dropped.
    pub wrong_size: AtomicU64,
    /// Malformed frames the source rejected, by [`RejectCause`] (index `cause as usize`).
    pub rejected: [AtomicU64; RejectCause::ALL.len()],
    /// Received frames replaced in the forward queue by a newer one (newest wins).
    pub dropped_superseded: AtomicU64,
    /// Received frames for which not even stage 0 met the budget.
    pub dropped_deadline: AtomicU64,
    /// Received frames lost to a stage error (forward or publish failed).
    pub dropped_error: AtomicU64,
    pub published: AtomicU64,
    /// Times the receive stage found no free slot and waited.
    pub slot_waits: AtomicU64,
    /// Times the camera restarted (its frame ids went back).
    pub camera_restarts: AtomicU64,
    /// Times the stream's frame size changed (the pipeline reconfigured for the new size).
    pub resolution_changes: AtomicU64,
    /// Frames published per anytime stage.
    pub per_stage: [AtomicU64; MAX_STAGES],
    /// Id of the first frame received (frames the camera sent before it are not counted).
    pub first_frame_id: AtomicU64,
}

impl Counters {
    pub fn snapshot(&self) -> CounterSnapshot {
        let l = |a: &AtomicU64| a.load(Ordering::Acquire);
        CounterSnapshot {
            received: l(&self.received),
            skipped_at_source: l(&self.skipped_at_source),
            lost_upstream: l(&self.lost_upstream),
            wrong_size: l(&self.wrong_size),
            rejected: Rejected::from_counts(&RejectCounts(self.rejected.each_ref().map(l))),
            dropped_superseded: l(&self.dropped_superseded),
            dropped_deadline: l(&self.dropped_deadline),
            dropped_error: l(&self.dropped_error),
            published: l(&self.published),
            slot_waits: l(&self.slot_waits),
            camera_restarts: l(&self.camera_restarts),
            resolution_changes: l(&self.resolution_changes),
            first_frame_id: l(&self.first_frame_id),
            per_stage: [
                l(&self.per_stage[0]),
                l(&self.per_stage[1]),
                l(&self.per_stage[2]),
                l(&self.per_stage[3]),
            ],
        }
    }
}

#[derive(Clone, Copy, Debug, Default, Serialize, Deserialize, PartialEq, Eq)]
pub struct CounterSnapshot {
    pub received: u64,
    pub skipped_at_source: u64,
    pub lost_upstream: u64,
    pub wrong_size: u64,
    pub rejected: Rejected,
    pub dropped_superseded: u64,
    pub dropped_deadline: u64,
    pub dropped_error: u64,
    pub published: u64,
    pub slot_waits: u64,
    pub camera_restarts: u64,
    pub resolution_changes: u64,
    pub first_frame_id: u64,
    pub per_stage: [u64; MAX_STAGES],
}

impl CounterSnapshot {
    /// Received frames published or dropped (equals `received` once the pipeline has drained).
    pub fn accounted(&self) -> u64 {
        self.published + self.dropped_superseded + self.dropped_deadline + self.dropped_error
    }
    /// All drops of frames the camera sent: at the source, rejected, in the pipeline, and never
    /// seen.
    pub fn dropped_total(&self) -> u64 {
        self.skipped_at_source
            + self.lost_upstream
            + self.wrong_size
            + self.rejected.total()
            + self.dropped_superseded
            + self.dropped_deadline
            + self.dropped_error
    }
}

/// Malformed frames rejected at the IPC boundary, by cause (the names of
/// [`RejectCause::name`]); their frame ids are not counted as lost upstream.
#[derive(Clone, Copy, Debug, Default, Serialize, Deserialize, PartialEq, Eq)]
pub struct Rejected {
    pub magic: u64,
    pub version: u64,
    pub size: u64,
    pub stride: u64,
    pub pixel_format: u64,
    pub truncated: u64,
    pub intrinsics: u64,
}

impl Rejected {
    pub fn from_counts(c: &RejectCounts) -> Self {
        Self {
            magic: c.get(RejectCause::Magic),
            version: c.get(RejectCause::Version),
            size: c.get(RejectCause::Size),
            stride: c.get(RejectCause::Stride),
            pixel_format: c.get(RejectCause::PixelFormat),
            truncated: c.get(RejectCause::Truncated),
            intrinsics: c.get(RejectCause::Intrinsics),
        }
    }

    pub fn counts(&self) -> RejectCounts {
        RejectCounts([
            self.magic,
            self.version,
            self.size,
            self.stride,
            self.pixel_format,
            self.truncated,
            self.intrinsics,
        ])
    }

    pub fn total(&self) -> u64 {
        self.counts().total()
    }
}
