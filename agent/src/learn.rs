//! The learner loop every training run goes through: roll out, update, and let callbacks watch,
//! evaluate, save or stop (Stable-Baselines3's `model.learn(total_timesteps, callback)`).
//!
//! The command line's `train` runs this same loop with its own callbacks; a library user runs it
//! on any [`Env`] with the built-in ones (see [`crate::callbacks`]) or their own.

use std::time::Instant;

use epersist_env::{Env, VecEnv};

use crate::a2c::{A2c, AgentError};
use crate::callbacks::{Callback, Flow, LoopContext, StopReason};
pub use crate::learner::Learner;

/// Updates between two records of the training statistics (`train/*`, `rollout/ep_return`,
/// `time/steps_per_s`) when [`LearnOptions::log_interval`] is not set.
pub const DEFAULT_LOG_INTERVAL: u64 = 20;

/// How a call of [`learn`] runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[must_use]
pub struct LearnOptions {
    /// The step budget, counted on the learner's own step count (which includes earlier calls
    /// and a loaded checkpoint's steps, as SB3's `learn(…, reset_num_timesteps=False)`): the
    /// loop stops at the first update that reaches it, and does nothing if the learner is there
    /// already.
    pub total_steps: u64,
    /// The run seed: segment 0 resets environment `i` with `seed + i`.
    pub seed: u64,
    /// The segment the first rollout starts ([`LoopContext::segment`]): 0 for a new run, the
    /// saved one to resume.
    pub segment: u64,
    /// Updates between records of the training statistics.
    pub log_interval: u64,
}

impl LearnOptions {
    /// A new run of `total_steps` seeded by `seed`, recording statistics every
    /// [`DEFAULT_LOG_INTERVAL`] updates.
    pub fn new(total_steps: u64, seed: u64) -> Self {
        Self {
            total_steps,
            seed,
            segment: 0,
            log_interval: DEFAULT_LOG_INTERVAL,
        }
    }

    /// Continues a run at `segment` (what a resumed run saved).
    pub fn resume_at(mut self, segment: u64) -> Self {
        self.segment = segment;
        self
    }

    /// Records the training statistics every `updates` updates (0: never).
    pub fn log_interval(mut self, updates: u64) -> Self {
        self.log_interval = updates;
        self
    }
}

/// How a call of [`learn`] ended.
#[derive(Debug, Clone, PartialEq)]
pub struct LearnOutcome {
    /// Environment steps taken in this call.
    pub steps: u64,
    /// Updates done in this call.
    pub updates: u64,
    /// The callback's reason when one stopped the run before the budget (`None`: the budget
    /// was reached).
    pub stopped: Option<StopReason>,
    /// Wall time of the call, seconds, callbacks included.
    pub wall_s: f64,
}

/// Seed of segment `k`'s environment reset (segment 0 is the run seed itself).
///
/// Environments restart at each segment so that a run resumed from the checkpoint saved at a
/// segment's start rebuilds exactly the environment state an uninterrupted run has.
pub fn segment_seed(seed: u64, segment: u64) -> u64 {
    if segment == 0 {
        seed
    } else {
        // SplitMix64 of (seed, segment): far from the `seed + i` training and eval seeds.
        let mut z = seed ^ segment.wrapping_mul(0x9E37_79B9_7F4A_7C15);
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }
}

