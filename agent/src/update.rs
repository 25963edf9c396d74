//! The A2C update: one gradient step of actor and critic on the collected rollout (the gradient
//! by [`crate::backprop`] and [`crate::loss_grad`], or with CAPS by autodiff for the loss), the
//! learning-rate schedule and the NaN guard.

use burn::prelude::*;
use rand::RngExt;

use epersist_checkpoint::ActionSpec;

use crate::a2c::{A2c, AgentError, UpdateStats};
use crate::config::LrSchedule;
use crate::distribution;
use crate::optim::clip_global_norm;
use crate::params::ParamStore;
use crate::{backprop, device, gsde, loss_grad};

/// Mean Euclidean distance between the rows of two `[n, k]` tensors (ε keeps the gradient
/// finite where they coincide).
fn mean_distance(a: Tensor<2>, b: Tensor<2>) -> Tensor<1> {
    (a - b).square().sum_dim(1).add_scalar(1e-8).sqrt().mean()
}

/// The loss and its parts, on the autodiff device.
pub(crate) struct Losses {
    /// What is differentiated.
    pub(crate) total: Tensor<1>,
    /// `−mean(A·log π(a|s))`.
    pub(crate) policy: Tensor<1>,
    /// `mean((R − V)²)`.
    pub(crate) value: Tensor<1>,
    /// The policy's mean entropy.
    pub(crate) entropy: Tensor<1>,
}

/// What the networks' backward passes give: each layer's gradients, the log-std's (or gSDE's),
/// and the loss's parts (policy, value, entropy, total).
struct NetGrads {
    actor: Vec<backprop::Layer>,
    critic: Vec<backprop::Layer>,
    log_std: Option<Tensor<1>>,
    sde_log_std: Option<Tensor<2>>,
    parts: Vec<Tensor<1>>,
}

/// How a continuous policy spreads its actions around the means, as the loss sees it.
pub(crate) enum Spread {
    /// Discrete actions: no spread.
    None,
    /// A state-independent log-std `[k]`.
    Fixed(Tensor<1>),
    /// gSDE: the log-std `[latent, columns]` and the actor's features `[rows, latent]`
    /// (detached unless `learn_features`).
    Sde {
        /// The exploration matrix's log standard deviation.
        log_std: Tensor<2>,
        /// The actor's last hidden activations.
        latent: Tensor<2>,
    },
}

/// A tensor's values read back from the plain device (`what` names it in the error).
pub(crate) fn read_vec(t: Tensor<1>, what: &str) -> Result<Vec<f32>, AgentError> {
    t.into_data()
        .try_into_vec::<f32>()
        .map_err(|e| AgentError::Unsupported(format!("reading the {what}: {e:?}")))
}

/// The networks' layer gradients and the spread's (the log-std's, or gSDE's) as one flat vector
/// in `store`'s order; a parameter none of them reaches gets zeros.
pub(crate) fn flat_gradient(
    store: &ParamStore,
    actor: &[backprop::Layer],
    critic: &[backprop::Layer],
    log_std: Option<Tensor<1>>,
    sde_log_std: Option<Tensor<2>>,
) -> Result<Vec<f32>, AgentError> {
    let plain = device::cpu();
    let mut flat = Vec::with_capacity(store.slots.len());
    for slot in &store.slots {
        let named = |grads: &[backprop::Layer], rest: &str| {
            let (k, what) = rest.split_once('.')?;
            let layer = grads.get(k.parse::<usize>().ok()?)?;
            match what {
                "weight" => Some(layer.weight.clone().reshape([slot.len()])),
                "bias" => Some(layer.bias.clone()),
                _ => None,
            }
        };
        let g = if let Some(rest) = slot.name.strip_prefix("actor.") {
            named(actor, rest)
        } else if let Some(rest) = slot.name.strip_prefix("critic.") {
            named(critic, rest)
        } else if slot.name == "log_std" {
            log_std.clone()
        } else if slot.name == "sde_log_std" {
            sde_log_std.clone().map(|g| g.reshape([slot.len()]))
        } else {
            None
        };
        flat.push(g.unwrap_or_else(|| Tensor::zeros([slot.len()], &plain)));
    }
    read_vec(Tensor::cat(flat, 0), "gradient")
}

