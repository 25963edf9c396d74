//! PPO's clipped objective on one minibatch of the rollout and its gradient as Burn tensor
//! operations: the reference [`crate::ppo_grad`]'s fused slices are tested against.
//!
//! The loss is SB3's: `−mean(min(A·r, A·clip(r, 1 ± ε))) + ent_coef·(−entropy) + vf_coef·mean((R −
//! V')²)`, with `r = exp(log π(a|s) − log π_old(a|s))`, the advantages normalised per minibatch
//! (if configured) and `V'` the value, or with `clip_range_vf` the rollout's value plus the
//! change clipped. The networks run forward and backward as in A2C's update ([`crate::backprop`],
//! the actor on one thread and the critic on another); the loss is differentiated by autodiff from
//! the networks' outputs as leaves, as A2C's is with CAPS.

use burn::prelude::*;
use epersist_checkpoint::ActionSpec;

use crate::a2c::{A2c, AgentError};
use crate::ppo_grad::{Clip, Measured, advantages};
use crate::update::{Spread, flat_gradient, read_vec};
use crate::{backprop, device};

/// `rows` of a flat `[n, width]` buffer, as a `[rows, width]` tensor on `device`.
fn gather(data: &[f32], width: usize, rows: &[usize], device: &Device) -> Tensor<2> {
    let mut out = Vec::with_capacity(rows.len() * width);
    for &r in rows {
        out.extend_from_slice(&data[r * width..(r + 1) * width]);
    }
    Tensor::from_data(TensorData::new(out, [rows.len(), width]), device)
}

impl A2c {
    /// The gradient of PPO's loss on the rollout's `rows` (flat, in store order) with what the
    /// loss measured, at the current parameters.
    pub(crate) fn ppo_gradient(
        &self,
        rows: &[usize],
        clip: &Clip,
        ent_coef: f32,
        vf_coef: f32,
    ) -> Result<(Vec<f32>, Measured), AgentError> {
        let (plain, dev) = (device::cpu(), self.device.clone());
        let b = rows.len();
        let activation = self.config.activation;
        let k = self.action.actor_outputs();
        let obs = gather(&self.buffer.obs, self.obs_dim, rows, &plain);
        let actor = backprop::layers(&self.store, "actor", &plain);
        let critic = backprop::layers(&self.store, "critic", &plain);
        let ((out, actor_trace), (values, critic_trace)) = rayon::join(
            || backprop::forward(&actor, activation, obs.clone()),
            || backprop::forward(&critic, activation, obs.clone()),
        );
        let leaf = |t: Tensor<2>| Tensor::<2>::from_data(t.into_data(), &dev).require_grad();
        let latent = self.config.use_sde.then(|| {
            let latent = actor_trace
                .latent()
                .unwrap_or_else(|| Tensor::zeros([b, 0], &plain));
            let latent = Tensor::<2>::from_data(latent.into_data(), &dev);
            if self.config.learn_features {
                latent.require_grad()
            } else {
                latent
            }
        });
        let (out, values) = (leaf(out), leaf(values));
        let (log_std, sde_log_std, spread) = match self.spread(latent.clone(), &dev)? {
            Spread::Fixed(l) => {
                let l = l.require_grad();
                (Some(l.clone()), None, Spread::Fixed(l))
            }
            Spread::Sde { log_std, latent } => {
                let l = log_std.require_grad();
                (None, Some(l.clone()), Spread::Sde { log_std: l, latent })
            }
            Spread::None => (None, None, Spread::None),
        };
        let actions = match &self.action {
            ActionSpec::Box { .. } => gather(&self.buffer.actions, k, rows, &dev),
            ActionSpec::Discrete { .. } => {
                let mut one_hot = vec![0.0f32; b * k];
                for (i, &r) in rows.iter().enumerate() {
                    one_hot[i * k + self.buffer.actions[r] as usize] = 1.0;
                }
                Tensor::from_data(TensorData::new(one_hot, [b, k]), &dev)
            }
        };
        let (log_prob, entropy) = self.policy_terms(out.clone(), spread, actions)?;
        let column = |v: Vec<f32>| Tensor::<2>::from_data(TensorData::new(v, [b, 1]), &dev);
        let pick = |all: &[f32]| rows.iter().map(|&r| all[r]).collect::<Vec<f32>>();
        let adv = column(advantages(
            &self.buffer.advantages,
            rows,
            clip.normalize_advantage,
        ));
        let old_log_prob = column(pick(&self.buffer.log_probs));
        let old_values = column(pick(&self.buffer.values));
        let returns = column(pick(&self.buffer.returns));
        let log_ratio = log_prob - old_log_prob;
        let ratio = log_ratio.clone().exp();
        let (lo, hi) = (1.0 - clip.range, 1.0 + clip.range);
        let surrogate = (adv.clone() * ratio.clone()).min_pair(adv * ratio.clone().clamp(lo, hi));
        let policy = surrogate.mean().neg();
        let predicted = match clip.range_vf {
            None => values.clone(),
            Some(c) => old_values.clone() + (values.clone() - old_values).clamp(-c, c),
        };
        let d = returns - predicted;
        let value = (d.clone() * d).mean();
        let total = policy.clone()
            + entropy.clone().neg().mul_scalar(ent_coef)
            + value.clone().mul_scalar(vf_coef);
        let grads = total.backward();
        let grad_of = |t: &Tensor<2>| {
            t.grad(&grads)
                .unwrap_or_else(|| Tensor::zeros(t.dims(), &plain))
        };
        let (g_out, g_values) = (grad_of(&out), grad_of(&values));
        let g_latent = latent
            .as_ref()
            .filter(|_| self.config.learn_features)
            .map(|l| backprop::LatentGrad::LayerFirst(grad_of(l)));
        let (actor_grads, critic_grads) = rayon::join(
            || backprop::backward_with_latent(&actor, actor_trace, g_out, g_latent),
            || backprop::backward(&critic, critic_trace, g_values),
        );
        let g = flat_gradient(
            &self.store,
            &actor_grads,
            &critic_grads,
            log_std.and_then(|l| l.grad(&grads)),
            sde_log_std.and_then(|l| l.grad(&grads)),
        )?;
        let scalars = read_vec(
            Tensor::cat(vec![policy.detach(), value.detach(), entropy.detach()], 0),
            "loss",
        )?;
        let ratios = read_vec(ratio.detach().reshape([b]), "ratios")?;
        let n = b as f32;
        let approx_kl = ratios.iter().map(|r| (r - 1.0) - r.ln()).sum::<f32>() / n;
        let clip_fraction = ratios
            .iter()
            .filter(|r| (**r - 1.0).abs() > clip.range)
            .count() as f32
            / n;
        Ok((
            g,
            Measured {
                policy: scalars[0],
                value: scalars[1],
                entropy: scalars[2],
                approx_kl,
                clip_fraction,
            },
        ))
    }
}

