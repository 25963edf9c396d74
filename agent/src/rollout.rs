//! Rollout collection: every environment of a [`VecEnv`] steps `n_steps` under the fixed
//! current policy, in one fork-join per rollout, filling the buffer; then GAE.

use epersist_checkpoint::mlp::MlpScratch;
use epersist_checkpoint::{ActionSpec, Mlp};
use epersist_env::{Env, VecEnv};
use rand::RngExt;
use rand_distr::StandardNormal;

use crate::a2c::{A2c, AgentError, AgentRng, RECENT_EPISODES};
use crate::normalizer::ObsNormalizer;
use crate::{distribution, gsde};

/// The rollout's f32 networks cost about this per multiply-accumulate, activations included
/// (CartPole's actor and critic, 8.9k MACs a step: 40 steps in ≈ 85 µs on one thread of this
/// 2-core machine); with the environments' step cost it sizes the rollout's rayon tasks.
const POLICY_NS_PER_MAC: f64 = 0.25;

/// One environment's rows of the rollout buffer and its sampling state, for a rollout chunk.
struct EnvRows<'a> {
    obs: &'a mut [f32],
    actions: &'a mut [f32],
    rewards: &'a mut [f32],
    /// `γ·V(final observation)` of a truncated step, added to its reward after any reward
    /// normalisation (SB3 bootstraps the normalised reward).
    bootstrap: &'a mut [Option<f32>],
    dones: &'a mut [bool],
    values: &'a mut [f32],
    log_probs: &'a mut [f32],
    raw: &'a mut [f32],
    last_raw: &'a mut [f32],
    rng: &'a mut AgentRng,
    last_value: &'a mut f32,
    /// gSDE's exploration matrix of this environment (empty without gSDE).
    exploration: &'a mut [f32],
}

/// The fixed policy of one rollout, shared read-only by the rollout chunks.
struct RolloutPolicy<'a> {
    actor: &'a Mlp,
    critic: &'a Mlp,
    normalizer: Option<&'a ObsNormalizer>,
    action: &'a ActionSpec,
    std: Vec<f32>,
    log_std: &'a [f32],
    /// gSDE's standard deviations `[latent, actions]`, and the resampling period in steps
    /// (≤ 0: once per rollout); None without gSDE.
    sde: Option<(Vec<f32>, i64)>,
}

impl RolloutPolicy<'_> {
    fn normalize(&self, raw: &[f32], out: &mut [f32]) {
        out.copy_from_slice(raw);
        if let Some(n) = self.normalizer {
            n.normalize(out);
        }
    }

    /// Samples an action from the actor's output `out` (and, with gSDE, its features `latent`
    /// and the environment's exploration matrix) into `stored` (as the learner keeps it) and
    /// `env_action` (as the environment gets it); returns its log-probability.
    fn sample(
        &self,
        out: &[f32],
        latent: &[f32],
        exploration: &[f32],
        rng: &mut AgentRng,
        stored: &mut [f32],
        env_action: &mut [f32],
    ) -> f32 {
        match self.action {
            ActionSpec::Box { low, high } if self.sde.is_some() => {
                let std = self.sde.as_ref().map_or(&[][..], |(s, _)| s.as_slice());
                let lp = gsde::sample(out, latent, std, exploration, stored);
                for j in 0..out.len() {
                    env_action[j] = stored[j].clamp(low[j], high[j]);
                }
                lp
            }
            ActionSpec::Box { low, high } => {
                for j in 0..out.len() {
                    let z: f32 = rng.sample(StandardNormal);
                    stored[j] = out[j] + self.std[j] * z;
                    env_action[j] = stored[j].clamp(low[j], high[j]);
                }
                distribution::gaussian_log_prob(stored, out, self.log_std)
            }
            ActionSpec::Discrete { .. } => {
                let mut lp = vec![0.0; out.len()];
                distribution::log_softmax(out, &mut lp);
                let u: f32 = rng.random();
                let mut acc = 0.0;
                let mut idx = out.len() - 1;
                for (j, l) in lp.iter().enumerate() {
                    acc += l.exp();
                    if u < acc {
                        idx = j;
                        break;
                    }
                }
                stored[0] = idx as f32;
                env_action[0] = idx as f32;
                lp[idx]
            }
        }
    }
}

impl A2c {
    /// Resets the environments with `seed` and takes their first observations.
    pub fn start<E: Env>(&mut self, envs: &mut VecEnv<E>, seed: u64) -> Result<(), AgentError> {
        self.check_envs(envs)?;
        let obs = envs.reset(seed)?.to_vec();
        if let Some(n) = &mut self.normalizer {
            n.update(&obs);
        }
        if let Some(n) = &mut self.reward_normalizer {
            n.reset_returns();
        }
        self.last_raw = obs;
        Ok(())
    }

