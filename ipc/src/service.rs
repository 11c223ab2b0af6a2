//! Service names, quality of service (buffer counts and the shared-memory they reserve), node
//! creation with stale-resource cleanup, the monotonic clock, and the crate's error type.

use std::time::Duration;

use iceoryx2::node::NodeView;
use iceoryx2::prelude::*;

/// Errors of the IPC layer. iceoryx2's many error enums are carried as their debug text, with
/// the operation and the service that failed.
#[derive(Debug, thiserror::Error)]
pub enum IpcError {
    #[error("invalid service name {name:?}: {msg}")]
    ServiceName { name: String, msg: String },
    #[error("iceoryx2 node {name:?}: {msg}")]
    Node { name: String, msg: String },
    #[error("service {service}: cannot {op}: {msg}")]
    Service {
        service: String,
        op: &'static str,
        msg: String,
    },
    #[error("frame geometry: {0}")]
    Geometry(#[from] crate::layout::Malformed),
    #[error("size mismatch: {0}")]
    Shape(String),
}

pub type Result<T, E = IpcError> = std::result::Result<T, E>;

pub(crate) fn service_err(
    service: &ServiceName,
    op: &'static str,
    e: impl std::fmt::Debug,
) -> IpcError {
    IpcError::Service {
        service: service.as_str().to_string(),
        op,
        msg: format!("{e:?}"),
    }
}

/// The versioned service names of one deployment, all under one prefix so that parallel runs
/// (tests, two vehicles' worth of processes on one machine) never meet.
///
/// With prefix `P` the names are `P/gousm/v2/stereo`, `P/gousm/v2/stereo/event`,
/// `P/gousm/v2/disparity` and `P/gousm/v2/disparity/event`; with an empty prefix they start at
/// `gousm/`. The `v2` is [`crate::layout::LAYOUT_VERSION`]: processes built with different
/// layouts use different services and never meet.
#[derive(Clone, Debug)]
pub struct ServiceNames {
    pub stereo: ServiceName,
    pub stereo_event: ServiceName,
    pub disparity: ServiceName,
    pub disparity_event: ServiceName,
}

impl ServiceNames {
    pub fn new(prefix: &str) -> Result<Self> {
        let prefix = prefix.trim_end_matches('/');
        let v = crate::layout::LAYOUT_VERSION;
        let base = if prefix.is_empty() {
            format!("gousm/v{v}")
        } else {
            format!("{prefix}/gousm/v{v}")
        };
        let make = |s: String| {
            ServiceName::new(&s).map_err(|e| IpcError::ServiceName {
                name: s.clone(),
                msg: format!("{e:?}"),
            })
        };
        Ok(Self {
            stereo: make(format!("{base}/stereo"))?,
            stereo_event: make(format!("{base}/stereo/event"))?,
            disparity: make(format!("{base}/disparity"))?,
            disparity_event: make(format!("{base}/disparity/event"))?,
        })
    }
}

/// Buffer counts of one publish-subscribe service. Every process opening the service must use
/// the same values (they are part of the service's static configuration); the defaults
/// [`Qos::frames`] and [`Qos::disparity`] are what all GOUSM processes use.
///
/// # Shared memory
/// Each publisher preallocates, in one `/dev/shm` data segment, the worst case number of samples
/// that can be in flight at once:
/// ```text
/// samples = max_subscribers * (subscriber_buffer + subscriber_borrowed) + history + publisher_loaned
/// bytes  ~= samples * (payload_bytes + user header + iceoryx2 chunk header, rounded to the alignment)
/// ```
/// For the frame service defaults (2 subscribers, buffer 2, borrowed 2, no history, 1 loan):
/// `9 * 2 * 1242 * 375 * 3 = 25.2 MB` for KITTI-sized RGB pairs (measured: a 25,152,434-byte
/// `/dev/shm/iox2_*.data` file; iceoryx2's default QoS would reserve 92 MB).
/// [`Qos::segment_bytes`] computes the estimate. Payloads are 64-byte blocks
/// ([`crate::layout::Bytes64`]): an over-aligned `[u8]` would make iceoryx2 reserve 64 bytes per
/// payload byte.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Qos {
    pub max_publishers: usize,
    pub max_subscribers: usize,
    pub max_nodes: usize,
    /// Samples a subscriber's queue holds; with safe overflow the oldest is replaced, so the
    /// newest frame always gets through ("latest frame wins").
    pub subscriber_buffer: usize,
    /// Samples one subscriber may hold at once (a frame being processed plus the next one).
    pub subscriber_borrowed: usize,
    pub history: usize,
    pub publisher_loaned: usize,
}

impl Qos {
    /// Stereo frames: one camera (two publisher slots so that a restarted camera can join
    /// before the dead one is cleaned), up to 2 subscribers (runtime + recorder).
    pub const fn frames() -> Self {
        Self {
            max_publishers: 2,
            max_subscribers: 2,
            max_nodes: 16,
            subscriber_buffer: 2,
            subscriber_borrowed: 2,
            history: 0,
            publisher_loaned: 1,
        }
    }

