//! Stop at the next rollout when the user presses Ctrl-C (SIGINT) or the system asks the process
//! to end (SIGTERM: what systemd, Docker and Kubernetes send), so the run ends with its saves
//! instead of losing the work since the last one.

use std::sync::atomic::{AtomicI32, Ordering};

use super::{Callback, CallbackError, Flow, LoopContext, StopReason};

/// The signal that arrived (0: none), set by the process's handler.
static SIGNAL: AtomicI32 = AtomicI32::new(0);

/// SIGINT's number, which the exit status of an interrupted run is made from (128 + it).
pub const SIGINT: i32 = 2;
/// SIGTERM's number.
pub const SIGTERM: i32 = 15;

/// Stops the run before the next rollout once SIGINT or SIGTERM arrived; the other callbacks'
/// `on_training_end` (a final save) still runs.
///
/// The handlers are installed once per process. Where another handler owns a signal already
/// (an embedding program), that handler keeps it and this callback never stops for it.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct StopOnInterrupt {
    signal: Option<i32>,
}

#[cfg(unix)]
extern "C" fn on_signal(sig: libc::c_int) {
    // Async-signal-safe: one atomic store.
    SIGNAL.store(sig, Ordering::SeqCst);
}

/// Installs the handler for `sig` unless the process already handles or ignores it.
#[cfg(unix)]
fn install_for(sig: libc::c_int) {
    // SAFETY: `sigaction` with a zeroed struct and an empty mask, read first so that a
    // handler someone else installed is kept; `on_signal` only stores into an atomic.
    unsafe {
        let mut old: libc::sigaction = std::mem::zeroed();
        if libc::sigaction(sig, std::ptr::null(), &mut old) != 0
            || old.sa_sigaction != libc::SIG_DFL
        {
            return;
        }
        let mut sa: libc::sigaction = std::mem::zeroed();
        sa.sa_sigaction = on_signal as extern "C" fn(libc::c_int) as libc::sighandler_t;
        sa.sa_flags = libc::SA_RESTART;
        libc::sigemptyset(&mut sa.sa_mask);
        libc::sigaction(sig, &sa, std::ptr::null_mut());
    }
}

impl StopOnInterrupt {
    /// Installs the SIGINT and SIGTERM handlers (once per process) and forgets any earlier
    /// signal.
    pub fn install() -> Self {
        static INSTALLED: std::sync::Once = std::sync::Once::new();
        INSTALLED.call_once(|| {
            #[cfg(unix)]
            {
                install_for(libc::SIGINT);
                install_for(libc::SIGTERM);
            }
            #[cfg(not(unix))]
            {
                let _ = ctrlc::set_handler(|| SIGNAL.store(SIGINT, Ordering::SeqCst));
            }
        });
        SIGNAL.store(0, Ordering::SeqCst);
        Self::default()
    }

    /// Whether this callback stopped the run.
    pub fn interrupted(&self) -> bool {
        self.signal.is_some()
    }

    /// The signal that stopped the run ([`SIGINT`] or [`SIGTERM`]), if one did.
    pub fn signal(&self) -> Option<i32> {
        self.signal
    }
}

impl<L> Callback<L> for StopOnInterrupt {
    fn on_rollout_start(
        &mut self,
        _learner: &L,
        _ctx: &mut LoopContext,
    ) -> Result<Flow, CallbackError> {
        let sig = SIGNAL.load(Ordering::SeqCst);
        if sig != 0 {
            self.signal = Some(sig);
            return Ok(Flow::Stop(StopReason::Interrupted));
        }
        Ok(Flow::Continue)
    }
}