    fn check_envs<E: Env>(&self, envs: &VecEnv<E>) -> Result<(), AgentError> {
        if envs.len() != self.n_envs
            || envs.obs_dim() != self.obs_dim
            || envs.act_dim() != self.action.flat_dim()
        {
            return Err(AgentError::Unsupported(format!(
                "the agent was built for {} envs with {} observations and {} actions, got {} with {} and {}",
                self.n_envs,
                self.obs_dim,
                self.action.flat_dim(),
                envs.len(),
                envs.obs_dim(),
                envs.act_dim()
            )));
        }
        Ok(())
    }

    /// Collects one rollout of `n_steps` from `envs` into the buffer and computes GAE.
    ///
    /// Each rayon chunk of environments runs its whole rollout (policy, sampling, env steps)
    /// with one fork-join; every environment samples from its own generator and the policy and
    /// normaliser are fixed for the rollout, so the result does not depend on the thread count.
    /// The normaliser then folds in the rollout's observations (SB3 does it step by step).
    pub fn collect<E: Env>(&mut self, envs: &mut VecEnv<E>) -> Result<(), AgentError> {
        self.check_envs(envs)?;
        let (n, od, t_max) = (self.n_envs, self.obs_dim, self.config.n_steps);
        let ad = self.action.flat_dim();
        let log_std: Vec<f32> = self.store.get("log_std").unwrap_or_default().to_vec();
        let gamma = self.config.gamma;
        let sde = self.config.use_sde.then(|| {
            let latent = self.config.hidden.last().copied().unwrap_or(0);
            let log_std = self.store.get("sde_log_std").unwrap_or_default();
            let std = gsde::std_matrix(log_std, latent, ad, self.config.use_expln);
            (std, self.config.sde_sample_freq)
        });
        let matrix = sde.as_ref().map_or(0, |(std, _)| std.len());
        self.sde_exploration.resize(n * matrix, 0.0);
        let mut raw = vec![0.0f32; n * t_max * od];
        let mut last_values = vec![0.0f32; n];
        let mut bootstrap = vec![None; n * t_max];
        let policy = RolloutPolicy {
            actor: &self.actor,
            critic: &self.critic,
            normalizer: self.normalizer.as_ref(),
            action: &self.action,
            std: log_std.iter().map(|l| l.exp()).collect(),
            log_std: &log_std,
            sde,
        };
        // Each environment's rows of every buffer, side by side.
        let b = &mut self.buffer;
        let mut obs = b.obs.chunks_mut(t_max * od);
        let mut actions = b.actions.chunks_mut(t_max * ad);
        let mut rewards = b.rewards.chunks_mut(t_max);
        let mut bootstraps = bootstrap.chunks_mut(t_max);
        let mut dones = b.dones.chunks_mut(t_max);
        let mut values = b.values.chunks_mut(t_max);
        let mut log_probs = b.log_probs.chunks_mut(t_max);
        let mut raw_rows = raw.chunks_mut(t_max * od);
        let mut last_raw = self.last_raw.chunks_mut(od);
        let mut rngs = self.env_rngs.iter_mut();
        let mut last_value = last_values.iter_mut();
        let mut explorations = self.sde_exploration.chunks_mut(matrix.max(1));
        let mut no_matrix = std::iter::repeat_with(|| &mut [][..]);
        let mut rows: Vec<EnvRows<'_>> = (0..n)
            .map_while(|_| {
                Some(EnvRows {
                    obs: obs.next()?,
                    actions: actions.next()?,
                    rewards: rewards.next()?,
                    bootstrap: bootstraps.next()?,
                    dones: dones.next()?,
                    values: values.next()?,
                    log_probs: log_probs.next()?,
                    raw: raw_rows.next()?,
                    last_raw: last_raw.next()?,
                    rng: rngs.next()?,
                    last_value: last_value.next()?,
                    exploration: if matrix > 0 {
                        explorations.next()?
                    } else {
                        no_matrix.next()?
                    },
                })
            })
            .collect();
        let policy_ns = (self.actor.macs() + self.critic.macs()) as f64 * POLICY_NS_PER_MAC;
        let work_ns = t_max as u64 * (envs.step_cost_ns() + policy_ns as u64);
        envs.par_chunks_with_work(work_ns, &mut rows, |chunk, rows| {
            let mut scratch = MlpScratch::default();
            let mut x = vec![0.0f32; od];
            let mut out = vec![0.0f32; policy.action.actor_outputs()];
            let mut v = [0.0f32];
            let mut env_action = vec![0.0f32; ad];
            let mut latent = Vec::new();
            for (j, r) in rows.iter_mut().enumerate() {
                for t in 0..t_max {
                    if let Some((std, freq)) = &policy.sde {
                        // SB3 draws at the rollout's start and every `sde_sample_freq` steps.
                        if t == 0 || (*freq > 0 && t as i64 % freq == 0) {
                            gsde::draw_exploration(std, r.rng, r.exploration);
                        }
                    }
                    policy.normalize(r.last_raw, &mut x);
                    policy.actor.forward(&x, &mut out, &mut scratch);
                    if policy.sde.is_some() {
                        latent.clear();
                        latent.extend_from_slice(policy.actor.last_input(&scratch));
                    }
                    policy.critic.forward(&x, &mut v, &mut scratch);
                    r.obs[t * od..(t + 1) * od].copy_from_slice(&x);
                    r.values[t] = v[0];
                    let a = &mut r.actions[t * ad..(t + 1) * ad];
                    r.log_probs[t] =
                        policy.sample(&out, &latent, r.exploration, r.rng, a, &mut env_action);
                    let s = chunk.step(j, &env_action)?;
                    r.rewards[t] = s.reward;
                    r.bootstrap[t] = None;
                    if s.truncated && !s.terminated {
                        // Bootstrap on truncation (SB3): the time limit is not a terminal state.
                        policy.normalize(chunk.final_obs(j), &mut x);
                        policy.critic.forward(&x, &mut v, &mut scratch);
                        r.bootstrap[t] = Some(gamma * v[0]);
                    }
                    r.dones[t] = s.done();
                    r.last_raw.copy_from_slice(chunk.obs(j));
                    r.raw[t * od..(t + 1) * od].copy_from_slice(chunk.obs(j));
                }
                policy.normalize(r.last_raw, &mut x);
                policy.critic.forward(&x, &mut v, &mut scratch);
                *r.last_value = v[0];
            }
            Ok(())
        })?;
        drop(rows);
        self.steps += (n * t_max) as u64;
        for ep in envs.finished() {
            self.episodes += 1;
            if self.recent.len() == RECENT_EPISODES {
                self.recent.pop_front();
            }
            self.recent.push_back(ep.ret);
        }
        if let Some(norm) = &mut self.normalizer {
            norm.update(&raw);
        }
        // After the rollout, yet step by step as SB3 does while stepping: no action depends on
        // the scaled rewards.
        if let Some(norm) = &mut self.reward_normalizer {
            norm.normalize_rollout(&mut self.buffer.rewards, &self.buffer.dones, t_max);
        }
        for (r, b) in self.buffer.rewards.iter_mut().zip(&bootstrap) {
            if let Some(b) = b {
                *r += b;
            }
        }
        self.buffer
            .compute_gae(&last_values, gamma, self.config.gae_lambda);
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use epersist_env::{Pendulum, VecEnv};

    use crate::a2c::A2c;
    use crate::config::A2cConfig;

    /// One 64-step rollout on Pendulum from `config`; per step, the sampled action minus the
    /// policy's mean, and whether the episode went on to the next step.
    fn noise(config: A2cConfig) -> Vec<f32> {
        let mut envs = VecEnv::from_fn(1, |_| Pendulum::new()).unwrap();
        let config = A2cConfig {
            n_steps: 64,
            ..config
        };
        let mut agent = A2c::new(config, &envs.envs()[0], 1, 11).unwrap();
        agent.start(&mut envs, 11).unwrap();
        agent.collect(&mut envs).unwrap();
        let d = agent.obs_dim;
        let mut scratch = agent.scratch.clone();
        (0..64)
            .map(|t| {
                let mut mean = [0.0];
                let x = &agent.buffer.obs[t * d..(t + 1) * d];
                agent.actor.forward(x, &mut mean, &mut scratch);
                agent.buffer.actions[t] - mean[0]
            })
            .collect()
    }

    /// Mean |n_{t+1} − n_t| over mean |n_t|: about 1.13 for independent draws, near 0 for
    /// noise that follows a slowly changing state.
    fn jerk(n: &[f32]) -> f32 {
        let step: f32 =
            n.windows(2).map(|w| (w[1] - w[0]).abs()).sum::<f32>() / (n.len() - 1) as f32;
        step / (n.iter().map(|v| v.abs()).sum::<f32>() / n.len() as f32)
    }

    /// gSDE's point: the noise of consecutive actions is nearly the same (the features change
    /// little in one 50 ms step), where per-step Gaussian noise is drawn afresh; resampling the
    /// matrix every step makes it fresh again.
    #[test]
    fn gsde_noise_changes_smoothly_from_step_to_step() {
        let gsde = A2cConfig {
            use_sde: true,
            log_std_init: -1.0,
            ..A2cConfig::default()
        };
        let smooth = jerk(&noise(gsde.clone()));
        let every_step = jerk(&noise(A2cConfig {
            sde_sample_freq: 1,
            ..gsde
        }));
        let gaussian = jerk(&noise(A2cConfig::default()));
        assert!(smooth < 0.3, "gSDE: {smooth}");
        assert!(every_step > 0.7, "gSDE resampled every step: {every_step}");
        assert!(gaussian > 0.7, "per-step Gaussian: {gaussian}");
    }
}
