//! The learner a training configuration chooses, as one type.
//!
//! Why: the training run is generic over the learner and the environment, so with each learner
//! its own type every environment's run (the loop, the callbacks, the evaluation) would be
//! compiled once per learner. One type that forwards to the learner it holds compiles the run
//! once per environment, for the cost of a branch per call.

use std::path::Path;

use epersist_agent::a2c::{A2c, AgentError, UpdateStats};
use epersist_agent::learner::Learner;
use epersist_agent::ppo::Ppo;
use epersist_checkpoint::{Checkpoint, Policy};
use epersist_config::train::{AgentConfig, TrainConfig};
use epersist_env::{Env, VecEnv};

/// A2C or PPO, as the configuration's `algo` says.
pub enum ChosenLearner {
    /// Advantage actor-critic.
    A2c(Box<A2c>),
    /// Proximal policy optimisation.
    Ppo(Box<Ppo>),
}

impl ChosenLearner {
    /// A fresh learner of `cfg`'s kind for environments shaped like `env`.
    pub fn new<E: Env>(cfg: &TrainConfig, env: &E) -> Result<Self, AgentError> {
        Ok(match &cfg.agent {
            AgentConfig::A2c(c) => {
                Self::A2c(Box::new(A2c::new(c.clone(), env, cfg.envs, cfg.seed)?))
            }
            AgentConfig::Ppo(c) => {
                Self::Ppo(Box::new(Ppo::new(c.clone(), env, cfg.envs, cfg.seed)?))
            }
        })
    }

    /// The learner of `cfg`'s kind restored from `ck` (refused if `ck` holds the other kind).
    pub fn restore<E: Env>(
        cfg: &TrainConfig,
        ck: &Checkpoint,
        env: &E,
    ) -> Result<Self, AgentError> {
        Ok(match &cfg.agent {
            AgentConfig::A2c(_) => Self::A2c(Box::new(A2c::from_checkpoint(ck, env, cfg.envs)?)),
            AgentConfig::Ppo(_) => Self::Ppo(Box::new(Ppo::from_checkpoint(ck, env, cfg.envs)?)),
        })
    }
}

/// `$call` on the learner held, whichever it is.
macro_rules! forward {
    ($self:ident, $l:ident => $call:expr) => {
        match $self {
            ChosenLearner::A2c($l) => $call,
            ChosenLearner::Ppo($l) => $call,
        }
    };
}

impl Learner for ChosenLearner {
    fn start<E: Env>(&mut self, envs: &mut VecEnv<E>, seed: u64) -> Result<(), AgentError> {
        forward!(self, l => Learner::start(l.as_mut(), envs, seed))
    }
    fn collect<E: Env>(&mut self, envs: &mut VecEnv<E>) -> Result<(), AgentError> {
        forward!(self, l => Learner::collect(l.as_mut(), envs))
    }
    fn update(&mut self) -> Result<UpdateStats, AgentError> {
        forward!(self, l => Learner::update(l.as_mut()))
    }
    fn steps(&self) -> u64 {
        forward!(self, l => Learner::steps(l.as_ref()))
    }
    fn updates(&self) -> u64 {
        forward!(self, l => Learner::updates(l.as_ref()))
    }
    fn episodes(&self) -> u64 {
        forward!(self, l => Learner::episodes(l.as_ref()))
    }
    fn recent_mean_return(&self) -> Option<f64> {
        forward!(self, l => Learner::recent_mean_return(l.as_ref()))
    }
    fn set_planned_steps(&mut self, steps: u64) {
        forward!(self, l => Learner::set_planned_steps(l.as_mut(), steps))
    }
    fn policy(&self) -> Policy {
        forward!(self, l => Learner::policy(l.as_ref()))
    }
    fn save_with_state(
        &self,
        path: &Path,
        loop_state: serde_json::Value,
    ) -> Result<(), AgentError> {
        forward!(self, l => Learner::save_with_state(l.as_ref(), path, loop_state))
    }
    fn to_checkpoint(
        &self,
        env_name: &str,
        max_episode_return: Option<f32>,
        config: serde_json::Value,
        trainer_state: serde_json::Value,
    ) -> Checkpoint {
        forward!(self, l => Learner::to_checkpoint(l.as_ref(), env_name, max_episode_return, config, trainer_state))
    }
}
