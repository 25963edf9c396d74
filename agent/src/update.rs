//! The A2C update: one gradient step of actor and critic on the collected rollout, with Burn's
//! autodiff, the learning-rate schedule and the NaN guard.

use burn::prelude::*;
use rand::RngExt;

use epersist_checkpoint::ActionSpec;

use crate::a2c::{A2c, AgentError, UpdateStats};
use crate::config::LrSchedule;
use crate::distribution;
use crate::optim::clip_global_norm;
use crate::params::ParamStore;

/// Mean Euclidean distance between the rows of two `[n, k]` tensors (ε keeps the gradient
/// finite where they coincide).
fn mean_distance(a: Tensor<2>, b: Tensor<2>) -> Tensor<1> {
    (a - b).square().sum_dim(1).add_scalar(1e-8).sqrt().mean()
}

impl A2c {
    /// CAPS's smoothness terms for continuous actions (Mysore et al. 2021),
    /// `λ_T·mean‖μ(s_t) − μ(s_{t+1})‖ + λ_S·mean‖μ(s) − μ(s + σ·ε)‖`, over the rollout's
    /// consecutive pairs that lie in one episode and over every state; None when both are off or
    /// the actions are discrete.
    fn smoothness_loss(
        &mut self,
        model: &crate::network::ActorCritic,
        out: &Tensor<2>,
        obs: &Tensor<2>,
    ) -> Option<Tensor<1>> {
        let (lt, ls) = (self.config.smooth_temporal, self.config.smooth_spatial);
        if !matches!(self.action, ActionSpec::Box { .. }) || (lt == 0.0 && ls == 0.0) {
            return None;
        }
        let dev = self.device.clone();
        let (steps, envs) = (self.buffer.n_steps, self.buffer.n_envs);
        let mut terms = Vec::with_capacity(2);
        if lt > 0.0 {
            let (mut now, mut next) = (Vec::new(), Vec::new());
            for e in 0..envs {
                for t in 0..steps.saturating_sub(1) {
                    let i = e * steps + t;
                    if !self.buffer.dones[i] {
                        now.push(i as i64);
                        next.push(i as i64 + 1);
                    }
                }
            }
            if !now.is_empty() {
                let n = now.len();
                let index =
                    |v: Vec<i64>| Tensor::<1, Int>::from_data(TensorData::new(v, [n]), &dev);
                let a = out.clone().select(0, index(now));
                let b = out.clone().select(0, index(next));
                terms.push(mean_distance(a, b).mul_scalar(lt));
            }
        }
        if ls > 0.0 {
            let sigma = self.config.smooth_sigma;
            let noise: Vec<f32> = (0..self.buffer.len() * self.obs_dim)
                .map(|_| sigma * self.rng.sample::<f32, _>(rand_distr::StandardNormal))
                .collect();
            let noise = Tensor::<2>::from_data(
                TensorData::new(noise, [self.buffer.len(), self.obs_dim]),
                &dev,
            );
            let perturbed = model.actor.forward(obs.clone() + noise);
            terms.push(mean_distance(out.clone(), perturbed).mul_scalar(ls));
        }
        terms.into_iter().reduce(|a, b| a + b)
    }

    /// The learning rate of the next update.
    pub fn learning_rate(&self) -> f32 {
        match self.config.lr_schedule {
            LrSchedule::Constant => self.config.learning_rate,
            LrSchedule::Linear if self.planned_steps > 0 => {
                let progress = (self.steps as f64 / self.planned_steps as f64).min(1.0);
                self.config.learning_rate * (1.0 - progress) as f32
            }
            LrSchedule::Linear => self.config.learning_rate,
        }
    }

