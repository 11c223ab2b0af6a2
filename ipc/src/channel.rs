//! The generic part of both services: a publish-subscribe service of byte payloads (`[Bytes64]`) with a
//! typed user header, plus an event service for wake-ups. Used by [`crate::frame`] and
//! [`crate::disparity`]; of the generic part only [`ServiceSubscriber`] is public, as
//! [`crate::FrameSubscriber`] and [`crate::DisparitySubscriber`].
//!
//! Receiving: `Receiver::receive_latest` drains everything queued, validates every header,
//! keeps the newest valid sample ("latest wins") and counts the rest:
//! - `superseded`: received but replaced by a newer sample in the same drain,
//! - `lost`: sequence-number gaps between consecutive valid samples that are not explained by
//!   rejected samples (overwritten in the subscriber queue by safe overflow, or sent before the
//!   subscriber connected in between),
//! - `rejected`: malformed headers, also counted by cause (`rejected_by`); logged with their
//!   cause, rate-limited per cause (see [`RejectLog`]),
//! - `restarts`: the samples now come from a different publisher, or the sequence number went
//!   backwards (a restarted camera): a new stream, no gap counted.

use std::fmt::Debug;
use std::time::{Duration, Instant};

use iceoryx2::identifiers::UniquePublisherId;
use iceoryx2::port::ReceiveError;
use iceoryx2::port::listener::{Listener, ListenerWaitError};
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use iceoryx2::sample::Sample;
use iceoryx2::sample_mut::SampleMut;
use iceoryx2::service::port_factory::event::PortFactory as EventFactory;
use iceoryx2::service::port_factory::publish_subscribe::PortFactory as PubSubFactory;

use crate::layout::{Bytes64, Malformed, RejectCause, RejectCounts, as_bytes, blocks_for};
use crate::service::{Qos, Result, ServiceNames, service_err};

mod sealed {
    /// Only this crate's two headers travel in its services.
    pub trait Sealed {}
}
pub(crate) use sealed::Sealed;

/// A header type that travels in a service of this crate ([`crate::layout::FrameHeader`],
/// [`crate::layout::DisparityHeader`]); sealed.
pub trait WireHeader: Sealed + Debug + Default + Copy + ZeroCopySend + 'static {
    /// What validation extracts (geometry or layout).
    type Valid: Copy + Debug;
    /// A received, validated sample as the subscriber hands it out.
    type View;
    fn check(&self, payload_len: usize) -> Result<Self::Valid, Malformed>;
    /// Frame id (frames) or source frame id (disparity).
    fn sequence(&self) -> u64;
    /// The sample with what its validation extracted, as the typed view.
    fn view(sample: SampleOf<Self>, valid: Self::Valid) -> Self::View;
    /// The publish-subscribe and the event service of this header.
    fn services(names: &ServiceNames) -> (&ServiceName, &ServiceName);
    /// The buffer counts every process opening the service uses by default.
    fn default_qos() -> Qos;
}

/// The plumbing of one service, the same for both: `$header` is validated (its `validate`) into
/// `$valid`, sequenced by its field `$seq`, handed out as `$view { sample, $field }` (whose
/// `Debug` shows the header), and lives on `names.$service` / `names.$event` with
/// `Qos::$qos()` by default.
macro_rules! wire_service {
    (
        $header:ty => $view:ident { $field:ident: $valid:ty },
        sequence: $seq:ident,
        services: ($service:ident, $event:ident),
        qos: $qos:ident $(,)?
    ) => {
        impl $crate::channel::Sealed for $header {}

        impl $crate::channel::WireHeader for $header {
            type Valid = $valid;
            type View = $view;
            fn check(
                &self,
                payload_len: usize,
            ) -> $crate::service::Result<$valid, $crate::layout::Malformed> {
                self.validate(payload_len)
            }
            fn sequence(&self) -> u64 {
                self.$seq
            }
            fn view(sample: $crate::channel::SampleOf<Self>, $field: $valid) -> $view {
                $view { sample, $field }
            }
            fn services(
                names: &$crate::service::ServiceNames,
            ) -> (
                &iceoryx2::prelude::ServiceName,
                &iceoryx2::prelude::ServiceName,
            ) {
                (&names.$service, &names.$event)
            }
            fn default_qos() -> $crate::service::Qos {
                $crate::service::Qos::$qos()
            }
        }

        impl std::fmt::Debug for $view {
            fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
                f.debug_struct(stringify!($view))
                    .field("header", self.header())
                    .finish_non_exhaustive()
            }
        }
    };
}
pub(crate) use wire_service;

