//! A2C hyper-parameters, with Stable-Baselines3's meanings and defaults.

use epersist_checkpoint::Activation;
use serde::{Deserialize, Serialize};

use crate::optimizer::OptimizerConfig;

/// The learner kind an A2C checkpoint records (its metadata's `learner.kind`).
pub const LEARNER_KIND: &str = "a2c";

/// How the learning rate changes over training.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum LrSchedule {
    /// The same rate throughout (SB3's default).
    #[default]
    Constant,
    /// Decays linearly from `learning_rate` to 0 over the planned steps (SB3's `linear_schedule`).
    Linear,
}

/// A2C settings. Every field has SB3's meaning; the defaults are SB3's `A2C` defaults.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct A2cConfig {
    /// Steps per environment per update (SB3 `n_steps`, 5).
    pub n_steps: usize,
    /// Discount factor (0.99).
    pub gamma: f32,
    /// GAE λ; 1.0 gives plain n-step returns (SB3 A2C's default).
    pub gae_lambda: f32,
    /// Entropy bonus weight (0.0).
    pub ent_coef: f32,
    /// Value loss weight (0.5).
    pub vf_coef: f32,
    /// Global gradient-norm clip (0.5).
    pub max_grad_norm: f32,
    /// Learning rate (7e-4).
    pub learning_rate: f32,
    /// Learning-rate schedule (constant).
    pub lr_schedule: LrSchedule,
    /// Optimizer (RMSprop α 0.99, ε 1e-5, no momentum — SB3's A2C optimizer).
    pub optimizer: OptimizerConfig,
    /// Normalise advantages per update (false).
    pub normalize_advantage: bool,
    /// Running observation normalisation (false; SB3's `VecNormalize`).
    pub normalize_obs: bool,
    /// Clip for normalised observations (10).
    pub obs_clip: f32,
    /// Running reward normalisation: rewards divided by the running standard deviation of the
    /// discounted return (`gamma`) and clipped to `±reward_clip` (false; SB3's `VecNormalize`
    /// `norm_reward`, which rl-zoo's `normalize: true` turns on).
    pub normalize_reward: bool,
    /// Clip for normalised rewards (10, SB3's `clip_reward`).
    pub reward_clip: f32,
    /// Hidden widths of both networks ([64, 64]), or of the actor alone with `critic_hidden`.
    pub hidden: Vec<usize>,
    /// Hidden widths of the critic when they differ from `hidden` (empty: the same). The critic
    /// never leaves the trainer, so it may be larger than an actor sized for the chip.
    pub critic_hidden: Vec<usize>,
    /// Activation between hidden layers (tanh).
    pub activation: Activation,
    /// Initial log standard deviation of the Gaussian policy (0.0), or with `use_sde` of the
    /// exploration matrix's entries.
    pub log_std_init: f32,
    /// Generalized state-dependent exploration (gSDE, Raffin et al. 2021, SB3's `use_sde`):
    /// the action noise is the policy's last hidden features times an exploration matrix drawn
    /// per environment, so it changes smoothly with the state instead of afresh every step
    /// (false; continuous actions only).
    #[serde(skip_serializing_if = "is_false")]
    pub use_sde: bool,
    /// With `use_sde`: draw new exploration matrices every this many steps of a rollout;
    /// −1 (or 0): only at each rollout's start (SB3's `sde_sample_freq`, −1).
    #[serde(skip_serializing_if = "is_minus_one")]
    pub sde_sample_freq: i64,
    /// With `use_sde`: one standard deviation per (feature, action) entry of the exploration
    /// matrix; false: one per feature, shared by the actions (SB3's `full_std`, true).
    #[serde(skip_serializing_if = "is_true")]
    pub full_std: bool,
    /// With `use_sde`: the standard deviation is `exp(log_std)` below 0 and `log1p(log_std) + 1`
    /// above, which grows slower (SB3's `use_expln`, false).
    #[serde(skip_serializing_if = "is_false")]
    pub use_expln: bool,
    /// With `use_sde`: the noise's variance trains the policy's features too; false: the
    /// features are constants of the noise (SB3's `learn_features`, false).
    #[serde(skip_serializing_if = "is_false")]
    pub learn_features: bool,
    /// Orthogonal initialisation (true).
    pub ortho_init: bool,
    /// Temporal action-smoothness weight λ_T (CAPS, Mysore et al. 2021): the actor loss adds
    /// λ_T × the mean distance between the policy's means at consecutive states of an episode
    /// (0.0: off; SB3's A2C has none).
    pub smooth_temporal: f32,
    /// Spatial action-smoothness weight λ_S (CAPS): λ_S × the mean distance between the means
    /// at a state and at a copy perturbed by `smooth_sigma` (0.0: off).
    pub smooth_spatial: f32,
    /// Standard deviation of the spatial perturbation, in the units the policy sees (standard
    /// deviations with `normalize_obs`; 0.05).
    pub smooth_sigma: f32,
}

impl Default for A2cConfig {
    fn default() -> Self {
        Self {
            n_steps: 5,
            gamma: 0.99,
            gae_lambda: 1.0,
            ent_coef: 0.0,
            vf_coef: 0.5,
            max_grad_norm: 0.5,
            learning_rate: 7e-4,
            lr_schedule: LrSchedule::Constant,
            optimizer: OptimizerConfig::default(),
            normalize_advantage: false,
            normalize_obs: false,
            obs_clip: 10.0,
            normalize_reward: false,
            reward_clip: 10.0,
            hidden: vec![64, 64],
            critic_hidden: Vec::new(),
            activation: Activation::Tanh,
            log_std_init: 0.0,
            use_sde: false,
            sde_sample_freq: -1,
            full_std: true,
            use_expln: false,
            learn_features: false,
            ortho_init: true,
            smooth_temporal: 0.0,
            smooth_spatial: 0.0,
            smooth_sigma: 0.05,
        }
    }
}

// gSDE's settings are written only where they differ from SB3's defaults, so a configuration
// without gSDE (the robot's reference run's among them) serialises as before gSDE existed.
fn is_false(v: &bool) -> bool {
    !*v
}

fn is_true(v: &bool) -> bool {
    *v
}

fn is_minus_one(v: &i64) -> bool {
    *v == -1
}

/// A setting that cannot work, named by its key.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("invalid `{key}`: {reason}")]
pub struct ConfigError {
    /// The key, e.g. `agent.gamma`.
    pub key: String,
    /// What it must be.
    pub reason: String,
}

impl A2cConfig {
    /// The critic's hidden widths: `critic_hidden`, or `hidden` where it is empty.
    pub fn critic_widths(&self) -> &[usize] {
        if self.critic_hidden.is_empty() {
            &self.hidden
        } else {
            &self.critic_hidden
        }
    }

    /// Checks every value; the error names the first bad key (prefixed `agent.`). The numeric
    /// bounds are the one validation table's ([`crate::ranges`]), the same that `train` applies
    /// to a configuration file; what the table cannot say (at least one hidden layer) is
    /// checked here.
    pub fn validate(&self) -> Result<(), ConfigError> {
        let doc = serde_json::json!({ "agent": self });
        crate::ranges::check(&doc).map_err(|e| ConfigError {
            key: e.key.clone(),
            reason: format!("{} is outside {}", e.value, e.range),
        })?;
        if self.hidden.is_empty() {
            return Err(ConfigError {
                key: "agent.hidden".into(),
                reason: "must list one or more widths".into(),
            });
        }
        Ok(())
    }
}
