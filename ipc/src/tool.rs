//! What the command-line tools share: how their `main` reports an error ([`exit_on_error`]), and
//! for the receiving ones (`gousm-sink`, `gousm-record`, the process tests' `gousm-echo`) the
//! check of their `--service-prefix`, `--wake` and `--timeout-s` flags ([`checked_flags`]) and
//! the receive loop over either subscriber, in either wake mode, that stops on a termination
//! request (Ctrl-C, SIGTERM), on a missing publisher when a timeout is set, on the first handler
//! error, or when the handler says it is done.

use std::time::Duration;

use anyhow::Context;

use iceoryx2::prelude::*;

use crate::channel::{ReceiveStats, ServiceSubscriber, Wait, WakeMode, WireHeader};
use crate::service::{IpcError, ServiceNames};

/// The end of a tool's `main`: on an error, prints `tool: error` (with its causes, `{:#}`) to
/// stderr and exits with status 1.
pub fn exit_on_error<E: std::fmt::Display>(tool: &str, result: std::result::Result<(), E>) {
    if let Err(e) = result {
        eprintln!("{tool}: {e:#}");
        std::process::exit(1);
    }
}

/// The wait flags of a receiving tool.
#[derive(clap::Args, Debug, Clone)]
pub struct WaitArgs {
    /// Exit with an error when nothing arrives for S seconds (0 = wait forever; the watchdog
    /// still reports a missing publisher every outage).
    #[arg(long, default_value_t = 0.0)]
    pub timeout_s: f64,
    /// event | poll | waitset
    #[arg(long, default_value = "event")]
    pub wake: String,
}

/// How to wait, checked from [`WaitArgs`].
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct WaitPlan {
    /// Wake mode of the subscriber (the WaitSet loop sleeps on events).
    pub mode: WakeMode,
    /// Run the iceoryx2 WaitSet event loop instead of `wait_latest` calls.
    pub waitset: bool,
    /// Give up after this long without a sample (`None`: wait forever).
    pub timeout: Option<Duration>,
}

impl WaitArgs {
    /// The plan, or one line naming the bad flag.
    pub fn plan(&self) -> std::result::Result<WaitPlan, String> {
        if !(self.timeout_s >= 0.0 && self.timeout_s.is_finite()) {
            return Err(format!("--timeout-s {}: must be >= 0", self.timeout_s));
        }
        let waitset = self.wake == "waitset";
        let mode = if waitset {
            WakeMode::Event
        } else {
            self.wake
                .parse()
                .map_err(|e: String| format!("--wake: {e}"))?
        };
        let timeout = (self.timeout_s > 0.0).then(|| Duration::from_secs_f64(self.timeout_s));
        Ok(WaitPlan {
            mode,
            waitset,
            timeout,
        })
    }
}

/// A receiving tool's `--service-prefix` as service names and its wait flags as a plan, checked
/// (each error names its flag).
pub fn checked_flags(
    service_prefix: &str,
    wait: &WaitArgs,
) -> anyhow::Result<(ServiceNames, WaitPlan)> {
    let names = ServiceNames::new(service_prefix)
        .with_context(|| format!("--service-prefix {service_prefix:?}"))?;
    let plan = wait.plan().map_err(anyhow::Error::msg)?;
    Ok((names, plan))
}

/// Sets `sub` up for `plan` (the watchdog reports after the timeout, or 2 s without one).
pub fn configure<H: WireHeader>(sub: &mut ServiceSubscriber<H>, plan: &WaitPlan) {
    sub.set_wake_mode(plan.mode);
    sub.set_watchdog(plan.timeout.unwrap_or(Duration::from_secs(2)));
}

/// Receives until `handle` returns `Ok(false)` (done) or an error, a termination request
/// arrives, or (with a timeout) the publisher goes missing: then `missing(since_last)` is the
/// error. `handle` gets every newest valid sample and the subscriber's statistics.
pub fn receive_loop<H, E>(
    node: &Node<ipc::Service>,
    sub: &mut ServiceSubscriber<H>,
    plan: &WaitPlan,
    mut handle: impl FnMut(H::View, &ReceiveStats) -> std::result::Result<bool, E>,
    missing: impl Fn(Duration) -> E,
) -> std::result::Result<(), E>
where
    H: WireHeader,
    E: From<IpcError>,
{
    let mut failure: Option<E> = None;
    let mut on_wait = |w: Wait<H::View>, stats: &ReceiveStats| -> bool {
        match w {
            Wait::Sample(s) => match handle(s, stats) {
                Ok(go_on) => go_on,
                Err(e) => {
                    failure = Some(e);
                    false
                }
            },
            Wait::Missing { since_last } if plan.timeout.is_some() => {
                failure = Some(missing(since_last));
                false
            }
            _ => true,
        }
    };
    if plan.waitset {
        sub.run_waitset(Duration::from_millis(50), on_wait)?;
    } else {
        while node.wait(Duration::ZERO).is_ok() {
            let w = sub.wait_latest(Duration::from_millis(100))?;
            let stats = sub.stats();
            if !on_wait(w, &stats) {
                break;
            }
        }
    }
    match failure {
        Some(e) => Err(e),
        None => Ok(()),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn args(timeout_s: f64, wake: &str) -> WaitArgs {
        WaitArgs {
            timeout_s,
            wake: wake.into(),
        }
    }

    #[test]
    fn flags_become_a_plan_or_one_line() {
        let p = args(0.5, "waitset").plan().unwrap();
        assert_eq!(
            p,
            WaitPlan {
                mode: WakeMode::Event,
                waitset: true,
                timeout: Some(Duration::from_millis(500))
            }
        );
        let p = args(0.0, "poll").plan().unwrap();
        assert_eq!(
            (p.mode, p.waitset, p.timeout),
            (WakeMode::BusyPoll, false, None)
        );
        assert!(
            args(-1.0, "event")
                .plan()
                .unwrap_err()
                .contains("--timeout-s -1")
        );
        assert!(args(f64::NAN, "event").plan().is_err());
        assert!(
            args(0.0, "sometimes")
                .plan()
                .unwrap_err()
                .contains("--wake")
        );
    }
}
