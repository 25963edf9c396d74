//! Proximal policy optimisation (PPO, Schulman et al. 2017) with Stable-Baselines3's semantics,
//! through the same learner loop, callbacks, checkpoints, evaluation and export as A2C.
//!
//! PPO shares everything with A2C but the update: the networks and their parameters, the
//! rollout (vectorised, with gSDE), GAE, the normalisers, the optimizer and the checkpoint layout
//! are A2C's machinery, held in an [`A2c`] built from [`PpoConfig::actor_critic`]. An update
//! runs `n_epochs` passes over the rollout in shuffled minibatches of `batch_size` rows, each one
//! gradient step on the clipped objective ([`crate::ppo_grad`]), stopping early when `target_kl`
//! is exceeded.

use std::path::Path;

use epersist_checkpoint::{Checkpoint, LearnerSpec, Policy};
use epersist_env::{Env, VecEnv};
use rand::RngExt;

use crate::a2c::{A2c, AgentError, PpoStats, UpdateStats};
use crate::config::LrSchedule;
use crate::learner::Learner;
use crate::optim::clip_global_norm;
use crate::ppo_grad::Clip;
use crate::update::explained_variance;

pub use epersist_config::ppo::{LEARNER_KIND, PpoConfig};

/// Updates between records of the training statistics: every one, as SB3's PPO logs each
/// iteration (a PPO update is a whole rollout's epochs, not one step as A2C's).
pub const LOG_INTERVAL: u64 = 1;

/// The PPO learner: A2C's actor-critic machinery with PPO's update.
pub struct Ppo {
    pub(crate) core: A2c,
    config: PpoConfig,
}

impl Ppo {
    /// A fresh learner for environments shaped like `env`, `n_envs` of them, seeded by `seed`.
    ///
    /// ```
    /// use epersist_agent::ppo::{Ppo, PpoConfig};
    /// use epersist_env::{CartPole, VecEnv};
    ///
    /// let config = PpoConfig { n_steps: 32, batch_size: 64, ..PpoConfig::default() };
    /// let mut envs = VecEnv::from_fn(4, |_| CartPole::new()).unwrap();
    /// let mut model = Ppo::new(config, &CartPole::new(), 4, 0).unwrap();
    /// model.learn(&mut envs, 1_024, 0, &mut []).unwrap();
    /// assert_eq!(model.steps(), 1_024);
    /// ```
    pub fn new<E: Env>(
        config: PpoConfig,
        env: &E,
        n_envs: usize,
        seed: u64,
    ) -> Result<Self, AgentError> {
        config.validate()?;
        let core = A2c::new(config.actor_critic(), env, n_envs, seed)?;
        Ok(Self { core, config })
    }

    /// The settings.
    pub fn config(&self) -> &PpoConfig {
        &self.config
    }

    /// The shared actor-critic state: parameters, optimizer, normalisers, generators.
    pub fn actor_critic(&self) -> &A2c {
        &self.core
    }

    /// Environment steps taken.
    pub fn steps(&self) -> u64 {
        self.core.steps()
    }

    /// The surrogate's clip ε of the next update (decaying linearly with `clip_schedule`).
    pub fn clip_range(&self) -> f32 {
        match self.config.clip_schedule {
            LrSchedule::Linear if self.core.planned_steps > 0 => {
                let progress = (self.core.steps as f64 / self.core.planned_steps as f64).min(1.0);
                self.config.clip_range * (1.0 - progress) as f32
            }
            _ => self.config.clip_range,
        }
    }

    /// One PPO update on the collected rollout: `n_epochs` passes of shuffled minibatches. If a
    /// loss, gradient or parameter goes non-finite, the parameters and the optimizer are those
    /// from before the update.
    pub fn update(&mut self) -> Result<UpdateStats, AgentError> {
        let lr = self.core.learning_rate();
        let clip = Clip {
            range: self.clip_range(),
            range_vf: self.config.clip_range_vf,
            normalize_advantage: self.config.normalize_advantage,
        };
        let before = self.core.store.values.clone();
        let mut optimizer = self.core.optimizer.clone();
        let run = match self.epochs(&clip, lr, &mut optimizer) {
            Ok(run) => run,
            Err(e) => {
                self.core.store.values = before;
                return Err(e);
            }
        };
        self.core.optimizer = optimizer;
        self.core.updates += 1;
        self.core.refresh_f32();
        let avg = |i: usize| (run.sums[i] / f64::from(run.measured.max(1))) as f32;
        Ok(UpdateStats {
            policy_loss: avg(0),
            value_loss: avg(1),
            entropy: avg(2),
            explained_variance: explained_variance(
                &self.core.buffer.values,
                &self.core.buffer.returns,
            ),
            grad_norm: run.grad_norm,
            learning_rate: lr,
            ppo: Some(PpoStats {
                clip_fraction: avg(3),
                approx_kl: run.approx_kl,
                clip_range: clip.range,
                clip_range_vf: clip.range_vf,
                loss: avg(0) - self.config.ent_coef * avg(2) + self.config.vf_coef * avg(1),
                epochs: run.epochs,
            }),
        })
    }