    /// One gradient update on the collected rollout.
    pub fn update(&mut self) -> Result<UpdateStats, AgentError> {
        let b = self.buffer.len();
        let dev = self.device.clone();
        let k = self.action.actor_outputs();
        let mut adv = self.buffer.advantages.clone();
        if self.config.normalize_advantage && b > 1 {
            let m = adv.iter().sum::<f32>() / b as f32;
            let s = (adv.iter().map(|a| (a - m) * (a - m)).sum::<f32>() / (b - 1) as f32).sqrt();
            adv.iter_mut().for_each(|a| *a = (*a - m) / (s + 1e-8));
        }
        let model = self.store.load_into(self.model.clone(), &dev);
        let obs = Tensor::<2>::from_data(
            TensorData::new(self.buffer.obs.clone(), [b, self.obs_dim]),
            &dev,
        );
        let adv_t = Tensor::<2>::from_data(TensorData::new(adv, [b, 1]), &dev);
        let ret_t =
            Tensor::<2>::from_data(TensorData::new(self.buffer.returns.clone(), [b, 1]), &dev);
        // Forward: [b, obs_dim] → actor outputs [b, k] and values [b, 1].
        let out = model.actor.forward(obs.clone());
        let smoothness = self.smoothness_loss(&model, &out, &obs);
        let values = model.critic.forward(obs);
        let (log_prob, entropy) = match &self.action {
            ActionSpec::Box { .. } => {
                let acts = Tensor::<2>::from_data(
                    TensorData::new(self.buffer.actions.clone(), [b, k]),
                    &dev,
                );
                let log_std = model.log_std.as_ref().map(|p| p.val()).ok_or_else(|| {
                    AgentError::Unsupported("continuous policy without log_std".into())
                })?;
                (
                    distribution::gaussian_log_prob_t(acts, out, log_std.clone()),
                    distribution::gaussian_entropy_t(log_std),
                )
            }
            ActionSpec::Discrete { .. } => {
                let mut one_hot = vec![0.0f32; b * k];
                for (i, a) in self.buffer.actions.iter().enumerate() {
                    one_hot[i * k + *a as usize] = 1.0;
                }
                distribution::categorical_t(
                    out,
                    Tensor::<2>::from_data(TensorData::new(one_hot, [b, k]), &dev),
                )
            }
        };
        // The loss as SB3 writes it: policy gradient, value MSE × vf_coef, −entropy × ent_coef.
        let policy_loss = (adv_t * log_prob).mean().neg();
        let value_loss = (ret_t - values).square().mean();
        let entropy_loss = entropy.clone().neg();
        let mut loss = policy_loss.clone()
            + value_loss.clone().mul_scalar(self.config.vf_coef)
            + entropy_loss.mul_scalar(self.config.ent_coef);
        if let Some(s) = smoothness {
            loss = loss + s;
        }
        let grads = loss.backward();
        let mut g = ParamStore::grads_of(&model, &grads);
        let scalars = Tensor::cat(
            vec![
                policy_loss.detach(),
                value_loss.detach(),
                entropy.detach(),
                loss.detach(),
            ],
            0,
        )
        .into_data()
        .try_into_vec::<f32>()
        .map_err(|e| AgentError::Unsupported(format!("reading the loss: {e:?}")))?;
        let update = self.updates + 1;
        let non_finite = |what| AgentError::NonFinite {
            what,
            update,
            last_good: self.updates,
        };
        if scalars.iter().any(|v| !v.is_finite()) {
            return Err(non_finite("loss"));
        }
        if g.iter().any(|v| !v.is_finite()) {
            return Err(non_finite("gradient"));
        }
        let grad_norm = clip_global_norm(&mut g, self.config.max_grad_norm);
        let lr = self.learning_rate();
        let mut next = self.store.values.clone();
        let mut opt = self.optimizer.clone();
        opt.step(&mut next, &g, lr);
        if next.iter().any(|v| !v.is_finite()) {
            return Err(non_finite("parameters"));
        }
        self.store.values = next;
        self.optimizer = opt;
        self.updates = update;
        self.refresh_f32();
        Ok(UpdateStats {
            policy_loss: scalars[0],
            value_loss: scalars[1],
            entropy: scalars[2],
            explained_variance: explained_variance(&self.buffer.values, &self.buffer.returns),
            grad_norm,
            learning_rate: lr,
        })
    }
}

/// `1 − Var(y − ŷ)/Var(y)`, SB3's explained variance (NaN when `Var(y)` is 0).
pub fn explained_variance(pred: &[f32], target: &[f32]) -> f32 {
    let n = target.len() as f64;
    let mean = |v: &mut dyn Iterator<Item = f64>| v.sum::<f64>() / n;
    let my = mean(&mut target.iter().map(|&v| f64::from(v)));
    let vy = mean(&mut target.iter().map(|&v| (f64::from(v) - my).powi(2)));
    let diff: Vec<f64> = target
        .iter()
        .zip(pred)
        .map(|(y, p)| f64::from(y - p))
        .collect();
    let md = diff.iter().sum::<f64>() / n;
    let vd = diff.iter().map(|d| (d - md).powi(2)).sum::<f64>() / n;
    if vy == 0.0 {
        f32::NAN
    } else {
        (1.0 - vd / vy) as f32
    }
}

#[cfg(test)]
mod tests {
    use epersist_env::{RobotEnvConfig, VecEnv, WheeledEnv};

    use crate::a2c::A2c;
    use crate::config::A2cConfig;

    /// Mean |μ(s_t) − μ(s_{t+1})| of the actor's means over the buffer's in-episode pairs.
    fn temporal_distance(agent: &A2c) -> f32 {
        let (steps, d) = (agent.buffer.n_steps, agent.obs_dim);
        let mut scratch = agent.scratch.clone();
        let mut mean = |i: usize| {
            let mut out = [0.0];
            agent.actor.forward(
                &agent.buffer.obs[i * d..(i + 1) * d],
                &mut out,
                &mut scratch,
            );
            out[0]
        };
        let (mut sum, mut n) = (0.0, 0);
        for e in 0..agent.buffer.n_envs {
            for t in 0..steps - 1 {
                let i = e * steps + t;
                if !agent.buffer.dones[i] {
                    sum += (mean(i) - mean(i + 1)).abs();
                    n += 1;
                }
            }
        }
        sum / n as f32
    }

    /// The same rollout, updated 30 times with and without the temporal CAPS term: the term
    /// makes consecutive actions closer.
    #[test]
    fn the_temporal_smoothness_term_brings_consecutive_actions_together() {
        let run = |smooth: f32| {
            let env = WheeledEnv::new_wheeled(RobotEnvConfig::default()).unwrap();
            let mut envs = VecEnv::from_fn(4, |_| env.clone()).unwrap();
            let config = A2cConfig {
                n_steps: 32,
                smooth_temporal: smooth,
                learning_rate: 1e-3,
                ..A2cConfig::default()
            };
            let mut agent = A2c::new(config, &env, 4, 7).unwrap();
            agent.start(&mut envs, 7).unwrap();
            agent.collect(&mut envs).unwrap();
            let before = temporal_distance(&agent);
            for _ in 0..30 {
                agent.update().unwrap();
            }
            (before, temporal_distance(&agent))
        };
        let (b0, plain) = run(0.0);
        let (b1, smooth) = run(5.0);
        assert_eq!(b0, b1, "same seed, same rollout");
        assert!(
            smooth < 0.1 * plain,
            "temporal distance: before {b1}, plain {plain}, with CAPS {smooth}"
        );
    }
}