impl A2c {
    /// CAPS's smoothness terms for continuous actions (Mysore et al. 2021),
    /// `λ_T·mean‖μ(s_t) − μ(s_{t+1})‖ + λ_S·mean‖μ(s) − μ(s + σ·ε)‖`, over the rollout's
    /// consecutive pairs that lie in one episode and over every state (`perturbed`: the means at
    /// the perturbed states, see [`A2c::spatial_noise`]); None when both are off or the actions
    /// are discrete.
    fn smoothness_loss(&self, out: &Tensor<2>, perturbed: Option<Tensor<2>>) -> Option<Tensor<1>> {
        if !self.caps() {
            return None;
        }
        let (lt, ls) = (self.config.smooth_temporal, self.config.smooth_spatial);
        let dev = out.device();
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
        if let Some(perturbed) = perturbed {
            terms.push(mean_distance(out.clone(), perturbed).mul_scalar(ls));
        }
        terms.into_iter().reduce(|a, b| a + b)
    }

    /// The spatial CAPS term's perturbation `σ·ε` of every observation, `[b·obs_dim]`, when the
    /// term is on (continuous actions, λ_S > 0).
    pub(crate) fn spatial_noise(&mut self) -> Option<Vec<f32>> {
        if !matches!(self.action, ActionSpec::Box { .. }) || self.config.smooth_spatial == 0.0 {
            return None;
        }
        let sigma = self.config.smooth_sigma;
        Some(
            (0..self.buffer.len() * self.obs_dim)
                .map(|_| sigma * self.rng.sample::<f32, _>(rand_distr::StandardNormal))
                .collect(),
        )
    }

    /// The advantages the loss weighs the log-probabilities by (normalised if configured).
    pub(crate) fn advantages(&self) -> Vec<f32> {
        let b = self.buffer.len();
        let mut adv = self.buffer.advantages.clone();
        if self.config.normalize_advantage && b > 1 {
            let m = adv.iter().sum::<f32>() / b as f32;
            let s = (adv.iter().map(|a| (a - m) * (a - m)).sum::<f32>() / (b - 1) as f32).sqrt();
            adv.iter_mut().for_each(|a| *a = (*a - m) / (s + 1e-8));
        }
        adv
    }

    /// The loss as SB3 writes it (policy gradient, value MSE × vf_coef, −entropy × ent_coef),
    /// plus CAPS, from the actor's outputs `out` `[b, k]`, the values `[b, 1]`, the means at the
    /// perturbed states and the Gaussian's spread, all on `out`'s (autodiff) device.
    pub(crate) fn loss(
        &self,
        out: Tensor<2>,
        values: Tensor<2>,
        perturbed: Option<Tensor<2>>,
        spread: Spread,
        advantages: Vec<f32>,
    ) -> Result<Losses, AgentError> {
        let b = self.buffer.len();
        let dev = out.device();
        let adv_t = Tensor::<2>::from_data(TensorData::new(advantages, [b, 1]), &dev);
        let ret_t =
            Tensor::<2>::from_data(TensorData::new(self.buffer.returns.clone(), [b, 1]), &dev);
        let smoothness = self.smoothness_loss(&out, perturbed);
        let actions = match &self.action {
            ActionSpec::Box { .. } => self.continuous_actions(&dev),
            ActionSpec::Discrete { .. } => self.one_hot(&dev),
        };
        let (log_prob, entropy) = self.policy_terms(out, spread, actions)?;
        let policy = (adv_t * log_prob).mean().neg();
        let value = (ret_t - values).square().mean();
        let mut total = self.total_loss(policy.clone(), value.clone(), entropy.clone());
        if let Some(s) = smoothness {
            total = total + s;
        }
        Ok(Losses {
            total,
            policy,
            value,
            entropy,
        })
    }

    /// The log-probability `[rows, 1]` of `actions` (the continuous actions `[rows, k]`, or the
    /// discrete ones one-hot) under the policy whose actor gave `out`, and its mean entropy
    /// `[1]`, as tensor operations on `out`'s device (what autodiff differentiates; A2C's and
    /// PPO's losses share them).
    pub(crate) fn policy_terms(
        &self,
        out: Tensor<2>,
        spread: Spread,
        actions: Tensor<2>,
    ) -> Result<(Tensor<2>, Tensor<1>), AgentError> {
        Ok(match (&self.action, spread) {
            (ActionSpec::Box { .. }, Spread::Fixed(log_std)) => (
                distribution::gaussian_log_prob_t(actions, out, log_std.clone()),
                distribution::gaussian_entropy_t(log_std),
            ),
            (ActionSpec::Box { .. }, Spread::Sde { log_std, latent }) => {
                let k = self.action.actor_outputs();
                let f = gsde::forward(log_std, latent, k, self.config.use_expln);
                gsde::log_prob_and_entropy_t(actions, out, f.ls)
            }
            (ActionSpec::Discrete { .. }, _) => distribution::categorical_t(out, actions),
            (ActionSpec::Box { .. }, Spread::None) => {
                return Err(AgentError::Unsupported(
                    "continuous policy without log_std".into(),
                ));
            }
        })
    }