/// How a subscriber waits for the next sample.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum WakeMode {
    /// Sleep on the event service's listener (the publisher notifies after every send); the
    /// listener is always drained, and a timeout bounds every sleep (fallback if notifications
    /// were merged or lost). Costs a process wake-up (~100+ us on a small VM).
    #[default]
    Event,
    /// Spin on `receive()`: lowest latency (a few us), burns one core.
    BusyPoll,
}

gousm_geom::from_str_by_name!(
    WakeMode,
    |s| format!("unknown wake mode {s:?} (expected event or poll)"),
    {
        "event" => WakeMode::Event,
        "poll" | "busy-poll" | "busy" => WakeMode::BusyPoll,
    }
);

/// Counters of a subscriber (see the module docs).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct ReceiveStats {
    /// Valid samples handed to the caller.
    pub delivered: u64,
    /// Received but replaced by a newer one in the same drain.
    pub superseded: u64,
    /// Missing sequence numbers not explained by rejections.
    pub lost: u64,
    /// Malformed headers.
    pub rejected: u64,
    /// The same, by cause.
    pub rejected_by: RejectCounts,
    /// A new publisher, or the sequence went backwards (camera restarted).
    pub restarts: u64,
    /// Sequence number of the first valid sample seen.
    pub first_seq: Option<u64>,
    /// Sequence number of the newest valid sample seen.
    pub last_seq: Option<u64>,
    /// Times the watchdog reported a missing publisher.
    pub watchdog_reports: u64,
}

impl ReceiveStats {
    /// Frames the publisher sent that the caller did not get: `superseded + lost`.
    pub fn dropped(&self) -> u64 {
        self.superseded + self.lost
    }
}

/// Result of a wait.
#[derive(Debug)]
pub enum Wait<T> {
    /// The newest valid sample.
    Sample(T),
    /// Nothing valid arrived within the timeout.
    Timeout,
    /// Nothing arrived for longer than the watchdog deadline (reported once per outage; waiting
    /// again continues to wait).
    Missing { since_last: Duration },
}

impl<T> Wait<T> {
    /// The same outcome with the sample converted (e.g. a raw sample into a typed view).
    pub fn map<U>(self, f: impl FnOnce(T) -> U) -> Wait<U> {
        match self {
            Wait::Sample(t) => Wait::Sample(f(t)),
            Wait::Timeout => Wait::Timeout,
            Wait::Missing { since_last } => Wait::Missing { since_last },
        }
    }
}

pub(crate) struct Sender<H: WireHeader> {
    services: Services<H>,
    pub publisher: Publisher<ipc::Service, [Bytes64], H>,
    pub notifier: Notifier<ipc::Service>,
    pub payload_bytes: usize,
}

/// A loaned, not yet published sample of a wire service: the sample, the sender it goes back
/// through, and `P`, what the payload holds ([`crate::LoanedFrame`]: the bytes of one image,
/// [`crate::LoanedDisparity`]: the section layout). Written in place, then published.
pub struct Loan<'a, H: WireHeader, P> {
    pub(crate) sample: SampleMut<ipc::Service, [Bytes64], H>,
    sender: &'a Sender<H>,
    pub(crate) payload: P,
}

impl<H: WireHeader, P> Loan<'_, H, P> {
    /// The header as the publisher's `loan` prefilled it. Anything may be changed (tests write
    /// malformed headers on purpose).
    pub fn header_mut(&mut self) -> &mut H {
        self.sample.user_header_mut()
    }

    pub fn header(&self) -> &H {
        self.sample.user_header()
    }

    /// Sends the sample and notifies the subscribers.
    pub(crate) fn send(self) -> Result<()> {
        self.sender.send(self.sample)?;
        Ok(())
    }
}

/// The publish-subscribe service and its event service, as either end opens them; held for as
/// long as the end's ports.
struct Services<H: WireHeader> {
    name: ServiceName,
    pubsub: PubSubFactory<ipc::Service, [Bytes64], H>,
    event: EventFactory<ipc::Service>,
}

