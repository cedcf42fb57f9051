//! SIGTERM/SIGINT/SIGHUP handling of our own (iceoryx2 runs with `SignalHandlingMode::Disabled`):
//! the handler only sets a flag, which every loop polls once per cycle. Handlers are installed
//! without `SA_RESTART`, so a blocking sleep or wait returns early with EINTR.

use core::sync::atomic::{AtomicBool, AtomicI32, Ordering};

static STOP: AtomicBool = AtomicBool::new(false);
static LAST_SIGNAL: AtomicI32 = AtomicI32::new(0);

extern "C" fn on_signal(sig: libc::c_int) {
    LAST_SIGNAL.store(sig, Ordering::Relaxed);
    STOP.store(true, Ordering::Release);
}

/// Installs the SIGTERM, SIGINT and SIGHUP handlers: each requests the ordered stop (a dropped
/// ssh session sends SIGHUP; its default action would kill the launcher with no stop and no
/// report). SIGPIPE and SIGXFSZ are ignored.
pub fn install() {
    for sig in [libc::SIGTERM, libc::SIGINT, libc::SIGHUP] {
        // SAFETY: a zeroed sigaction with a plain handler that only touches atomics.
        unsafe {
            let mut sa: libc::sigaction = core::mem::zeroed();
            sa.sa_sigaction = on_signal as *const () as usize;
            sa.sa_flags = 0;
            libc::sigemptyset(&mut sa.sa_mask);
            libc::sigaction(sig, &sa, core::ptr::null_mut());
        }
    }
    // A closed pipe (stdout to `head`) or a file-size limit is an error to report, not a
    // reason to die: EPIPE and EFBIG come back from the write instead.
    // SAFETY: setting a signal's disposition to "ignore".
    unsafe {
        libc::signal(libc::SIGPIPE, libc::SIG_IGN);
        libc::signal(libc::SIGXFSZ, libc::SIG_IGN);
    }
}

/// Whether a stop was requested.
#[inline]
pub fn stop_requested() -> bool {
    STOP.load(Ordering::Acquire)
}

/// Requests a stop from inside the process.
pub fn request_stop() {
    STOP.store(true, Ordering::Release);
}

/// The last signal received (0 = none).
pub fn last_signal() -> i32 {
    LAST_SIGNAL.load(Ordering::Relaxed)
}

/// Asks the kernel to send SIGTERM to this process when its parent (the launcher) dies, then
/// checks that the parent is still the launcher that started it
/// ([`crate::heartbeat::ENV_PARENT_PID`]): a launcher that died (even by SIGKILL) before the
/// `prctl` would never signal, so the process exits at once instead of running unsupervised.
pub fn die_with_parent() {
    // SAFETY: plain prctl and getppid.
    unsafe { libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGTERM) };
    let expected = std::env::var(crate::heartbeat::ENV_PARENT_PID).ok().and_then(|p| p.parse::<i32>().ok());
    if let Some(p) = expected {
        // SAFETY: getppid has no preconditions.
        if unsafe { libc::getppid() } != p {
            crate::elogln!("backdrive stage: the launcher (pid {p}) is gone; exiting");
            std::process::exit(1);
        }
    }
}
