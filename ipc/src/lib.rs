//! gousm-ipc: how stereo frames reach the depth process and how its results leave it, between
//! separate processes, through iceoryx2 0.10 zero-copy shared memory.
//!
//! Not part of the paper (which evaluates the network offline); this is the runtime's transport
//! (ARCHITECTURE.md, "Data flow on the vehicle").
//!
//! # Services
//! Names come from [`ServiceNames::new`]`(prefix)`: `{prefix}/gousm/v2/stereo` (+ `/event`) and
//! `{prefix}/gousm/v2/disparity` (+ `/event`), `v2` being [`LAYOUT_VERSION`]. Use a unique prefix
//! per test or deployment.
//! - **Stereo frames**: user header [`FrameHeader`] (`#[repr(C)]`, `#[type_name]`), payload `[u8]`
//!   = left image then right image, written in place by the camera into the loaned sample.
//! - **Disparity**: user header [`DisparityHeader`], payload `[u8]` = f16 disparity bits, u8
//!   occlusion mask, u8 confidence (255 = most confident), optional f32 depth (byte layout and
//!   alignment in [`layout`]).
//! - Buffer counts and the shared memory they reserve: [`Qos`] (formula in its docs; the frame
//!   service reserves ~25 MB for KITTI-sized RGB pairs).
//!
//! # Using it (runtime side)
//! ```no_run
//! use std::time::Duration;
//! use gousm_ipc::*;
//! # fn main() -> Result<(), IpcError> {
//! // ipc::Service ports are not Send: create node and ports in the thread that uses them.
//! let (node, _cleaned) = create_node("gousm-run")?;      // also cleans dead nodes' resources
//! let names = ServiceNames::new("my-prefix")?;
//! let mut frames = FrameSubscriber::new(&node, &names)?;
//! frames.set_wake_mode(WakeMode::Event);                 // or WakeMode::BusyPoll
//! frames.set_watchdog(Duration::from_millis(500));       // missing camera -> Wait::Missing
//! let mut out = DisparityPublisher::new(&node, &names, 1242, 375, true)?;
//! let disparity = vec![0.0f32; 1242 * 375];
//! let mask = vec![0u8; 1242 * 375];
//! loop {
//!     match frames.wait_latest(Duration::from_millis(100))? {
//!         Wait::Sample(frame) => {
//!             let (_l, _r) = (frame.left(), frame.right());   // in shared memory, no copy
//!             let h = frame.header();
//!             let mut meta = DisparityMeta {
//!                 source_frame_id: h.frame_id,
//!                 capture_time_ns: h.capture_time_ns,
//!                 focal_px: h.focal_px,
//!                 baseline_m: h.baseline_m,
//!                 anytime_stage: 3,
//!                 ..Default::default()
//!             };
//!             meta.stage_done_ns[stage::RECEIVED] = monotonic_ns();
//!             // ... run the network into `disparity`, the occlusion mask into `mask` ...
//!             out.publish(&meta, &disparity, Some(&mask))?;   // f16 conversion in place
//!         }
//!         Wait::Missing { since_last } => eprintln!("camera missing for {since_last:?}"),
//!         Wait::Timeout => {}
//!     }
//! #   break;
//! }
//! println!("dropped {} rejected {}", frames.stats().dropped(), frames.stats().rejected);
//! # Ok(()) }
//! ```
//! The camera side: [`FramePublisher::new`]`(&node, &names, FrameGeometry::rgb(w, h))`, then
//! [`FramePublisher::publish_with`]`(|header, left, right| ..)` or `loan()` ->
//! `LoanedFrame::{images_mut, header_mut, publish}`.
//!
//! # Behaviour
//! - **Latest wins**: subscriber queues overflow safely (oldest replaced); `receive_latest`
//!   drains the queue and returns the newest valid sample. Frame ids let the subscriber count
//!   what it missed ([`ReceiveStats`]: `superseded`, `lost`, `dropped()`).
//! - **Malformed headers** (magic, version, pixel format, sizes, stride, a payload shorter or
//!   longer than the header says, unusable intrinsics: non-finite or non-positive focal length or
//!   baseline, a principal point outside the image) are rejected, counted by cause
//!   ([`ReceiveStats::rejected_by`]) and logged with their cause (per cause: the first at once,
//!   then at most one line a second with the count in between); the subscriber carries on.
//! - **Wake-up**: [`WakeMode::Event`] sleeps on the event listener (always drained; 50 ms timeout
//!   fallback); [`WakeMode::BusyPoll`] spins. `run_waitset` runs an iceoryx2 WaitSet loop with
//!   the watchdog attached as the listener's deadline.
//! - **Faults**: a camera killed with `kill -9` and restarted is rejoined by live subscribers
//!   (the sequence going back counts as a restart); [`create_node`] removes dead nodes' stale
//!   resources at start-up; a watchdog deadline reports a missing publisher.
//!
//! # Departures
//! - Payloads are slices of 64-byte blocks ([`layout::Bytes64`]) rather than `[u8]`: iceoryx2
//!   pads every slice element to the payload alignment, so a 64-byte aligned `[u8]` would
//!   reserve 64 bytes of shared memory per payload byte (1.6 GB for one frame publisher). Peers
//!   see the same bytes; payload lengths are rounded up to 64.
//! - The payload is allocated with iceoryx2's uninitialised loan and treated as initialised
//!   bytes (shared memory is zero-filled by the OS and only written with plain bytes); this
//!   avoids writing every 2.8 MB frame twice. See `channel::Sender::loan`.
//! - Event mode uses `Listener::timed_wait` directly (one listener: the same system call as a
//!   WaitSet, without the WaitSet's borrow of the listener); the WaitSet loop is offered as
//!   `run_waitset` for callers that own their loop.

pub mod channel;
pub mod disparity;
pub mod frame;
pub mod layout;
pub mod service;
pub mod source;
pub mod stats;
pub mod tool;

pub use channel::{Loan, ReceiveStats, RejectLog, ServiceSubscriber, Wait, WakeMode, WireHeader};
pub use disparity::{
    DisparityMeta, DisparityOutputs, DisparityPublisher, DisparitySample, DisparitySections,
    DisparitySubscriber, LoanedDisparity,
};
pub use frame::{FramePublisher, FrameSubscriber, LoanedFrame, StereoFrame};
pub use layout::{
    DISPARITY_HAS_CONFIDENCE, DISPARITY_HAS_DEPTH, DISPARITY_HAS_MASK, DisparityHeader,
    DisparityLayout, FrameGeometry, FrameHeader, LAYOUT_VERSION, MAX_STAGE_STAMPS, Malformed,
    PixelFormat, RejectCause, RejectCounts, stage,
};
pub use service::{
    IpcError, Qos, Result, ServiceNames, clock_ns, create_node, dead_node_pids, monotonic_ns,
};

/// FNV-1a 64-bit checksum (content checks across processes in tests and tools).
pub fn checksum(bytes: &[u8]) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for &b in bytes {
        h ^= b as u64;
        h = h.wrapping_mul(0x0000_0100_0000_01b3);
    }
    h
}