impl<H: WireHeader> Services<H> {
    fn open(
        node: &Node<ipc::Service>,
        name: &ServiceName,
        event_name: &ServiceName,
        qos: &Qos,
    ) -> Result<Self> {
        let pubsub = node
            .service_builder(name)
            .publish_subscribe::<[Bytes64]>()
            .user_header::<H>()
            .enable_safe_overflow(true)
            .history_size(qos.history)
            .subscriber_max_buffer_size(qos.subscriber_buffer)
            .subscriber_max_borrowed_samples(qos.subscriber_borrowed)
            .max_publishers(qos.max_publishers)
            .max_subscribers(qos.max_subscribers)
            .max_nodes(qos.max_nodes)
            .open_or_create()
            .map_err(|e| service_err(name, "open or create the publish-subscribe service", e))?;
        let event = node
            .service_builder(event_name)
            .event()
            .open_or_create()
            .map_err(|e| service_err(event_name, "open or create the event service", e))?;
        Ok(Self {
            name: *name,
            pubsub,
            event,
        })
    }
}

impl<H: WireHeader> Sender<H> {
    pub fn new(
        node: &Node<ipc::Service>,
        name: &ServiceName,
        event_name: &ServiceName,
        qos: &Qos,
        payload_bytes: usize,
    ) -> Result<Self> {
        let services = Services::open(node, name, event_name, qos)?;
        let publisher = services
            .pubsub
            .publisher_builder()
            .initial_max_slice_len(blocks_for(payload_bytes))
            .allocation_strategy(AllocationStrategy::Static)
            .max_loaned_samples(qos.publisher_loaned)
            .create()
            .map_err(|e| service_err(name, "create a publisher", e))?;
        let notifier = services
            .event
            .notifier_builder()
            .create()
            .map_err(|e| service_err(event_name, "create a notifier", e))?;
        Ok(Self {
            services,
            publisher,
            notifier,
            payload_bytes,
        })
    }

    /// Loans a sample of `payload_bytes` (rounded up to 64-byte blocks), header defaulted
    /// (invalid until filled in), `payload` describing what it holds.
    pub fn loan<P>(&self, payload: P) -> Result<Loan<'_, H, P>> {
        let sample = self
            .publisher
            .loan_slice_uninit(blocks_for(self.payload_bytes))
            .map_err(|e| service_err(&self.services.name, "loan a sample", e))?;
        // SAFETY: the payload lives in a POSIX shared-memory data segment that the OS zero-fills
        // when it is created, and that is only ever written with initialised bytes (this crate
        // writes `u8`/`u16`/`f32` values into it). Every byte of the loaned slice therefore holds
        // an initialised byte (`Bytes64` is plain bytes); skipping `write_from_fn` avoids touching 2.8 MB per frame twice.
        let sample = unsafe { sample.assume_init() };
        Ok(Loan {
            sample,
            sender: self,
            payload,
        })
    }

    /// Sends and notifies the listeners. Returns the number of subscribers reached.
    pub fn send(&self, sample: SampleMut<ipc::Service, [Bytes64], H>) -> Result<usize> {
        let n = sample
            .send()
            .map_err(|e| service_err(&self.services.name, "send a sample", e))?;
        // A failed notification only costs the subscribers a timeout-fallback wake-up.
        let _ = self.notifier.notify();
        Ok(n)
    }

    pub fn subscriber_count(&self) -> usize {
        self.services
            .pubsub
            .dynamic_config()
            .number_of_subscribers()
    }
}

pub(crate) struct Receiver<H: WireHeader> {
    services: Services<H>,
    subscriber: Subscriber<ipc::Service, [Bytes64], H>,
    listener: Listener<ipc::Service>,
    state: RecvState,
    pub mode: WakeMode,
    pub watchdog: Duration,
}

struct RecvState {
    stats: ReceiveStats,
    last_origin: Option<UniquePublisherId>,
    rejected_since_valid: u64,
    last_valid_at: Instant,
    watchdog_reported: bool,
    log: RejectLog,
}

/// Rate limit of rejection log lines: per cause, the first rejection is logged, then at most one
/// line per [`RejectLog::INTERVAL`], which also says how many of that cause went unlogged. A
/// cause that keeps coming is therefore named once per interval for as long as it lasts, and a
/// new cause is named at once.
#[derive(Clone, Debug, Default)]
pub struct RejectLog {
    last_line: [Option<Instant>; RejectCause::ALL.len()],
    unlogged: [u64; RejectCause::ALL.len()],
}

impl RejectLog {
    pub const INTERVAL: Duration = Duration::from_secs(1);

    /// Whether a rejection of `cause` at `now` gets a log line; if so, how many rejections of that
    /// cause were not logged since its previous line.
    pub fn admit(&mut self, cause: RejectCause, now: Instant) -> Option<u64> {
        let k = cause as usize;
        let due = self.last_line[k].is_none_or(|t| now.duration_since(t) >= Self::INTERVAL);
        if due {
            self.last_line[k] = Some(now);
            Some(std::mem::take(&mut self.unlogged[k]))
        } else {
            self.unlogged[k] += 1;
            None
        }
    }
}

