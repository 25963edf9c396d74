//! Stop at the next rollout when the user presses Ctrl-C, so the run ends with its saves
//! instead of losing the work since the last one.

use std::sync::atomic::{AtomicBool, Ordering};

use super::{Callback, CallbackError, Flow, LoopContext, StopReason};

/// Set by the process's Ctrl-C handler.
static INTERRUPTED: AtomicBool = AtomicBool::new(false);

/// Stops the run before the next rollout once Ctrl-C (SIGINT) arrived; the other callbacks'
/// `on_training_end` (a final save) still runs.
///
/// The handler is installed once per process. Where another handler owns SIGINT (an embedding
/// program), Ctrl-C keeps that handler's effect and this callback never stops the run.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct StopOnInterrupt {
    interrupted: bool,
}

impl StopOnInterrupt {
    /// Installs the Ctrl-C handler (once per process) and forgets any earlier Ctrl-C.
    pub fn install() -> Self {
        static INSTALLED: std::sync::Once = std::sync::Once::new();
        INSTALLED.call_once(|| {
            let _ = ctrlc::set_handler(|| INTERRUPTED.store(true, Ordering::SeqCst));
        });
        INTERRUPTED.store(false, Ordering::SeqCst);
        Self::default()
    }

    /// Whether this callback stopped the run.
    pub fn interrupted(&self) -> bool {
        self.interrupted
    }
}

impl<L> Callback<L> for StopOnInterrupt {
    fn on_rollout_start(
        &mut self,
        _learner: &L,
        _ctx: &mut LoopContext,
    ) -> Result<Flow, CallbackError> {
        if INTERRUPTED.load(Ordering::SeqCst) {
            self.interrupted = true;
            return Ok(Flow::Stop(StopReason::Interrupted));
        }
        Ok(Flow::Continue)
    }
}