    /// Disparity: small samples, up to 4 consumers (planner, sink, recorder, spare).
    pub const fn disparity() -> Self {
        Self {
            max_publishers: 2,
            max_subscribers: 4,
            max_nodes: 16,
            subscriber_buffer: 2,
            subscriber_borrowed: 2,
            history: 0,
            publisher_loaned: 1,
        }
    }

    /// Number of samples a publisher preallocates (formula in the type docs).
    pub fn samples(&self) -> usize {
        self.max_subscribers * (self.subscriber_buffer + self.subscriber_borrowed)
            + self.history
            + self.publisher_loaned
    }

    /// Estimated bytes of a publisher's data segment for payloads of `payload_bytes`.
    pub fn segment_bytes(&self, payload_bytes: usize, user_header_bytes: usize) -> usize {
        // iceoryx2's chunk header is well under 64 bytes; header and payload are each aligned.
        let chunk =
            64 + user_header_bytes.next_multiple_of(64) + payload_bytes.next_multiple_of(64);
        self.samples() * chunk
    }
}

/// CLOCK_MONOTONIC in nanoseconds: the time base of every timestamp in the headers, shared by
/// all processes of one machine.
#[inline]
pub fn monotonic_ns() -> u64 {
    clock_ns(libc::CLOCK_MONOTONIC)
}

/// Clock `clock` (one that Linux always has: `CLOCK_MONOTONIC`, `CLOCK_THREAD_CPUTIME_ID`, ...)
/// in nanoseconds.
#[inline]
pub fn clock_ns(clock: libc::clockid_t) -> u64 {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: `ts` is a valid, writable timespec.
    unsafe {
        libc::clock_gettime(clock, &mut ts);
    }
    ts.tv_sec as u64 * 1_000_000_000 + ts.tv_nsec as u64
}

/// The iceoryx2 node type of every service in this crate (inter-process, not `Send`).
pub type IpcNode = Node<ipc::Service>;

/// Creates this process's (or thread's) iceoryx2 node and removes the stale resources of dead
/// nodes (a camera killed with `kill -9` leaves its shared memory behind until someone cleans
/// it). Returns the node and the number of dead nodes cleaned.
///
/// `ipc::Service` ports are not `Send`: create the node and the ports in the thread that uses
/// them. iceoryx2's log level is `Warn` unless the `IOX2_LOG_LEVEL` environment variable says
/// otherwise; its "no config file" notice is informational.
pub fn create_node(name: &str) -> Result<(Node<ipc::Service>, u64)> {
    set_log_level_from_env_or(LogLevel::Error);
    let node_name = NodeName::new(name).map_err(|e| IpcError::Node {
        name: name.to_string(),
        msg: format!("{e:?}"),
    })?;
    // iceoryx2 removes dead nodes' resources while creating a node; count them first.
    let dead_before = dead_node_pids().map_or(0, |v| v.len());
    let node = NodeBuilder::new()
        .name(&node_name)
        .create::<ipc::Service>()
        .map_err(|e| IpcError::Node {
            name: name.to_string(),
            msg: format!("{e:?}"),
        })?;
    // Again, waiting for nodes another process is cleaning right now.
    let state = node.blocking_cleanup_dead_nodes(Duration::from_millis(100));
    let dead_after = dead_node_pids().map_or(0, |v| v.len());
    if dead_after > 0 {
        eprintln!(
            "gousm-ipc: {dead_after} stale iceoryx2 node(s) could not be cleaned (permissions or in use)"
        );
    }
    Ok((
        node,
        (dead_before.saturating_sub(dead_after) as u64).max(state.cleanups),
    ))
}

/// Process ids of nodes that died without cleaning up (their resources are still in `/dev/shm`
/// until some process calls [`create_node`] or opens their services). Diagnostics and tests.
pub fn dead_node_pids() -> Result<Vec<i32>> {
    set_log_level_from_env_or(LogLevel::Error);
    let mut pids = Vec::new();
    Node::<ipc::Service>::list(Config::global_config(), |state| {
        if let NodeState::Dead(view) = &state
            && let Some(d) = view.details()
        {
            pids.push(d.process_id().value());
        }
        CallbackProgression::Continue
    })
    .map_err(|e| IpcError::Node {
        name: "(list)".into(),
        msg: format!("{e:?}"),
    })?;
    Ok(pids)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_are_prefixed_and_versioned() {
        let n = ServiceNames::new("test/42/").unwrap();
        assert_eq!(n.stereo.as_str(), "test/42/gousm/v2/stereo");
        assert_eq!(
            n.disparity_event.as_str(),
            "test/42/gousm/v2/disparity/event"
        );
        let n = ServiceNames::new("").unwrap();
        assert_eq!(n.stereo.as_str(), "gousm/v2/stereo");
        assert!(ServiceNames::new(&"x".repeat(300)).is_err());
    }

    #[test]
    fn sample_count_formula() {
        assert_eq!(Qos::frames().samples(), 9);
        assert_eq!(Qos::disparity().samples(), 17);
    }

    #[test]
    fn clock_is_monotonic() {
        let a = monotonic_ns();
        let b = monotonic_ns();
        assert!(b >= a && a > 0);
    }
}