#[cfg(test)]
mod tests {
    use epersist_checkpoint::Activation;
    use epersist_env::{CartPole, Env, Pendulum, VecEnv};
    use rand::RngExt;

    use crate::ppo::{Ppo, PpoConfig};
    use crate::ppo_grad::{Clip, Measured};

    fn norm(v: &[f32]) -> f64 {
        v.iter().map(|x| f64::from(*x).powi(2)).sum::<f64>().sqrt()
    }

    /// Over three rollouts (the last two after an update on them), the fused minibatch gradient and measures agree with
    /// the Burn formulation's on random minibatches; returns the largest clip fraction seen
    /// (so a caller can see the clipped branch was reached).
    fn agree<E: Env>(config: PpoConfig, mut envs: VecEnv<E>, what: &str) -> f32 {
        let n = envs.len();
        let mut ppo = Ppo::new(config.clone(), &envs.envs()[0], n, 4).unwrap();
        ppo.core.start(&mut envs, 3).unwrap();
        let mut most_clipped = 0.0f32;
        let mut value_clipped = false;
        for round in 0..3 {
            ppo.core.collect(&mut envs).unwrap();
            // After an update on this rollout, so that the ratios differ from 1.
            if round > 0 {
                ppo.update().unwrap();
            }
            let clip = clip_of(&config);
            let total = ppo.core.buffer.len();
            // A full minibatch, a short last one, and one of a single row (whose advantage is
            // not normalised).
            for size in [config.batch_size, 37, 1] {
                let rows: Vec<usize> = (0..size)
                    .map(|_| ppo.core.rng.random_range(0..total))
                    .collect();
                let (ce, vf) = (config.ent_coef, config.vf_coef);
                let (want, w) = ppo.core.ppo_gradient(&rows, &clip, ce, vf).unwrap();
                let (got, g) = ppo
                    .core
                    .ppo_minibatch_gradient(&rows, &clip, ce, vf)
                    .unwrap();
                let diff: Vec<f32> = got.iter().zip(&want).map(|(a, b)| a - b).collect();
                let (d, s) = (norm(&diff), norm(&want));
                assert!(s > 0.0, "{what}: a gradient that is not all zeros");
                for slot in &ppo.core.store.slots {
                    let (d, s) = (norm(&diff[slot.range()]), norm(&want[slot.range()]));
                    assert!(
                        d <= 1e-4 * s.max(1e-3),
                        "{what}, {}: |Δg| {d:e} of {s:e}",
                        slot.name
                    );
                }
                assert!(
                    d <= 1e-4 * s,
                    "{what}, round {round}: |Δg| {d:e} of |g| {s:e}"
                );
                let fields =
                    |m: &Measured| [m.policy, m.value, m.entropy, m.approx_kl, m.clip_fraction];
                for (a, b) in fields(&g).iter().zip(fields(&w)) {
                    assert!(
                        (a - b).abs() <= 1e-4 * b.abs().max(1e-2),
                        "{what}: {a} vs {b}"
                    );
                }
                most_clipped = most_clipped.max(w.clip_fraction);
                if clip.range_vf.is_some() {
                    let unclipped = Clip {
                        range_vf: None,
                        ..clip_of(&config)
                    };
                    let (free, _) = ppo
                        .core
                        .ppo_minibatch_gradient(&rows, &unclipped, ce, vf)
                        .unwrap();
                    let critic = ppo
                        .core
                        .store
                        .slots
                        .iter()
                        .filter(|s| s.name.starts_with("critic."));
                    value_clipped |= critic.flat_map(|s| s.range()).any(|i| free[i] != got[i]);
                }
            }
        }
        assert!(
            config.clip_range_vf.is_none() || value_clipped,
            "{what}: the value clip never changed the critic's gradient"
        );
        most_clipped
    }