fn log_rejection(name: &ServiceName, state: &mut RecvState, why: &Malformed) {
    let cause = why.cause();
    if let Some(unlogged) = state.log.admit(cause, Instant::now()) {
        let more = if unlogged > 0 {
            format!(" ({unlogged} more {} rejections not logged)", cause.name())
        } else {
            String::new()
        };
        eprintln!(
            "gousm-ipc: {}: rejected malformed sample #{} ({}): {why}{more}",
            name.as_str(),
            state.stats.rejected,
            cause.name()
        );
    }
}

pub(crate) type SampleOf<H> = Sample<ipc::Service, [Bytes64], H>;

fn drain_latest<H: WireHeader>(
    name: &ServiceName,
    subscriber: &Subscriber<ipc::Service, [Bytes64], H>,
    state: &mut RecvState,
) -> Result<Option<(SampleOf<H>, H::Valid)>> {
    let mut latest: Option<(SampleOf<H>, H::Valid)> = None;
    loop {
        let sample = match subscriber.receive() {
            Ok(Some(s)) => s,
            Ok(None) => break,
            // The caller still holds samples and our candidate uses the last borrow slot: a
            // newer sample is queued, so release the candidate (superseded) and take that one.
            Err(ReceiveError::ExceedsMaxBorrows) if latest.is_some() => {
                latest = None;
                state.stats.superseded += 1;
                continue;
            }
            Err(e) => return Err(service_err(name, "receive", e)),
        };
        let header = *sample.user_header();
        match header.check(as_bytes(sample.payload()).len()) {
            Err(why) => {
                state.stats.rejected += 1;
                state.stats.rejected_by.add(why.cause());
                state.rejected_since_valid += 1;
                log_rejection(name, state, &why);
            }
            Ok(valid) => {
                let seq = header.sequence();
                let origin = sample.origin();
                let s = &mut state.stats;
                let same_publisher = state.last_origin.is_none_or(|o| o == origin);
                match s.last_seq {
                    None => s.first_seq = Some(seq),
                    Some(last) if seq > last && same_publisher => {
                        let gap = seq - last - 1;
                        s.lost += gap - gap.min(state.rejected_since_valid);
                    }
                    // A new publisher (restarted camera) or the sequence went back: new stream.
                    Some(_) => s.restarts += 1,
                }
                state.last_origin = Some(origin);
                s.last_seq = Some(seq);
                state.rejected_since_valid = 0;
                if latest.replace((sample, valid)).is_some() {
                    s.superseded += 1;
                }
            }
        }
    }
    if latest.is_some() {
        state.stats.delivered += 1;
        state.last_valid_at = Instant::now();
        state.watchdog_reported = false;
    }
    Ok(latest)
}

impl<H: WireHeader> Receiver<H> {
    pub fn new(
        node: &Node<ipc::Service>,
        name: &ServiceName,
        event_name: &ServiceName,
        qos: &Qos,
    ) -> Result<Self> {
        // The steps of `Sender::new`, on iceoryx2's subscriber and listener builders: other
        // types than the publisher and notifier ones, with no trait in common.
        let services = Services::open(node, name, event_name, qos)?;
        let subscriber = services
            .pubsub
            .subscriber_builder()
            .buffer_size(qos.subscriber_buffer)
            .create()
            .map_err(|e| service_err(name, "create a subscriber", e))?;
        let listener = services
            .event
            .listener_builder()
            .create()
            .map_err(|e| service_err(event_name, "create a listener", e))?;
        Ok(Self {
            services,
            subscriber,
            listener,
            state: RecvState {
                stats: ReceiveStats::default(),
                last_origin: None,
                rejected_since_valid: 0,
                last_valid_at: Instant::now(),
                watchdog_reported: false,
                log: RejectLog::default(),
            },
            mode: WakeMode::Event,
            watchdog: Duration::from_secs(1),
        })
    }

    pub fn stats(&self) -> ReceiveStats {
        self.state.stats
    }

    pub fn since_last(&self) -> Duration {
        self.state.last_valid_at.elapsed()
    }

    pub fn publisher_count(&self) -> usize {
        self.services.pubsub.dynamic_config().number_of_publishers()
    }

    fn drain_listener(&self) {
        // Consume pending notifications so the next sleep blocks until a new one.
        let _ = self.listener.try_wait(|_| {});
    }

