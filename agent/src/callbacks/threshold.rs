//! Stop when the recent training return reaches a threshold (SB3's
//! `StopTrainingOnRewardThreshold`).

use super::{Callback, CallbackError, Flow, LoopContext, StopReason};
use crate::a2c::UpdateStats;
use crate::learner::Learner;

/// Stops the run once the learner's mean return over its recent training episodes
/// ([`Learner::recent_mean_return`], the last 20 for A2C) reaches `threshold`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StopOnReturnThreshold {
    threshold: f64,
    reached: bool,
}

impl StopOnReturnThreshold {
    /// A stop at `threshold` (CartPole-v1's "solved" is 475).
    pub fn new(threshold: f64) -> Self {
        Self {
            threshold,
            reached: false,
        }
    }

    /// Whether the threshold was reached.
    pub fn reached(&self) -> bool {
        self.reached
    }
}

impl<L: Learner> Callback<L> for StopOnReturnThreshold {
    fn on_rollout_end(
        &mut self,
        learner: &L,
        _stats: &UpdateStats,
        _ctx: &mut LoopContext,
    ) -> Result<Flow, CallbackError> {
        match learner.recent_mean_return() {
            Some(r) if r >= self.threshold => {
                self.reached = true;
                Ok(Flow::Stop(StopReason::ReturnThreshold {
                    threshold: self.threshold,
                    reached: r,
                }))
            }
            _ => Ok(Flow::Continue),
        }
    }
}