    /// The loss as SB3 writes it from its parts, `policy + vf_coef·value + ent_coef·(−entropy)`
    /// (without CAPS), on the parts' device; [`loss_grad`]'s gradients assume this composition.
    fn total_loss(&self, policy: Tensor<1>, value: Tensor<1>, entropy: Tensor<1>) -> Tensor<1> {
        policy
            + value.mul_scalar(self.config.vf_coef)
            + entropy.neg().mul_scalar(self.config.ent_coef)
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

    /// Whether CAPS's terms are in the loss (continuous actions, λ_T or λ_S > 0).
    fn caps(&self) -> bool {
        matches!(self.action, ActionSpec::Box { .. })
            && (self.config.smooth_temporal > 0.0 || self.config.smooth_spatial > 0.0)
    }

    /// The loss's gradient, flat in store order, and the loss's parts (policy, value, entropy,
    /// total): bit for bit what autodiff through the whole Burn module gives (tested). The
    /// networks run forward and backward on the plain device ([`backprop`]), the actor on one
    /// thread and the critic on another; the loss's gradient is written out too
    /// ([`loss_grad`]), or with CAPS on, taken by autodiff from the networks' outputs as leaves.
    pub(crate) fn gradient(&mut self) -> Result<(Vec<f32>, Vec<f32>), AgentError> {
        let b = self.buffer.len();
        let plain = device::cpu();
        let activation = self.config.activation;
        let advantages = self.advantages();
        let obs = Tensor::<2>::from_data(
            TensorData::new(self.buffer.obs.clone(), [b, self.obs_dim]),
            &plain,
        );
        let actor = backprop::layers(&self.store, "actor", &plain);
        let critic = backprop::layers(&self.store, "critic", &plain);
        let grads = if self.caps() {
            self.gradient_with_caps(&actor, &critic, obs, advantages)?
        } else {
            let column = |v: Vec<f32>| Tensor::<2>::from_data(TensorData::new(v, [b, 1]), &plain);
            let (adv, returns) = (column(advantages), column(self.buffer.returns.clone()));
            let sde = self.config.use_sde;
            let actions = match &self.action {
                ActionSpec::Box { .. } if sde => None,
                ActionSpec::Box { .. } => Some(loss_grad::Actions::Gaussian {
                    actions: self.continuous_actions(&plain),
                    log_std: self.plain_log_std(&plain)?,
                }),
                ActionSpec::Discrete { .. } => {
                    Some(loss_grad::Actions::OneHot(self.one_hot(&plain)))
                }
            };
            let sde_inputs = if sde {
                Some((
                    self.continuous_actions(&plain),
                    self.plain_sde_log_std(&plain)?,
                ))
            } else {
                None
            };
            let (use_expln, learn_features) = (self.config.use_expln, self.config.learn_features);
            let (ent_coef, vf_coef) = (self.config.ent_coef, self.config.vf_coef);
            // The actor and the critic share nothing: each runs on its own thread.
            let ((actor_grads, terms), (critic_grads, value)) = rayon::join(
                || {
                    let (out, trace) = backprop::forward(&actor, activation, obs.clone());
                    let actions = match (actions, sde_inputs, trace.latent()) {
                        (Some(a), _, _) => a,
                        (None, Some((actions, log_std)), Some(latent)) => loss_grad::Actions::Sde {
                            actions,
                            log_std,
                            latent,
                            use_expln,
                            learn_features,
                        },
                        _ => unreachable!("gSDE's inputs are built whenever it is on"),
                    };
                    let terms = loss_grad::actor_terms(out, adv, actions, ent_coef);
                    let grads = backprop::backward_with_latent(
                        &actor,
                        trace,
                        terms.grad_out.clone(),
                        terms
                            .grad_latent
                            .clone()
                            .map(backprop::LatentGrad::ProductFirst),
                    );
                    (grads, terms)
                },
                || {
                    let (values, trace) = backprop::forward(&critic, activation, obs.clone());
                    let (value, grad) = loss_grad::value_term(values, returns, vf_coef);
                    (backprop::backward(&critic, trace, grad), value)
                },
            );
            let total = self.total_loss(terms.policy.clone(), value.clone(), terms.entropy.clone());
            NetGrads {
                actor: actor_grads,
                critic: critic_grads,
                log_std: terms.grad_log_std,
                sde_log_std: terms.grad_sde_log_std,
                parts: vec![terms.policy, value, terms.entropy, total],
            }
        };
        let g = flat_gradient(
            &self.store,
            &grads.actor,
            &grads.critic,
            grads.log_std,
            grads.sde_log_std,
        )?;
        let scalars = read_vec(Tensor::cat(grads.parts, 0), "loss")?;
        Ok((g, scalars))
    }

    /// The Gaussian's log-std from the store, `[k]`, on `device`.
    fn plain_log_std(&self, device: &Device) -> Result<Tensor<1>, AgentError> {
        let data = self
            .store
            .data("log_std")
            .ok_or_else(|| AgentError::Unsupported("continuous policy without log_std".into()))?;
        Ok(Tensor::from_data(data, device))
    }

    /// gSDE's log-std from the store, `[latent, columns]`, on `device`.
    fn plain_sde_log_std(&self, device: &Device) -> Result<Tensor<2>, AgentError> {
        let shape = crate::a2c::sde_shape(&self.config, self.action.actor_outputs());
        let values = self
            .store
            .get("sde_log_std")
            .ok_or_else(|| AgentError::Unsupported("gSDE policy without sde_log_std".into()))?;
        Ok(Tensor::from_data(
            TensorData::new(values.to_vec(), shape),
            device,
        ))
    }

    /// The loss's spread on `device` (gSDE's features `latent` from the actor's pass).
    pub(crate) fn spread(
        &self,
        latent: Option<Tensor<2>>,
        device: &Device,
    ) -> Result<Spread, AgentError> {
        match (&self.action, latent) {
            (ActionSpec::Discrete { .. }, _) => Ok(Spread::None),
            (ActionSpec::Box { .. }, Some(latent)) if self.config.use_sde => Ok(Spread::Sde {
                log_std: self.plain_sde_log_std(device)?,
                latent,
            }),
            (ActionSpec::Box { .. }, _) => Ok(Spread::Fixed(self.plain_log_std(device)?)),
        }
    }

    /// The rollout's (unclipped) continuous actions, `[b, k]`.
    fn continuous_actions(&self, device: &Device) -> Tensor<2> {
        let (b, k) = (self.buffer.len(), self.action.actor_outputs());
        Tensor::from_data(TensorData::new(self.buffer.actions.clone(), [b, k]), device)
    }

    /// The rollout's discrete actions one-hot, `[b, n]`.
    fn one_hot(&self, device: &Device) -> Tensor<2> {
        let (b, k) = (self.buffer.len(), self.action.actor_outputs());
        let mut one_hot = vec![0.0f32; b * k];
        for (i, a) in self.buffer.actions.iter().enumerate() {
            one_hot[i * k + *a as usize] = 1.0;
        }
        Tensor::from_data(TensorData::new(one_hot, [b, k]), device)
    }

    /// [`A2c::gradient`] with CAPS on: the networks as there, the loss (with its smoothness
    /// terms, which need a second actor pass on perturbed states) through autodiff from the
    /// networks' outputs as leaves.
    fn gradient_with_caps(
        &mut self,
        actor: &[backprop::Layer],
        critic: &[backprop::Layer],
        obs: Tensor<2>,
        advantages: Vec<f32>,
    ) -> Result<NetGrads, AgentError> {
        let b = self.buffer.len();
        let (plain, dev) = (device::cpu(), self.device.clone());
        let activation = self.config.activation;
        let noise = self.spatial_noise();
        let ((out, actor_trace, perturbed), (values, critic_trace)) = rayon::join(
            || {
                let (out, trace) = backprop::forward(actor, activation, obs.clone());
                let perturbed = noise.map(|noise| {
                    let noise =
                        Tensor::<2>::from_data(TensorData::new(noise, [b, self.obs_dim]), &plain);
                    backprop::forward(actor, activation, obs.clone() + noise)
                });
                (out, trace, perturbed)
            },
            || backprop::forward(critic, activation, obs.clone()),
        );
        let leaf = |t: Tensor<2>| Tensor::<2>::from_data(t.into_data(), &dev).require_grad();
        let (out, values) = (leaf(out), leaf(values));
        let (perturbed, perturbed_trace) = match perturbed {
            Some((p, trace)) => (Some(leaf(p)), Some(trace)),
            None => (None, None),
        };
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
        let losses = self.loss(
            out.clone(),
            values.clone(),
            perturbed.clone(),
            spread,
            advantages,
        )?;
        let grads = losses.total.backward();
        let grad_of = |t: &Tensor<2>| {
            t.grad(&grads)
                .unwrap_or_else(|| Tensor::zeros(t.dims(), &plain))
        };
        let (g_out, g_values) = (grad_of(&out), grad_of(&values));
        let g_latent = latent
            .as_ref()
            .filter(|_| self.config.learn_features)
            .map(|l| backprop::LatentGrad::LayerFirst(grad_of(l)));
        let g_perturbed = perturbed.as_ref().map(grad_of);
        let (actor_grads, critic_grads) = rayon::join(
            || {
                let mut grads = backprop::backward_with_latent(actor, actor_trace, g_out, g_latent);
                if let (Some(g_p), Some(trace)) = (g_perturbed, perturbed_trace) {
                    // The actor's parameters feed two forward passes: autodiff adds the two.
                    let extra = backprop::backward(actor, trace, g_p);
                    for (g, e) in grads.iter_mut().zip(extra) {
                        g.weight = e.weight + g.weight.clone();
                        g.bias = e.bias + g.bias.clone();
                    }
                }
                grads
            },
            || backprop::backward(critic, critic_trace, g_values),
        );
        Ok(NetGrads {
            actor: actor_grads,
            critic: critic_grads,
            log_std: log_std.and_then(|l| l.grad(&grads)),
            sde_log_std: sde_log_std.and_then(|l| l.grad(&grads)),
            parts: vec![
                losses.policy.detach(),
                losses.value.detach(),
                losses.entropy.detach(),
                losses.total.detach(),
            ],
        })
    }

    /// One gradient update on the collected rollout.
    pub fn update(&mut self) -> Result<UpdateStats, AgentError> {
        let (mut g, scalars) = self.gradient()?;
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
            ppo: None,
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
    use burn::prelude::*;
    use epersist_checkpoint::Activation;
    use epersist_env::{CartPole, Env, Pendulum, VecEnv};
    use epersist_robot::{RobotEnvConfig, WheeledEnv};

    use crate::a2c::A2c;
    use crate::config::A2cConfig;
    use crate::params::ParamStore;
    use crate::update::Spread;

    /// The gradient and the loss's parts as autodiff gives them through the whole Burn module
    /// (the update's definition before [`crate::backprop`] and [`crate::loss_grad`]).
    fn autodiff_gradient(agent: &mut A2c) -> (Vec<f32>, Vec<f32>) {
        let dev = agent.device.clone();
        let (b, d) = (agent.buffer.len(), agent.obs_dim);
        let model = agent.store.load_into(agent.model.clone(), &dev);
        let obs = Tensor::<2>::from_data(TensorData::new(agent.buffer.obs.clone(), [b, d]), &dev);
        let (latent, out) = model.actor.forward_with_latent(obs.clone());
        let perturbed = agent.spatial_noise().map(|noise| {
            let noise = Tensor::<2>::from_data(TensorData::new(noise, [b, d]), &dev);
            model.actor.forward(obs.clone() + noise)
        });
        let values = model.critic.forward(obs);
        let spread = match (&model.log_std, &model.sde_log_std) {
            (Some(l), _) => Spread::Fixed(l.val()),
            (None, Some(l)) => Spread::Sde {
                log_std: l.val(),
                // SB3 detaches the features unless `learn_features`.
                latent: if agent.config.learn_features {
                    latent
                } else {
                    latent.detach()
                },
            },
            (None, None) => Spread::None,
        };
        let advantages = agent.advantages();
        let losses = agent
            .loss(out, values, perturbed, spread, advantages)
            .unwrap();
        let parts = Tensor::cat(
            vec![
                losses.policy.clone().detach(),
                losses.value.clone().detach(),
                losses.entropy.clone().detach(),
                losses.total.clone().detach(),
            ],
            0,
        );
        let parts = parts.into_data().try_into_vec::<f32>().unwrap();
        (
            ParamStore::grads_of(&model, &losses.total.backward()),
            parts,
        )
    }

    /// Trains `agent` on `envs` for a few updates, checking before each that the update's
    /// gradient equals autodiff's through the whole module bit for bit.
    fn check_gradients<E: Env>(mut agent: A2c, mut envs: VecEnv<E>) {
        agent.start(&mut envs, 3).unwrap();
        for update in 0..5 {
            agent.collect(&mut envs).unwrap();
            let rng = agent.rng.clone();
            let (want, want_parts) = autodiff_gradient(&mut agent);
            agent.rng = rng;
            let (got, parts) = agent.gradient().unwrap();
            let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
            assert_eq!(
                bits(&parts),
                bits(&want_parts),
                "update {update}: the loss's parts"
            );
            assert_eq!(got.len(), want.len());
            let differ = got
                .iter()
                .zip(&want)
                .filter(|(a, b)| a.to_bits() != b.to_bits())
                .count();
            if differ > 0 {
                for slot in &agent.store.slots {
                    let n = slot
                        .range()
                        .filter(|&i| got[i].to_bits() != want[i].to_bits());
                    eprintln!("{}: {} differ", slot.name, n.count());
                }
            }
            assert_eq!(
                differ,
                0,
                "update {update}: {differ} of {} differ",
                got.len()
            );
            assert!(
                got.iter().any(|g| *g != 0.0),
                "a gradient that is not all zeros"
            );
            agent.update().unwrap();
        }
    }

    #[test]
    fn the_gradient_is_autodiffs_bit_for_bit_on_cartpole() {
        for (activation, ent_coef) in [
            (Activation::Tanh, 0.0),
            (Activation::Tanh, 0.01),
            (Activation::Relu, 0.01),
        ] {
            let config = A2cConfig {
                activation,
                ent_coef,
                ..A2cConfig::default()
            };
            let envs = VecEnv::from_fn(8, |_| CartPole::new()).unwrap();
            let agent = A2c::new(config, &envs.envs()[0], 8, 5).unwrap();
            check_gradients(agent, envs);
        }
    }

    #[test]
    fn the_gradient_is_autodiffs_bit_for_bit_on_the_robot_with_caps() {
        let env = WheeledEnv::new_wheeled(RobotEnvConfig::default()).unwrap();
        for (smooth_temporal, smooth_spatial) in [(0.0, 0.0), (0.5, 0.2)] {
            let config = A2cConfig {
                n_steps: 8,
                normalize_obs: true,
                hidden: vec![32, 32],
                critic_hidden: vec![64, 64],
                ent_coef: 0.01,
                smooth_temporal,
                smooth_spatial,
                ..A2cConfig::default()
            };
            let envs = VecEnv::from_fn(4, |_| env.clone()).unwrap();
            let agent = A2c::new(config, &env, 4, 9).unwrap();
            check_gradients(agent, envs);
        }
    }

    #[test]
    fn the_gradient_is_autodiffs_bit_for_bit_with_gsde() {
        // Each of SB3's gSDE options, on both sides of expln's threshold.
        for (full_std, use_expln, learn_features, log_std_init) in [
            (true, false, false, -2.0),
            (false, false, false, -2.0),
            (true, true, false, 0.5),
            (true, true, false, -0.5),
            (true, false, true, -1.0),
            (false, true, true, 0.3),
        ] {
            let config = A2cConfig {
                n_steps: 8,
                use_sde: true,
                full_std,
                use_expln,
                learn_features,
                log_std_init,
                ent_coef: 0.01,
                normalize_obs: true,
                ..A2cConfig::default()
            };
            let envs = VecEnv::from_fn(8, |_| Pendulum::new()).unwrap();
            let agent = A2c::new(config, &envs.envs()[0], 8, 5).unwrap();
            check_gradients(agent, envs);
        }
        // With CAPS the loss goes through autodiff from the networks' outputs and features.
        let env = WheeledEnv::new_wheeled(RobotEnvConfig::default()).unwrap();
        for learn_features in [false, true] {
            let config = A2cConfig {
                n_steps: 8,
                hidden: vec![16, 16],
                use_sde: true,
                learn_features,
                smooth_temporal: 0.5,
                smooth_spatial: 0.2,
                ..A2cConfig::default()
            };
            let envs = VecEnv::from_fn(4, |_| env.clone()).unwrap();
            let agent = A2c::new(config, &env, 4, 9).unwrap();
            check_gradients(agent, envs);
        }
    }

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