/// Trains `learner` on `envs` until its step count reaches `options.total_steps` or a callback
/// stops it.
///
/// Each call is one loop: its first rollout resets the environments with the seed of
/// `options.segment`. To go on with a run rather than start its environments afresh, pass the
/// segment it saved (`LearnOptions::resume_at`, [`crate::callbacks::ResumePoint`]).
///
/// Each iteration: every callback's `on_rollout_start` (any may stop the run), a reset of the
/// environments when the segment changed, one rollout and one update, `on_episode_end` for each
/// episode the rollout finished, `on_rollout_end` with the update's statistics, then `on_log`
/// with what was recorded. After the loop, `on_training_end` (a final evaluation and save, say)
/// and a last `on_log`. A failed update ends the call with its error at once: the callbacks'
/// files stay as they were at their last save.
///
/// The loop runs where it is called; calling it from a rayon worker (inside `rayon::scope`)
/// lets the rollout's fork-join hand work to the other workers directly.
///
/// ```
/// use epersist_agent::a2c::A2c;
/// use epersist_agent::callbacks::{Callback, StopOnReturnThreshold};
/// use epersist_agent::config::A2cConfig;
/// use epersist_agent::learn::{LearnOptions, learn};
/// use epersist_env::{CartPole, VecEnv};
///
/// let mut envs = VecEnv::from_fn(8, |_| CartPole::new()).unwrap();
/// let mut agent = A2c::new(A2cConfig::default(), &CartPole::new(), 8, 0).unwrap();
/// let mut stop = StopOnReturnThreshold::new(475.0);
/// let outcome = learn(&mut agent, &mut envs, LearnOptions::new(2_000, 0), &mut [&mut stop]).unwrap();
/// assert!(outcome.steps >= 2_000 || outcome.stopped.is_some());
/// ```
pub fn learn<L: Learner, E: Env>(
    learner: &mut L,
    envs: &mut VecEnv<E>,
    options: LearnOptions,
    callbacks: &mut [&mut (dyn Callback<L> + Send)],
) -> Result<LearnOutcome, AgentError> {
    let t0 = Instant::now();
    let (start_steps, start_updates) = (learner.steps(), learner.updates());
    let mut ctx = LoopContext::new(options.seed, options.segment, options.total_steps);
    learner.set_planned_steps(options.total_steps);
    for cb in callbacks.iter_mut() {
        cb.on_training_start(learner, &mut ctx)
            .map_err(AgentError::Callback)?;
    }
    let (mut last_log_t, mut last_log_steps) = (Instant::now(), start_steps);
    let mut stopped = None;
    while learner.steps() < options.total_steps {
        for cb in callbacks.iter_mut() {
            if let Flow::Stop(why) = cb
                .on_rollout_start(learner, &mut ctx)
                .map_err(AgentError::Callback)?
            {
                stopped.get_or_insert(why);
            }
        }
        if stopped.is_some() {
            break;
        }
        if ctx.take_restart() {
            learner.start(envs, segment_seed(options.seed, ctx.segment()))?;
        }
        learner.collect(envs)?;
        let stats = learner.update()?;
        let step = learner.steps();
        if options.log_interval > 0 && learner.updates().is_multiple_of(options.log_interval) {
            let now = Instant::now();
            let secs = now.duration_since(last_log_t).as_secs_f64().max(1e-9);
            let rate = (step - last_log_steps) as f64 / secs;
            (last_log_t, last_log_steps) = (now, step);
            if let Some(r) = learner.recent_mean_return() {
                ctx.record("rollout/ep_return", r);
            }
            ctx.record("train/policy_loss", f64::from(stats.policy_loss));
            ctx.record("train/value_loss", f64::from(stats.value_loss));
            ctx.record("train/entropy", f64::from(stats.entropy));
            ctx.record(
                "train/explained_variance",
                f64::from(stats.explained_variance),
            );
            ctx.record("train/grad_norm", f64::from(stats.grad_norm));
            ctx.record("train/lr", f64::from(stats.learning_rate));
            if let Some(p) = stats.ppo {
                ctx.record("train/clip_fraction", f64::from(p.clip_fraction));
                ctx.record("train/approx_kl", f64::from(p.approx_kl));
                ctx.record("train/clip_range", f64::from(p.clip_range));
                if let Some(c) = p.clip_range_vf {
                    ctx.record("train/clip_range_vf", f64::from(c));
                }
                // SB3's PPO names for the common measures.
                ctx.record("train/policy_gradient_loss", f64::from(stats.policy_loss));
                ctx.record("train/entropy_loss", -f64::from(stats.entropy));
                ctx.record("train/loss", f64::from(p.loss));
            }
            ctx.record("time/steps_per_s", rate);
        }
        for episode in envs.finished() {
            for cb in callbacks.iter_mut() {
                cb.on_episode_end(learner, episode);
            }
        }
        for cb in callbacks.iter_mut() {
            if let Flow::Stop(why) = cb
                .on_rollout_end(learner, &stats, &mut ctx)
                .map_err(AgentError::Callback)?
            {
                stopped.get_or_insert(why);
            }
        }
        dispatch_records(learner.steps(), &mut ctx, callbacks)?;
        if stopped.is_some() {
            break;
        }
    }
    for cb in callbacks.iter_mut() {
        cb.on_training_end(learner, &mut ctx)
            .map_err(AgentError::Callback)?;
    }
    dispatch_records(learner.steps(), &mut ctx, callbacks)?;
    Ok(LearnOutcome {
        steps: learner.steps() - start_steps,
        updates: learner.updates() - start_updates,
        stopped,
        wall_s: t0.elapsed().as_secs_f64(),
    })
}

/// Hands what the callbacks recorded at `step` to every callback's `on_log`, then forgets it.
fn dispatch_records<L>(
    step: u64,
    ctx: &mut LoopContext,
    callbacks: &mut [&mut (dyn Callback<L> + Send)],
) -> Result<(), AgentError> {
    let records = ctx.take_records();
    if records.is_empty() {
        return Ok(());
    }
    for cb in callbacks.iter_mut() {
        cb.on_log(step, &records).map_err(AgentError::Callback)?;
    }
    Ok(())
}

impl A2c {
    /// Trains on `envs` until the learner has taken `total_steps` steps in all (earlier calls
    /// count), from seed `seed`, with `callbacks` ([`learn`] with
    /// [`LearnOptions::new`]).
    pub fn learn<E: Env>(
        &mut self,
        envs: &mut VecEnv<E>,
        total_steps: u64,
        seed: u64,
        callbacks: &mut [&mut (dyn Callback<Self> + Send)],
    ) -> Result<LearnOutcome, AgentError> {
        learn(self, envs, LearnOptions::new(total_steps, seed), callbacks)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn segment_zero_resets_with_the_run_seed_and_later_segments_far_from_it() {
        assert_eq!(segment_seed(7, 0), 7);
        let later: Vec<u64> = (1..100).map(|k| segment_seed(7, k)).collect();
        // No later segment lands within the training (`seed + i`) or evaluation seeds' reach.
        assert!(later.iter().all(|s| s.abs_diff(7) > 1 << 32), "{later:?}");
        let mut unique = later.clone();
        unique.sort_unstable();
        unique.dedup();
        assert_eq!(unique.len(), later.len());
    }
}