    /// The update's epochs, stepping the store's parameters with `optimizer` minibatch by
    /// minibatch.
    fn epochs(
        &mut self,
        clip: &Clip,
        lr: f32,
        optimizer: &mut crate::optim::Optimizer,
    ) -> Result<Epochs, AgentError> {
        let n = self.core.buffer.len();
        let update = self.core.updates + 1;
        let last_good = self.core.updates;
        let non_finite = |what| AgentError::NonFinite {
            what,
            update,
            last_good,
        };
        let (ent_coef, vf_coef) = (self.config.ent_coef, self.config.vf_coef);
        let mut run = Epochs::default();
        let mut order: Vec<usize> = (0..n).collect();
        for _ in 0..self.config.n_epochs {
            // Fisher–Yates from the learner's generator (SB3: a NumPy permutation).
            for i in (1..n).rev() {
                let j = self.core.rng.random_range(0..=i);
                order.swap(i, j);
            }
            let mut kls = Vec::new();
            for rows in order.chunks(self.config.batch_size) {
                let (mut g, m) = self
                    .core
                    .ppo_minibatch_gradient(rows, clip, ent_coef, vf_coef)?;
                if ![m.policy, m.value, m.entropy].iter().all(|v| v.is_finite()) {
                    return Err(non_finite("loss"));
                }
                kls.push(m.approx_kl);
                // As SB3, a minibatch's losses are logged before its KL is checked.
                for (s, v) in
                    run.sums
                        .iter_mut()
                        .zip([m.policy, m.value, m.entropy, m.clip_fraction])
                {
                    *s += f64::from(v);
                }
                run.measured += 1;
                if self.config.target_kl.is_some_and(|t| m.approx_kl > 1.5 * t) {
                    // SB3 stops before this minibatch's step, and counts the cut epoch.
                    run.approx_kl = mean(&kls);
                    run.epochs += 1;
                    return Ok(run);
                }
                if g.iter().any(|v| !v.is_finite()) {
                    return Err(non_finite("gradient"));
                }
                run.grad_norm = clip_global_norm(&mut g, self.config.max_grad_norm);
                optimizer.step(&mut self.core.store.values, &g, lr);
                if self.core.store.values.iter().any(|v| !v.is_finite()) {
                    return Err(non_finite("parameters"));
                }
            }
            run.approx_kl = mean(&kls);
            run.epochs += 1;
        }
        Ok(run)
    }

    /// The learner as a checkpoint (A2C's layout, the learner recorded as `ppo` with its
    /// configuration).
    pub fn to_checkpoint(
        &self,
        env_name: &str,
        max_episode_return: Option<f32>,
        config: serde_json::Value,
        trainer_state: serde_json::Value,
    ) -> Checkpoint {
        let learner = LearnerSpec {
            kind: LEARNER_KIND.into(),
            config: serde_json::to_value(&self.config)
                .expect("the PPO configuration is plain JSON data"),
        };
        self.core
            .to_checkpoint_as(learner, env_name, max_episode_return, config, trainer_state)
    }

    /// A learner restored from a PPO checkpoint, for `n_envs` environments shaped like `env`.
    pub fn from_checkpoint<E: Env>(
        ck: &Checkpoint,
        env: &E,
        n_envs: usize,
    ) -> Result<Self, AgentError> {
        let learner = ck.meta.learner.as_ref().ok_or_else(|| {
            AgentError::Unsupported("the checkpoint names no learner (not a PPO checkpoint)".into())
        })?;
        if learner.kind != LEARNER_KIND {
            return Err(AgentError::Unsupported(format!(
                "the checkpoint was written by the `{}` learner, not PPO",
                learner.kind
            )));
        }
        let config: PpoConfig = serde_json::from_value(learner.config.clone()).map_err(|e| {
            AgentError::Unsupported(format!("the checkpoint's PPO configuration: {e}"))
        })?;
        config.validate()?;
        let core = A2c::restore_from(ck, env, n_envs, config.actor_critic())?;
        Ok(Self { core, config })
    }

    /// Saves the learner to `path`, atomically, with its configuration as the checkpoint's.
    pub fn save(&self, path: &Path) -> Result<(), AgentError> {
        Learner::save_with_state(self, path, serde_json::Value::Null)
    }

    /// A learner loaded from the checkpoint at `path` ([`Ppo::from_checkpoint`]).
    pub fn load<E: Env>(path: &Path, env: &E, n_envs: usize) -> Result<Self, AgentError> {
        Self::from_checkpoint(&Checkpoint::load(path)?, env, n_envs)
    }

