//! The callback trait and what the loop shares with its callbacks.

use epersist_env::EpisodeInfo;

use crate::a2c::UpdateStats;

/// A callback's own failure (a file it could not write, an evaluation that failed), returned
/// from [`crate::learn::learn`] as [`crate::a2c::AgentError::Callback`].
pub type CallbackError = Box<dyn std::error::Error + Send + Sync>;

/// Whether the run goes on after a callback.
#[derive(Debug, Clone, PartialEq)]
pub enum Flow {
    /// Go on.
    Continue,
    /// Stop the run after this round of callbacks, for this reason.
    Stop(StopReason),
}

/// Why a callback stopped a run before its budget.
#[derive(Debug, Clone, PartialEq)]
#[non_exhaustive]
pub enum StopReason {
    /// SIGINT (Ctrl-C) or SIGTERM arrived ([`super::StopOnInterrupt`]).
    Interrupted,
    /// The recent training return reached its threshold ([`super::StopOnReturnThreshold`]).
    ReturnThreshold {
        /// The threshold.
        threshold: f64,
        /// The mean return that reached it.
        reached: f64,
    },
    /// A user's callback's own reason.
    Other(String),
}

/// What the loop shares with its callbacks: the run's seed and segment, the budget, and the
/// scalars recorded for the loggers.
#[derive(Debug, Clone)]
pub struct LoopContext {
    seed: u64,
    segment: u64,
    total_steps: u64,
    restart: bool,
    records: Vec<(String, f64)>,
}

impl LoopContext {
    /// The context of a loop starting `segment` of the run seeded by `seed`; its first rollout
    /// resets the environments.
    pub(crate) fn new(seed: u64, segment: u64, total_steps: u64) -> Self {
        Self {
            seed,
            segment,
            total_steps,
            restart: true,
            records: Vec::new(),
        }
    }

    /// The run seed.
    pub fn seed(&self) -> u64 {
        self.seed
    }

    /// The current segment: the environments were last reset at its start.
    pub fn segment(&self) -> u64 {
        self.segment
    }

    /// The run's step budget.
    pub fn total_steps(&self) -> u64 {
        self.total_steps
    }

    /// Starts a new segment: the environments are reset (with the segment's seed) before the
    /// next rollout. A checkpoint saved right after this call resumes bit for bit, since a
    /// resumed run starts with the same reset. Calls before that reset start one segment only,
    /// so two callbacks restarting in the same round save the same segment.
    pub fn restart_envs(&mut self) {
        if !self.restart {
            self.segment += 1;
            self.restart = true;
        }
    }

    /// Records a scalar (a TensorBoard tag such as `eval/return`) at the current step; every
    /// callback's `on_log` gets it at the end of the round.
    pub fn record(&mut self, tag: impl Into<String>, value: f64) {
        self.records.push((tag.into(), value));
    }

    /// Whether the environments are due a reset, clearing the request.
    pub(crate) fn take_restart(&mut self) -> bool {
        std::mem::take(&mut self.restart)
    }

    /// The records so far, leaving none.
    pub(crate) fn take_records(&mut self) -> Vec<(String, f64)> {
        std::mem::take(&mut self.records)
    }
}

/// Something the learner loop calls at its fixed points (SB3's `BaseCallback`). Every method
/// has a default that does nothing, so a callback implements only what it watches. `L` is the
/// learner type ([`crate::a2c::A2c`]).
pub trait Callback<L: ?Sized> {
    /// Before the first rollout.
    fn on_training_start(
        &mut self,
        _learner: &L,
        _ctx: &mut LoopContext,
    ) -> Result<(), CallbackError> {
        Ok(())
    }

    /// Before each rollout; [`Flow::Stop`] ends the run before it.
    fn on_rollout_start(
        &mut self,
        _learner: &L,
        _ctx: &mut LoopContext,
    ) -> Result<Flow, CallbackError> {
        Ok(Flow::Continue)
    }

    /// For each training episode the last rollout finished, in the order they ended.
    fn on_episode_end(&mut self, _learner: &L, _episode: &EpisodeInfo) {}

    /// After each rollout and its update, with the update's statistics; [`Flow::Stop`] ends the
    /// run after this round of callbacks.
    fn on_rollout_end(
        &mut self,
        _learner: &L,
        _stats: &UpdateStats,
        _ctx: &mut LoopContext,
    ) -> Result<Flow, CallbackError> {
        Ok(Flow::Continue)
    }

    /// After the loop, however it ended (budget, a stop): a final evaluation or save.
    fn on_training_end(
        &mut self,
        _learner: &L,
        _ctx: &mut LoopContext,
    ) -> Result<(), CallbackError> {
        Ok(())
    }

    /// The scalars recorded in a round (by the loop's statistics and by callbacks), at `step`.
    fn on_log(&mut self, _step: u64, _records: &[(String, f64)]) -> Result<(), CallbackError> {
        Ok(())
    }
}