    /// The minibatch settings the comparison uses: a tight surrogate clip, so that rows clip.
    fn clip_of(config: &PpoConfig) -> Clip {
        Clip {
            range: 0.05,
            range_vf: config.clip_range_vf,
            normalize_advantage: config.normalize_advantage,
        }
    }

    #[test]
    fn the_fused_minibatch_gradient_matches_the_burn_formulation() {
        let base = PpoConfig {
            n_steps: 32,
            batch_size: 64,
            n_epochs: 4,
            learning_rate: 3e-3,
            ent_coef: 0.01,
            ..PpoConfig::default()
        };
        let cartpole = || VecEnv::from_fn(4, |_| CartPole::new()).unwrap();
        let pendulum = || VecEnv::from_fn(4, |_| Pendulum::new()).unwrap();
        let mut clipped = Vec::new();
        for activation in [Activation::Tanh, Activation::Relu] {
            let config = PpoConfig {
                activation,
                ..base.clone()
            };
            clipped.push(agree(config, cartpole(), "categorical"));
        }
        let config = PpoConfig {
            clip_range_vf: Some(0.1),
            normalize_reward: true,
            ..base.clone()
        };
        clipped.push(agree(config.clone(), pendulum(), "Gaussian, value clip"));
        clipped.push(agree(
            PpoConfig {
                activation: Activation::Relu,
                ..config
            },
            pendulum(),
            "Gaussian, ReLU",
        ));
        for (full_std, use_expln, learn_features, log_std_init) in [
            (true, false, false, -2.0),
            (false, false, false, -1.0),
            (true, true, false, 0.5),
            (true, false, true, -1.0),
            (false, true, true, 0.3),
        ] {
            for activation in [Activation::Tanh, Activation::Relu] {
                let config = PpoConfig {
                    use_sde: true,
                    sde_sample_freq: 4,
                    full_std,
                    use_expln,
                    learn_features,
                    log_std_init,
                    activation,
                    ..base.clone()
                };
                clipped.push(agree(config, pendulum(), "gSDE"));
            }
        }
        assert!(
            clipped.iter().all(|c| *c > 0.0),
            "every case reaches the clipped branch: {clipped:?}"
        );
    }
}