    /// Trains until `total_steps` steps in all, from seed `seed`, with `callbacks`
    /// ([`crate::learn::learn`]).
    pub fn learn<E: Env>(
        &mut self,
        envs: &mut VecEnv<E>,
        total_steps: u64,
        seed: u64,
        callbacks: &mut [&mut (dyn crate::callbacks::Callback<Ppo> + Send)],
    ) -> Result<crate::learn::LearnOutcome, AgentError> {
        crate::learn::learn(
            self,
            envs,
            crate::learn::LearnOptions::new(total_steps, seed).log_interval(LOG_INTERVAL),
            callbacks,
        )
    }
}

/// What an update's epochs measured: sums over the measured minibatches of the policy loss,
/// value loss, entropy and clip fraction, how many were measured, and the last values.
#[derive(Default)]
struct Epochs {
    sums: [f64; 4],
    measured: u32,
    grad_norm: f32,
    approx_kl: f32,
    epochs: u32,
}

fn mean(v: &[f32]) -> f32 {
    if v.is_empty() {
        0.0
    } else {
        v.iter().sum::<f32>() / v.len() as f32
    }
}

impl Learner for Ppo {
    fn start<E: Env>(&mut self, envs: &mut VecEnv<E>, seed: u64) -> Result<(), AgentError> {
        self.core.start(envs, seed)
    }
    fn collect<E: Env>(&mut self, envs: &mut VecEnv<E>) -> Result<(), AgentError> {
        self.core.collect(envs)
    }
    fn update(&mut self) -> Result<UpdateStats, AgentError> {
        Ppo::update(self)
    }
    fn steps(&self) -> u64 {
        self.core.steps()
    }
    fn updates(&self) -> u64 {
        self.core.updates()
    }
    fn episodes(&self) -> u64 {
        self.core.episodes()
    }
    fn recent_mean_return(&self) -> Option<f64> {
        self.core.recent_mean_return()
    }
    fn set_planned_steps(&mut self, steps: u64) {
        self.core.set_planned_steps(steps);
    }
    fn policy(&self) -> Policy {
        self.core.policy()
    }
    fn save_with_state(
        &self,
        path: &Path,
        loop_state: serde_json::Value,
    ) -> Result<(), AgentError> {
        let config = serde_json::to_value(&self.config).map_err(|e| {
            AgentError::Unsupported(format!("the configuration does not serialise: {e}"))
        })?;
        self.to_checkpoint(
            self.core.env_name(),
            self.core.max_episode_return,
            config,
            loop_state,
        )
        .save(path)?;
        Ok(())
    }
    fn to_checkpoint(
        &self,
        env_name: &str,
        max_episode_return: Option<f32>,
        config: serde_json::Value,
        trainer_state: serde_json::Value,
    ) -> Checkpoint {
        Ppo::to_checkpoint(self, env_name, max_episode_return, config, trainer_state)
    }
}

#[cfg(test)]
mod tests {
    use epersist_env::{CartPole, VecEnv};

    use super::{Ppo, PpoConfig};

    /// A learner on CartPole with a collected rollout of 4 × 64 rows, in minibatches of 64.
    fn collected(target_kl: Option<f32>) -> Ppo {
        let config = PpoConfig {
            n_steps: 64,
            batch_size: 64,
            n_epochs: 10,
            learning_rate: 3e-3,
            target_kl,
            ..PpoConfig::default()
        };
        let mut envs = VecEnv::from_fn(4, |_| CartPole::new()).unwrap();
        let mut ppo = Ppo::new(config, &CartPole::new(), 4, 1).unwrap();
        ppo.core.start(&mut envs, 1).unwrap();
        ppo.core.collect(&mut envs).unwrap();
        ppo
    }

    #[test]
    fn target_kl_stops_the_epochs_before_the_step_that_would_exceed_it() {
        // The first minibatch's ratios are 1 but for rounding (the rollout's network computes
        // tanh its own way; KL ≈ 1e-8): it steps; the second's KL is then far above 1e-6, so
        // the update stops there, in its first epoch, before its step.
        let mut stopped = collected(Some(1e-6));
        let before = stopped.core.store.values.clone();
        let stats = stopped.update().unwrap().ppo.unwrap();
        assert_eq!(stats.epochs, 1, "the cut epoch counts, as SB3's");
        assert!(stats.approx_kl > 0.0);
        assert_ne!(
            stopped.core.store.values, before,
            "the first minibatch stepped"
        );
        let mut full = collected(None);
        let stats = full.update().unwrap().ppo.unwrap();
        assert_eq!(stats.epochs, 10);
        assert!(full.core.store.values != stopped.core.store.values);
    }
}
