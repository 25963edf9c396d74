//! A terminal progress bar over the step budget, with the recent training return.

use super::{Callback, CallbackError, Flow, LoopContext};
use crate::a2c::UpdateStats;
use crate::learner::Learner;

/// Draws steps done of the budget, the rate, the time left and the mean return of the recent
/// training episodes on standard error; cleared when the run ends.
#[derive(Debug)]
pub struct ProgressBar {
    bar: indicatif::ProgressBar,
}

impl ProgressBar {
    /// A bar drawn on standard error (`hidden`: drawn nowhere, for quiet runs).
    pub fn new(hidden: bool) -> Self {
        let bar = if hidden {
            indicatif::ProgressBar::hidden()
        } else {
            indicatif::ProgressBar::new(0)
        };
        bar.set_style(
            indicatif::ProgressStyle::with_template(
                "{elapsed_precise} [{bar:30}] {human_pos}/{human_len} steps  {per_sec}  ETA {eta}  {msg}",
            )
            .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar())
            .progress_chars("=> "),
        );
        Self { bar }
    }
}

impl<L: Learner> Callback<L> for ProgressBar {
    fn on_training_start(
        &mut self,
        learner: &L,
        ctx: &mut LoopContext,
    ) -> Result<(), CallbackError> {
        self.bar.set_length(ctx.total_steps());
        self.bar
            .set_position(learner.steps().min(ctx.total_steps()));
        self.bar.reset_eta();
        Ok(())
    }

    fn on_rollout_end(
        &mut self,
        learner: &L,
        _stats: &UpdateStats,
        ctx: &mut LoopContext,
    ) -> Result<Flow, CallbackError> {
        self.bar
            .set_position(learner.steps().min(ctx.total_steps()));
        if let Some(r) = learner.recent_mean_return() {
            self.bar.set_message(format!("last-20 return {r:.1}"));
        }
        Ok(Flow::Continue)
    }

    fn on_training_end(
        &mut self,
        _learner: &L,
        _ctx: &mut LoopContext,
    ) -> Result<(), CallbackError> {
        self.bar.finish_and_clear();
        Ok(())
    }
}