    /// Non-blocking: the newest valid sample queued now, if any.
    pub fn receive_latest(&mut self) -> Result<Option<(SampleOf<H>, H::Valid)>> {
        drain_latest(&self.services.name, &self.subscriber, &mut self.state)
    }

    fn check_watchdog(&mut self) -> Option<Duration> {
        let since = self.state.last_valid_at.elapsed();
        if since >= self.watchdog && !self.state.watchdog_reported {
            self.state.watchdog_reported = true;
            self.state.stats.watchdog_reports += 1;
            eprintln!(
                "gousm-ipc: {}: watchdog: no valid sample for {:.2} s (publisher missing?)",
                self.services.name.as_str(),
                since.as_secs_f64()
            );
            return Some(since);
        }
        None
    }

    /// Waits up to `timeout` for the newest valid sample in the configured [`WakeMode`].
    pub fn wait_latest(&mut self, timeout: Duration) -> Result<Wait<(SampleOf<H>, H::Valid)>> {
        let start = Instant::now();
        loop {
            if self.mode == WakeMode::Event {
                self.drain_listener();
            }
            if let Some(s) = self.receive_latest()? {
                if self.mode == WakeMode::BusyPoll {
                    self.drain_listener();
                }
                return Ok(Wait::Sample(s));
            }
            if let Some(since_last) = self.check_watchdog() {
                return Ok(Wait::Missing { since_last });
            }
            let elapsed = start.elapsed();
            if elapsed >= timeout {
                return Ok(Wait::Timeout);
            }
            match self.mode {
                WakeMode::BusyPoll => std::hint::spin_loop(),
                WakeMode::Event => {
                    // Sleep until notified, but never past the timeout or the watchdog deadline,
                    // and at most 50 ms (fallback for merged or lost notifications).
                    let to_watchdog = if self.state.watchdog_reported {
                        Duration::MAX
                    } else {
                        self.watchdog.saturating_sub(self.since_last())
                    };
                    let sleep = (timeout - elapsed)
                        .min(to_watchdog)
                        .min(Duration::from_millis(50))
                        .max(Duration::from_micros(100));
                    match self.listener.timed_wait(|_| {}, sleep) {
                        Ok(_) => {}
                        // SIGINT/SIGTERM woke the sleep: not a failure. Report a timeout so the
                        // caller's loop sees the termination request (`Node::wait`) and stops
                        // cleanly, with its summary.
                        Err(ListenerWaitError::InterruptSignal) => return Ok(Wait::Timeout),
                        Err(e) => {
                            return Err(service_err(
                                &self.services.name,
                                "wait on the listener",
                                e,
                            ));
                        }
                    }
                }
            }
        }
    }

    /// Event loop on an iceoryx2 WaitSet: the listener is attached with the watchdog as its
    /// deadline. `f` gets every newest valid sample and every watchdog report; it returns
    /// `false` to stop. Also stops on SIGINT/SIGTERM (WaitSet termination request). Every wake-up
    /// drains the listener and then the subscriber; a `fallback` timeout bounds each sleep.
    pub fn run_waitset<F>(&mut self, fallback: Duration, mut f: F) -> Result<()>
    where
        F: FnMut(Wait<(SampleOf<H>, H::Valid)>, &ReceiveStats) -> bool,
    {
        let waitset = WaitSetBuilder::new()
            .create::<ipc::Service>()
            .map_err(|e| service_err(&self.services.name, "create a WaitSet", e))?;
        let Self {
            services: Services { name, .. },
            subscriber,
            listener,
            state,
            watchdog,
            ..
        } = self;
        let guard = waitset
            .attach_deadline(&*listener, *watchdog)
            .map_err(|e| service_err(name, "attach the listener to the WaitSet", e))?;
        loop {
            let mut missed = false;
            let result = waitset
                .wait_and_process_once_with_timeout(
                    |id| {
                        if id.has_missed_deadline(&guard) {
                            missed = true;
                        }
                        CallbackProgression::Continue
                    },
                    fallback,
                )
                .map_err(|e| service_err(name, "wait on the WaitSet", e))?;
            let _ = listener.try_wait(|_| {});
            let mut go_on = true;
            if let Some(s) = drain_latest(name, subscriber, state)? {
                go_on = f(Wait::Sample(s), &state.stats);
            } else if missed && !state.watchdog_reported {
                state.watchdog_reported = true;
                state.stats.watchdog_reports += 1;
                let since_last = state.last_valid_at.elapsed();
                eprintln!(
                    "gousm-ipc: {}: watchdog: no valid sample for {:.2} s (publisher missing?)",
                    name.as_str(),
                    since_last.as_secs_f64()
                );
                go_on = f(Wait::Missing { since_last }, &state.stats);
            } else if !missed {
                go_on = f(Wait::Timeout, &state.stats);
            }
            if !go_on {
                return Ok(());
            }
            use iceoryx2::waitset::WaitSetRunResult;
            if matches!(
                result,
                WaitSetRunResult::TerminationRequest | WaitSetRunResult::StopRequest
            ) {
                return Ok(());
            }
        }
    }
}

