//! What the learner loop drives: any learner that rolls out, updates and reports through this
//! trait goes through the same loop, callbacks, evaluation and export (A2C and PPO).

use std::path::Path;

use epersist_checkpoint::{Checkpoint, Policy};
use epersist_env::{Env, VecEnv};

use crate::a2c::{A2c, AgentError, UpdateStats};

/// What the loop needs of a learner: start and roll out its environments, update, and report.
pub trait Learner {
    /// Resets the environments (environment `i` with `seed + i`) and takes their first
    /// observations.
    fn start<E: Env>(&mut self, envs: &mut VecEnv<E>, seed: u64) -> Result<(), AgentError>;
    /// Collects one rollout from the environments.
    fn collect<E: Env>(&mut self, envs: &mut VecEnv<E>) -> Result<(), AgentError>;
    /// One update on the collected rollout.
    fn update(&mut self) -> Result<UpdateStats, AgentError>;
    /// Environment steps taken so far (over all environments).
    fn steps(&self) -> u64;
    /// Updates done so far.
    fn updates(&self) -> u64;
    /// Training episodes finished so far.
    fn episodes(&self) -> u64;
    /// Mean return of the most recent training episodes, once enough have finished.
    fn recent_mean_return(&self) -> Option<f64>;
    /// Sets the step budget schedules decay over.
    fn set_planned_steps(&mut self, steps: u64);
    /// The current deterministic policy, as a checkpoint of the learner would hold it.
    fn policy(&self) -> Policy;
    /// Saves the learner as a checkpoint at `path`, atomically, with `loop_state` (the loop's
    /// and the callbacks' resume state, JSON) kept beside the learner's own.
    fn save_with_state(&self, path: &Path, loop_state: serde_json::Value)
    -> Result<(), AgentError>;
    /// The learner as a checkpoint recording it by kind and configuration: `env_name` and
    /// `max_episode_return` describe the environment, `config` is the training run's
    /// configuration and `trainer_state` is kept under `state.trainer`.
    fn to_checkpoint(
        &self,
        env_name: &str,
        max_episode_return: Option<f32>,
        config: serde_json::Value,
        trainer_state: serde_json::Value,
    ) -> Checkpoint;
}

impl Learner for A2c {
    fn start<E: Env>(&mut self, envs: &mut VecEnv<E>, seed: u64) -> Result<(), AgentError> {
        A2c::start(self, envs, seed)
    }
    fn collect<E: Env>(&mut self, envs: &mut VecEnv<E>) -> Result<(), AgentError> {
        A2c::collect(self, envs)
    }
    fn update(&mut self) -> Result<UpdateStats, AgentError> {
        A2c::update(self)
    }
    fn steps(&self) -> u64 {
        A2c::steps(self)
    }
    fn updates(&self) -> u64 {
        A2c::updates(self)
    }
    fn episodes(&self) -> u64 {
        A2c::episodes(self)
    }
    fn recent_mean_return(&self) -> Option<f64> {
        A2c::recent_mean_return(self)
    }
    fn set_planned_steps(&mut self, steps: u64) {
        A2c::set_planned_steps(self, steps);
    }
    fn policy(&self) -> Policy {
        A2c::policy(self)
    }
    fn save_with_state(
        &self,
        path: &Path,
        loop_state: serde_json::Value,
    ) -> Result<(), AgentError> {
        A2c::save_with_state(self, path, loop_state)
    }
    fn to_checkpoint(
        &self,
        env_name: &str,
        max_episode_return: Option<f32>,
        config: serde_json::Value,
        trainer_state: serde_json::Value,
    ) -> Checkpoint {
        A2c::to_checkpoint(self, env_name, max_episode_return, config, trainer_state)
    }
}
