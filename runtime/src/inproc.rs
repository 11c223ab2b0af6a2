//! In-process frame sources and sinks: for tests, benches, and measuring the pipeline without IPC.

use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{Duration, Instant};

use crate::clock::now_ns;
use crate::error::Result;
use crate::frame::{FrameFormat, FrameSlot};
use crate::pipeline::{FrameSink, FrameSource, Receive};

/// A camera in the same process: frame `i` is ready at `start + i / rate` and carries
/// `frame_id = i`, the capture stamp of that moment, the principal point at the image centre,
/// and `i % 256` in the red byte of the left image's first pixel (see
/// [`crate::model::StubModel`]). The images are `left`/`right`
/// (fixed, copied into the slot per frame like a real receive) or a grey ramp.
/// When the source falls behind the schedule, it skips to the newest due frame (newest wins).
pub struct PacedSource {
    format: FrameFormat,
    left: Vec<u8>,
    right: Vec<u8>,
    period: Duration,
    start: Instant,
    start_ns: u64,
    next: u64,
    frames: Option<u64>,
    pub focal_px: f32,
    pub baseline_m: f32,
}

impl PacedSource {
    /// `rate_hz <= 0` means as fast as the pipeline takes them. `frames`: stop after that many.
    pub fn new(format: FrameFormat, rate_hz: f64, frames: Option<u64>) -> Self {
        let n = 3 * format.pixels();
        let ramp: Vec<u8> = (0..n)
            .map(|i| ((i / 3) % format.width * 255 / format.width.max(1)) as u8)
            .collect();
        Self::with_images(format, ramp.clone(), ramp, rate_hz, frames)
    }

    pub fn with_images(
        format: FrameFormat,
        left: Vec<u8>,
        right: Vec<u8>,
        rate_hz: f64,
        frames: Option<u64>,
    ) -> Self {
        let period = if rate_hz > 0.0 {
            Duration::from_secs_f64(1.0 / rate_hz)
        } else {
            Duration::ZERO
        };
        Self {
            format,
            left,
            right,
            period,
            start: Instant::now(),
            start_ns: now_ns(),
            next: 0,
            frames,
            focal_px: 720.0,
            baseline_m: 0.54,
        }
    }

    fn due(&self, i: u64) -> Duration {
        self.period * (i as u32)
    }
}

impl FrameSource for PacedSource {
    fn name(&self) -> String {
        "in-process paced source".into()
    }

    fn receive(&mut self, slot: &mut FrameSlot, timeout: Duration) -> Result<Receive> {
        if self.frames.is_some_and(|n| self.next >= n) {
            std::thread::sleep(timeout);
            return Ok(Receive::Timeout);
        }
        let elapsed = self.start.elapsed();
        let mut due = self.due(self.next);
        if due > elapsed {
            let wait = due - elapsed;
            if wait > timeout {
                std::thread::sleep(timeout);
                return Ok(Receive::Timeout);
            }
            std::thread::sleep(wait);
        }
        // Newest wins: skip every frame that is already overdue behind a newer one.
        let mut superseded = 0;
        if !self.period.is_zero() {
            let now = self.start.elapsed();
            let last = self.frames.map_or(u64::MAX, |n| n - 1);
            while self.next < last && self.due(self.next + 1) <= now {
                self.next += 1;
                superseded += 1;
            }
            due = self.due(self.next);
        }
        let i = self.next;
        self.next += 1;
        slot.reformat(self.format);
        slot.meta.t_receive_start = now_ns();
        slot.write_rgb8(&self.left, &self.right);
        // Every frame differs (the first red value carries the frame number).
        slot.left[0] = (i % 256) as u8;
        slot.meta.frame_id = i;
        slot.meta.capture_ns = if self.period.is_zero() {
            slot.meta.t_receive_start
        } else {
            self.start_ns + due.as_nanos() as u64
        };
        slot.meta.focal_px = self.focal_px;
        slot.meta.baseline_m = self.baseline_m;
        slot.meta.cx = self.format.width as f32 * 0.5;
        slot.meta.cy = self.format.height as f32 * 0.5;
        Ok(Receive::Frame { superseded })
    }
}

/// One published frame as [`RecordingSink`] keeps it.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Published {
    pub frame_id: u64,
    pub stage: u8,
    /// Disparity, mask, depth and confidence at pixel (`probe`), as published.
    pub disparity: f32,
    pub mask: u8,
    pub depth: f32,
    pub confidence: u8,
    pub latency_us: u64,
}

/// Keeps a record of every published frame in a vector reserved up front (no allocation while
/// within `capacity`); shared with the test through `Arc`.
pub struct RecordingSink {
    pub log: Arc<std::sync::Mutex<Vec<Published>>>,
    pub count: Arc<AtomicU64>,
    pub probe: (usize, usize),
}

impl RecordingSink {
    pub fn new(capacity: usize, probe: (usize, usize)) -> Self {
        Self {
            log: Arc::new(std::sync::Mutex::new(Vec::with_capacity(capacity))),
            count: Arc::new(AtomicU64::new(0)),
            probe,
        }
    }
}

impl FrameSink for RecordingSink {
    fn publish(&mut self, slot: &FrameSlot) -> Result<()> {
        let i = self.probe.1 * slot.format.width + self.probe.0;
        let p = Published {
            frame_id: slot.meta.frame_id,
            stage: slot.meta.stage,
            // as the IPC sink publishes them
            disparity: half::f16::from_f32(slot.disparity.data[i]).to_f32(),
            mask: slot.mask.data[i],
            depth: slot.meta.rig().depth(slot.disparity.data[i]),
            confidence: {
                let mut c = [0u8];
                gousm_model::confidence::confidence_to_u8_into(&slot.confidence[i..=i], &mut c)?;
                c[0]
            },
            latency_us: crate::clock::us_between(slot.meta.capture_ns, slot.meta.t_published),
        };
        if let Ok(mut log) = self.log.lock()
            && log.len() < log.capacity()
        {
            log.push(p);
        }
        self.count.fetch_add(1, Ordering::AcqRel);
        Ok(())
    }
}

/// Keeps what `take` copies out of each of the first `n` published frames, for tests that compare
/// whole outputs with an offline computation; shared with the test through `Arc`. Unlike
/// [`RecordingSink`] it allocates for every frame it keeps.
pub struct FirstFrames<T, F> {
    pub kept: Arc<std::sync::Mutex<Vec<T>>>,
    n: usize,
    take: F,
}

impl<T, F: FnMut(&FrameSlot) -> T> FirstFrames<T, F> {
    pub fn new(n: usize, take: F) -> Self {
        Self {
            kept: Arc::new(std::sync::Mutex::new(Vec::with_capacity(n))),
            n,
            take,
        }
    }
}

impl<T, F: FnMut(&FrameSlot) -> T> FrameSink for FirstFrames<T, F> {
    fn publish(&mut self, slot: &FrameSlot) -> Result<()> {
        if let Ok(mut kept) = self.kept.lock()
            && kept.len() < self.n
        {
            kept.push((self.take)(slot));
        }
        Ok(())
    }
}

/// Publishes nowhere (measures the pipeline alone).
pub struct NullSink;

impl FrameSink for NullSink {
    fn publish(&mut self, _slot: &FrameSlot) -> Result<()> {
        Ok(())
    }
}
