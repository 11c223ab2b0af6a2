//! SIGINT / SIGTERM as a flag, for clean shutdown of `gousm run` and `gousm demo`.
//!
//! iceoryx2 installs its own handlers for these signals when its signal handler is first used;
//! [`install`] is cheap and idempotent, so the commands call it again from their wait loops to
//! stay the handler of record.

use std::sync::atomic::{AtomicBool, AtomicI32, Ordering};

static REQUESTED: AtomicBool = AtomicBool::new(false);
static LAST: AtomicI32 = AtomicI32::new(0);

extern "C" fn on_signal(sig: libc::c_int) {
    LAST.store(sig, Ordering::SeqCst);
    REQUESTED.store(true, Ordering::SeqCst);
}

/// Installs the handler for SIGINT and SIGTERM (async-signal-safe: it only stores atomics).
pub fn install() {
    // SAFETY: the handler only touches atomics; sigaction is given a fully initialised struct.
    unsafe {
        let mut sa: libc::sigaction = std::mem::zeroed();
        sa.sa_sigaction = on_signal as *const () as libc::sighandler_t;
        sa.sa_flags = libc::SA_RESTART;
        libc::sigemptyset(&mut sa.sa_mask);
        libc::sigaction(libc::SIGINT, &sa, std::ptr::null_mut());
        libc::sigaction(libc::SIGTERM, &sa, std::ptr::null_mut());
    }
}

/// True once SIGINT or SIGTERM arrived.
pub fn requested() -> bool {
    REQUESTED.load(Ordering::SeqCst)
}

/// The last signal received (0 = none).
pub fn last() -> i32 {
    LAST.load(Ordering::SeqCst)
}
