//! PPO hyper-parameters, with Stable-Baselines3's meanings and defaults.

use epersist_checkpoint::Activation;
use serde::{Deserialize, Serialize};

use crate::a2c::{A2cConfig, ConfigError, LrSchedule};
use crate::optimizer::OptimizerConfig;

/// The learner kind a PPO checkpoint records (its metadata's `learner.kind`).
pub const LEARNER_KIND: &str = "ppo";

/// PPO settings. Every field has SB3's meaning; the defaults are SB3's `PPO` defaults. The
/// rollout, normalisation, networks and exploration are A2C's ([`PpoConfig::actor_critic`]).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PpoConfig {
    /// Steps per environment per rollout (SB3 `n_steps`, 2048).
    pub n_steps: usize,
    /// Minibatch size (64); the rollout is shuffled into minibatches of this many rows, the
    /// last one shorter if it does not divide the rollout (as SB3).
    pub batch_size: usize,
    /// Passes over the rollout per update (10).
    pub n_epochs: usize,
    /// Discount factor (0.99).
    pub gamma: f32,
    /// GAE λ (0.95).
    pub gae_lambda: f32,
    /// The surrogate's clip ε (0.2); with `clip_schedule` linear it decays to 0 as the learning
    /// rate does (rl-zoo's `lin_0.2`).
    pub clip_range: f32,
    /// How `clip_range` changes over training (constant).
    pub clip_schedule: LrSchedule,
    /// Clip of the value prediction around the rollout's values (None: no clipping, SB3's
    /// default); in the return's units, which reward normalisation scales.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub clip_range_vf: Option<f32>,
    /// Normalise advantages per minibatch (true).
    pub normalize_advantage: bool,
    /// Entropy bonus weight (0.0).
    pub ent_coef: f32,
    /// Value loss weight (0.5).
    pub vf_coef: f32,
    /// Global gradient-norm clip (0.5).
    pub max_grad_norm: f32,
    /// Stop an update's epochs early once a minibatch's approximate KL divergence exceeds
    /// 1.5 × this (None: never, SB3's default).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub target_kl: Option<f32>,
    /// Learning rate (3e-4).
    pub learning_rate: f32,
    /// Learning-rate schedule (constant).
    pub lr_schedule: LrSchedule,
    /// Optimizer (Adam, ε 1e-5: SB3's policy optimizer).
    pub optimizer: OptimizerConfig,
    /// Running observation normalisation (false; SB3's `VecNormalize`).
    pub normalize_obs: bool,
    /// Clip for normalised observations (10).
    pub obs_clip: f32,
    /// Running reward normalisation (false; `VecNormalize`'s `norm_reward`).
    pub normalize_reward: bool,
    /// Clip for normalised rewards (10).
    pub reward_clip: f32,
    /// Hidden widths of both networks ([64, 64]), or of the actor alone with `critic_hidden`.
    pub hidden: Vec<usize>,
    /// Hidden widths of the critic when they differ from `hidden` (empty: the same).
    pub critic_hidden: Vec<usize>,
    /// Activation between hidden layers (tanh).
    pub activation: Activation,
    /// Initial log standard deviation of the Gaussian policy, or of gSDE's matrix (0.0).
    pub log_std_init: f32,
    /// Orthogonal initialisation (true).
    pub ortho_init: bool,
    /// gSDE (false), as A2C's `use_sde`.
    pub use_sde: bool,
    /// gSDE's resampling period in steps (−1: once per rollout).
    pub sde_sample_freq: i64,
    /// gSDE: one standard deviation per (feature, action) (true).
    pub full_std: bool,
    /// gSDE: the slower-growing `expln` standard deviation (false).
    pub use_expln: bool,
    /// gSDE: the noise's variance trains the features too (false).
    pub learn_features: bool,
}

impl Default for PpoConfig {
    fn default() -> Self {
        Self {
            n_steps: 2048,
            batch_size: 64,
            n_epochs: 10,
            gamma: 0.99,
            gae_lambda: 0.95,
            clip_range: 0.2,
            clip_schedule: LrSchedule::Constant,
            clip_range_vf: None,
            normalize_advantage: true,
            ent_coef: 0.0,
            vf_coef: 0.5,
            max_grad_norm: 0.5,
            target_kl: None,
            learning_rate: 3e-4,
            lr_schedule: LrSchedule::Constant,
            optimizer: OptimizerConfig::Adam {
                beta1: 0.9,
                beta2: 0.999,
                eps: 1e-5,
            },
            normalize_obs: false,
            obs_clip: 10.0,
            normalize_reward: false,
            reward_clip: 10.0,
            hidden: vec![64, 64],
            critic_hidden: Vec::new(),
            activation: Activation::Tanh,
            log_std_init: 0.0,
            ortho_init: true,
            use_sde: false,
            sde_sample_freq: -1,
            full_std: true,
            use_expln: false,
            learn_features: false,
        }
    }
}

impl PpoConfig {
    /// The settings PPO shares with A2C (rollout, GAE, normalisation, networks, exploration,
    /// optimizer, loss weights), as the A2C configuration the shared machinery runs on.
    pub fn actor_critic(&self) -> A2cConfig {
        A2cConfig {
            n_steps: self.n_steps,
            gamma: self.gamma,
            gae_lambda: self.gae_lambda,
            ent_coef: self.ent_coef,
            vf_coef: self.vf_coef,
            max_grad_norm: self.max_grad_norm,
            learning_rate: self.learning_rate,
            lr_schedule: self.lr_schedule,
            optimizer: self.optimizer.clone(),
            normalize_advantage: self.normalize_advantage,
            normalize_obs: self.normalize_obs,
            obs_clip: self.obs_clip,
            normalize_reward: self.normalize_reward,
            reward_clip: self.reward_clip,
            hidden: self.hidden.clone(),
            critic_hidden: self.critic_hidden.clone(),
            activation: self.activation,
            log_std_init: self.log_std_init,
            ortho_init: self.ortho_init,
            use_sde: self.use_sde,
            sde_sample_freq: self.sde_sample_freq,
            full_std: self.full_std,
            use_expln: self.use_expln,
            learn_features: self.learn_features,
            ..A2cConfig::default()
        }
    }

    /// Checks every value; the error names the first bad key (prefixed `agent.`), from the one
    /// validation table where it has a row.
    pub fn validate(&self) -> Result<(), ConfigError> {
        let doc = serde_json::json!({ "agent": self });
        crate::ranges::check(&doc).map_err(|e| ConfigError {
            key: e.key.clone(),
            reason: format!("{} is outside {}", e.value, e.range),
        })?;
        self.actor_critic().validate()?;
        if self.normalize_advantage && self.batch_size < 2 {
            return Err(ConfigError {
                key: "agent.batch_size".into(),
                reason: "must be at least 2 with normalize_advantage (a one-row minibatch has no spread)"
                    .into(),
            });
        }
        Ok(())
    }
}
