//! gousm-runtime: the on-vehicle pipeline (receive into the network input -> forward -> occlusion
//! + GOAPP -> publish), joined by bounded lock-free queues with preallocated, recycled buffers.
//!
//! - [`pipeline`]: the stages (one `Stage` each, run by one generic stage-thread spawner), the
//!   queues between them, drop accounting, start/stop ([`pipeline::Pipeline`]).
//! - [`frame`]: the per-frame buffers ([`frame::FrameSlot`]) and the per-pixel work (the received rows
//!   into the network input, upsampling of lower anytime stages, depth from focal length and baseline with glam).
//! - [`deadline`]: which anytime stage fits a frame's latency budget.
//! - [`model`]: the forward stage's model trait, a stub for tests; [`post`]: occlusion + GOAPP.
//! - [`stats`]: allocation-free latency recording; [`clock`]: the cross-process monotonic clock.
//! - [`affinity`]: the 2-core thread layouts.
//!
//! The paper (GOUSM) has no runtime section: this crate is engineering around its network
//! (Sec 4.2), occlusion mask (Sec 3.1, Eq 7-8) and GOAPP (Alg 2). The anytime stages and the
//! deadline policy are this project's additions for a fixed per-frame latency budget on 2 cores.

pub mod affinity;
pub mod clock;
pub mod deadline;
pub mod error;
pub mod frame;
pub mod inproc;
pub mod ipc_io;
pub mod model;
pub mod net_model;
pub mod pipeline;
pub mod post;
pub mod signals;
pub mod stats;
pub mod threads;

pub use error::{Result, RuntimeError};