/// Subscribes to one service of this crate ([`crate::FrameSubscriber`],
/// [`crate::DisparitySubscriber`]): latest sample wins, drops and malformed headers counted. It
/// may start before the publisher and survives publisher restarts.
pub struct ServiceSubscriber<H: WireHeader> {
    rx: Receiver<H>,
}

impl<H: WireHeader> ServiceSubscriber<H> {
    /// Opens (or creates) the service of `H` under `names` with its default [`Qos`]
    /// ([`Qos::frames`], [`Qos::disparity`]).
    pub fn new(node: &Node<ipc::Service>, names: &ServiceNames) -> Result<Self> {
        Self::with_qos(node, names, &H::default_qos())
    }

    pub fn with_qos(node: &Node<ipc::Service>, names: &ServiceNames, qos: &Qos) -> Result<Self> {
        let (service, event) = H::services(names);
        Ok(Self {
            rx: Receiver::new(node, service, event, qos)?,
        })
    }

    /// Wake-up mode of [`Self::wait_latest`] (default [`WakeMode::Event`]).
    pub fn set_wake_mode(&mut self, mode: WakeMode) {
        self.rx.mode = mode;
    }

    /// Watchdog deadline: a wait that sees no valid sample for this long reports
    /// [`Wait::Missing`] once per outage (default 1 s).
    pub fn set_watchdog(&mut self, deadline: Duration) {
        self.rx.watchdog = deadline;
    }

    pub fn stats(&self) -> ReceiveStats {
        self.rx.stats()
    }

    /// Time since the last valid sample (or since creation).
    pub(crate) fn since_last(&self) -> Duration {
        self.rx.since_last()
    }

    /// Publishers currently connected.
    pub fn publisher_count(&self) -> usize {
        self.rx.publisher_count()
    }

    /// Non-blocking: the newest valid sample queued now (older ones counted as superseded,
    /// malformed ones rejected and logged).
    pub fn receive_latest(&mut self) -> Result<Option<H::View>> {
        Ok(self.rx.receive_latest()?.map(|(s, v)| H::view(s, v)))
    }

    /// Waits up to `timeout` for the newest valid sample.
    pub fn wait_latest(&mut self, timeout: Duration) -> Result<Wait<H::View>> {
        Ok(self.rx.wait_latest(timeout)?.map(|(s, v)| H::view(s, v)))
    }

    /// Event loop on an iceoryx2 WaitSet with the watchdog as the listener's deadline; `f`
    /// returns `false` to stop. See `Receiver::run_waitset`.
    pub fn run_waitset<F>(&mut self, fallback: Duration, mut f: F) -> Result<()>
    where
        F: FnMut(Wait<H::View>, &ReceiveStats) -> bool,
    {
        self.rx
            .run_waitset(fallback, |w, stats| f(w.map(|(s, v)| H::view(s, v)), stats))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rejection_log_names_every_cause_once_per_interval() {
        let mut log = RejectLog::default();
        let t0 = Instant::now();
        let ms = |m: u64| t0 + Duration::from_millis(m);
        // First of a cause: logged, nothing unlogged before it.
        assert_eq!(log.admit(RejectCause::Intrinsics, ms(0)), Some(0));
        // Within the interval: counted, not logged...
        for m in 1..=20 {
            assert_eq!(log.admit(RejectCause::Intrinsics, ms(m)), None);
        }
        // ...but another cause is named at once.
        assert_eq!(log.admit(RejectCause::Magic, ms(21)), Some(0));
        // After the interval the cause is named again with the count it skipped, and it keeps
        // being named (not silenced after a fixed number of lines).
        assert_eq!(log.admit(RejectCause::Intrinsics, ms(1000)), Some(20));
        for k in 2..50u64 {
            assert_eq!(log.admit(RejectCause::Intrinsics, ms(1000 * k)), Some(0));
        }
    }
}
