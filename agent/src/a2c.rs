//! The A2C learner: roll out a [`VecEnv`], compute GAE, update actor and critic with Burn.

use std::collections::VecDeque;

use burn::module::{Module, Param};
use burn::prelude::*;
use epersist_env::{Env, EnvError, Space, VecEnv};
use epersist_export::mlp::MlpScratch;
use epersist_export::{ActionSpec, Mlp};
use rand::{RngExt, SeedableRng};
use rand_distr::StandardNormal;

use crate::buffer::RolloutBuffer;
use crate::config::{A2cConfig, ConfigError, LrSchedule};
use crate::distribution;
use crate::network::{ActorCritic, Mlp as BurnMlp};
use crate::normalizer::ObsNormalizer;
use crate::optim::{Optimizer, clip_global_norm};
use crate::params::ParamStore;
use crate::{device, init};

/// The agent's random generator (action sampling, initialisation).
pub type AgentRng = rand_pcg::Pcg64Mcg;

/// Why training could not go on.
#[derive(Debug, thiserror::Error)]
pub enum AgentError {
    /// A bad setting.
    #[error(transparent)]
    Config(#[from] ConfigError),
    /// The environment refused a call.
    #[error("environment: {0}")]
    Env(#[from] EnvError),
    /// A loss, gradient or parameter became NaN or infinite; parameters were left as before it.
    #[error(
        "non-finite {what} in update {update}: training stopped, parameters kept from update {last_good}"
    )]
    NonFinite {
        /// What went non-finite (`loss`, `gradient`, `parameters`).
        what: &'static str,
        /// The update (1-based) where it happened.
        update: u64,
        /// The last update whose parameters are kept.
        last_good: u64,
    },
    /// Spaces the agent does not support or that disagree with the agent.
    #[error("{0}")]
    Unsupported(String),
}

/// What one update measured (SB3's `train/*` metrics).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct UpdateStats {
    /// `−mean(A·log π(a|s))`.
    pub policy_loss: f32,
    /// `mean((R − V)²)`.
    pub value_loss: f32,
    /// Mean policy entropy.
    pub entropy: f32,
    /// `1 − Var(R − V)/Var(R)` over the rollout.
    pub explained_variance: f32,
    /// Global gradient norm before clipping.
    pub grad_norm: f32,
    /// Learning rate used.
    pub learning_rate: f32,
}

/// The action space as the agent sees it.
fn action_spec(space: &Space) -> Result<ActionSpec, AgentError> {
    match space {
        Space::Discrete(n) if *n >= 2 => Ok(ActionSpec::Discrete { n: *n }),
        Space::Box(b) if b.dim() >= 1 => {
            if b.low().iter().chain(b.high()).any(|v| !v.is_finite()) {
                return Err(AgentError::Unsupported(
                    "continuous actions need finite bounds".into(),
                ));
            }
            Ok(ActionSpec::Box {
                low: b.low().to_vec(),
                high: b.high().to_vec(),
            })
        }
        other => Err(AgentError::Unsupported(format!(
            "unsupported action space {other:?}"
        ))),
    }
}

/// Everything a checkpoint restores into a fresh learner.
pub(crate) struct Restored {
    pub(crate) values: Vec<f32>,
    pub(crate) optimizer: Optimizer,
    pub(crate) normalizer: Option<ObsNormalizer>,
    pub(crate) rng: AgentRng,
    pub(crate) env_rngs: Vec<AgentRng>,
    /// Steps, updates, episodes.
    pub(crate) counters: (u64, u64, u64),
    pub(crate) recent: Vec<f64>,
}

/// One environment's rows of the rollout buffer and its sampling state, for a rollout chunk.
struct EnvRows<'a> {
    obs: &'a mut [f32],
    actions: &'a mut [f32],
    rewards: &'a mut [f32],
    dones: &'a mut [bool],
    values: &'a mut [f32],
    log_probs: &'a mut [f32],
    raw: &'a mut [f32],
    last_raw: &'a mut [f32],
    rng: &'a mut AgentRng,
    last_value: &'a mut f32,
}

/// The fixed policy of one rollout, shared read-only by the rollout chunks.
struct RolloutPolicy<'a> {
    actor: &'a Mlp,
    critic: &'a Mlp,
    normalizer: Option<&'a ObsNormalizer>,
    action: &'a ActionSpec,
    std: Vec<f32>,
    log_std: &'a [f32],
}

impl RolloutPolicy<'_> {
    fn normalize(&self, raw: &[f32], out: &mut [f32]) {
        out.copy_from_slice(raw);
        if let Some(n) = self.normalizer {
            n.normalize(out);
        }
    }

    /// Samples an action from the actor's output `out` into `stored` (as the learner keeps it)
    /// and `env_action` (as the environment gets it); returns its log-probability.
    fn sample(
        &self,
        out: &[f32],
        rng: &mut AgentRng,
        stored: &mut [f32],
        env_action: &mut [f32],
    ) -> f32 {
        match self.action {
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

/// The A2C learner and its state: parameters, optimizer, normaliser, generator, counters.
pub struct A2c {
    config: A2cConfig,
    obs_dim: usize,
    action: ActionSpec,
    n_envs: usize,
    store: ParamStore,
    optimizer: Optimizer,
    normalizer: Option<ObsNormalizer>,
    model: ActorCritic,
    device: Device,
    actor: Mlp,
    critic: Mlp,
    scratch: MlpScratch,
    rng: AgentRng,
    buffer: RolloutBuffer,
    last_raw: Vec<f32>,
    env_rngs: Vec<AgentRng>,
    steps: u64,
    updates: u64,
    episodes: u64,
    planned_steps: u64,
    recent: VecDeque<f64>,
}

/// Episodes kept for [`A2c::recent_mean_return`] (SB3's `StopTrainingOnRewardThreshold` window
/// in the acceptance criterion is 20).
pub const RECENT_EPISODES: usize = 20;

impl A2c {
    /// A fresh learner for environments shaped like `env`, `n_envs` of them, seeded by `seed`.
    pub fn new<E: Env>(
        config: A2cConfig,
        env: &E,
        n_envs: usize,
        seed: u64,
    ) -> Result<Self, AgentError> {
        config.validate()?;
        if n_envs == 0 {
            return Err(AgentError::Unsupported(
                "at least one environment is needed".into(),
            ));
        }
        let obs_dim = env.observation_space().dim();
        let action = action_spec(env.action_space())?;
        let device = device::autodiff();
        let outputs = action.actor_outputs();
        let model = ActorCritic {
            actor: BurnMlp::new(obs_dim, &config.hidden, outputs, config.activation, &device),
            critic: BurnMlp::new(obs_dim, &config.hidden, 1, config.activation, &device),
            log_std: matches!(action, ActionSpec::Box { .. }).then(|| {
                Param::from_tensor(Tensor::<1>::full([outputs], config.log_std_init, &device))
            }),
        };
        let mut store = ParamStore::from_module(&model);
        let mut rng = AgentRng::seed_from_u64(seed);
        if config.ortho_init {
            init::init_network(&mut store, "actor", init::POLICY_GAIN, &mut rng);
            init::init_network(&mut store, "critic", init::VALUE_GAIN, &mut rng);
        }
        let optimizer = Optimizer::new(config.optimizer.clone(), store.len());
        let normalizer = config
            .normalize_obs
            .then(|| ObsNormalizer::new(obs_dim, config.obs_clip));
        let mut agent = Self {
            buffer: RolloutBuffer::new(config.n_steps, n_envs, obs_dim, action.flat_dim()),
            actor: Mlp {
                layers: Vec::new(),
                activation: config.activation,
            },
            critic: Mlp {
                layers: Vec::new(),
                activation: config.activation,
            },
            config,
            obs_dim,
            action,
            n_envs,
            store,
            optimizer,
            normalizer,
            model,
            device,
            scratch: MlpScratch::default(),
            rng,
            last_raw: vec![0.0; n_envs * obs_dim],
            env_rngs: Vec::new(),
            steps: 0,
            updates: 0,
            episodes: 0,
            planned_steps: 0,
            recent: VecDeque::new(),
        };
        agent.env_rngs = (0..n_envs)
            .map(|_| AgentRng::seed_from_u64(agent.rng.random()))
            .collect();
        agent.refresh_f32();
        Ok(agent)
    }

    /// The settings.
    pub fn config(&self) -> &A2cConfig {
        &self.config
    }

    /// Observation width.
    pub fn obs_dim(&self) -> usize {
        self.obs_dim
    }

    /// The action space.
    pub fn action(&self) -> &ActionSpec {
        &self.action
    }

    /// Environments per rollout.
    pub fn n_envs(&self) -> usize {
        self.n_envs
    }

    /// The parameters.
    pub fn params(&self) -> &ParamStore {
        &self.store
    }

    /// The optimizer and its state.
    pub fn optimizer(&self) -> &Optimizer {
        &self.optimizer
    }

    /// The observation normaliser, if enabled.
    pub fn normalizer(&self) -> Option<&ObsNormalizer> {
        self.normalizer.as_ref()
    }

    /// The initialisation generator, for checkpoints.
    pub fn rng(&self) -> &AgentRng {
        &self.rng
    }

    /// The per-environment sampling generators, for checkpoints.
    pub fn env_rngs(&self) -> &[AgentRng] {
        &self.env_rngs
    }

    /// Environment steps taken.
    pub fn steps(&self) -> u64 {
        self.steps
    }

    /// Updates done.
    pub fn updates(&self) -> u64 {
        self.updates
    }

    /// Episodes finished.
    pub fn episodes(&self) -> u64 {
        self.episodes
    }

    /// Sets the step budget the linear learning-rate schedule decays over.
    pub fn set_planned_steps(&mut self, steps: u64) {
        self.planned_steps = steps;
    }

    /// Mean return of the last [`RECENT_EPISODES`] finished training episodes, if that many finished.
    pub fn recent_mean_return(&self) -> Option<f64> {
        (self.recent.len() == RECENT_EPISODES)
            .then(|| self.recent.iter().sum::<f64>() / RECENT_EPISODES as f64)
    }

    /// Restores counters, normaliser, optimizer state and generator (used by checkpoint loading).
    pub(crate) fn restore(&mut self, r: Restored) {
        if r.env_rngs.len() == self.n_envs {
            self.env_rngs = r.env_rngs;
        }
        self.store.values = r.values;
        self.optimizer = r.optimizer;
        self.normalizer = r.normalizer;
        self.rng = r.rng;
        (self.steps, self.updates, self.episodes) = r.counters;
        self.recent = r.recent.into_iter().collect();
        self.refresh_f32();
    }

    /// The recent episode returns, oldest first.
    pub fn recent_returns(&self) -> Vec<f64> {
        self.recent.iter().copied().collect()
    }

    /// Rebuilds the f32 rollout networks from the parameter store.
    fn refresh_f32(&mut self) {
        self.actor = self.f32_net("actor", self.action.actor_outputs());
        self.critic = self.f32_net("critic", 1);
    }

    fn f32_net(&self, prefix: &str, d_out: usize) -> Mlp {
        let mut widths = vec![self.obs_dim];
        widths.extend_from_slice(&self.config.hidden);
        widths.push(d_out);
        let layers = widths
            .windows(2)
            .enumerate()
            .map(|(k, w)| epersist_export::Dense {
                d_in: w[0],
                d_out: w[1],
                weight: self
                    .store
                    .get(&format!("{prefix}.{k}.weight"))
                    .unwrap_or_default()
                    .to_vec(),
                bias: self
                    .store
                    .get(&format!("{prefix}.{k}.bias"))
                    .unwrap_or_default()
                    .to_vec(),
            })
            .collect();
        Mlp {
            layers,
            activation: self.config.activation,
        }
    }

    /// Normalises raw observations in place with the current statistics (no update).
    pub fn normalize_obs(&self, obs: &mut [f32]) {
        if let Some(n) = &self.normalizer {
            n.normalize(obs);
        }
    }

    /// Resets the environments with `seed` and takes their first observations.
    pub fn start<E: Env>(&mut self, envs: &mut VecEnv<E>, seed: u64) -> Result<(), AgentError> {
        self.check_envs(envs)?;
        let obs = envs.reset(seed)?.to_vec();
        if let Some(n) = &mut self.normalizer {
            n.update(&obs);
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
        let mut raw = vec![0.0f32; n * t_max * od];
        let mut last_values = vec![0.0f32; n];
        let policy = RolloutPolicy {
            actor: &self.actor,
            critic: &self.critic,
            normalizer: self.normalizer.as_ref(),
            action: &self.action,
            std: log_std.iter().map(|l| l.exp()).collect(),
            log_std: &log_std,
        };
        let b = &mut self.buffer;
        let mut rows: Vec<EnvRows<'_>> = b
            .obs
            .chunks_mut(t_max * od)
            .zip(b.actions.chunks_mut(t_max * ad))
            .zip(b.rewards.chunks_mut(t_max))
            .zip(b.dones.chunks_mut(t_max))
            .zip(b.values.chunks_mut(t_max))
            .zip(b.log_probs.chunks_mut(t_max))
            .zip(raw.chunks_mut(t_max * od))
            .zip(self.last_raw.chunks_mut(od))
            .zip(self.env_rngs.iter_mut())
            .zip(last_values.iter_mut())
            .map(
                |(
                    (
                        (
                            ((((((obs, actions), rewards), dones), values), log_probs), raw),
                            last_raw,
                        ),
                        rng,
                    ),
                    last_value,
                )| {
                    EnvRows {
                        obs,
                        actions,
                        rewards,
                        dones,
                        values,
                        log_probs,
                        raw,
                        last_raw,
                        rng,
                        last_value,
                    }
                },
            )
            .collect();
        envs.par_chunks(&mut rows, |chunk, rows| {
            let mut scratch = MlpScratch::default();
            let mut x = vec![0.0f32; od];
            let mut out = vec![0.0f32; policy.action.actor_outputs()];
            let mut v = [0.0f32];
            let mut env_action = vec![0.0f32; ad];
            for (j, r) in rows.iter_mut().enumerate() {
                for t in 0..t_max {
                    policy.normalize(r.last_raw, &mut x);
                    policy.actor.forward(&x, &mut out, &mut scratch);
                    policy.critic.forward(&x, &mut v, &mut scratch);
                    r.obs[t * od..(t + 1) * od].copy_from_slice(&x);
                    r.values[t] = v[0];
                    let a = &mut r.actions[t * ad..(t + 1) * ad];
                    r.log_probs[t] = policy.sample(&out, r.rng, a, &mut env_action);
                    let s = chunk.step(j, &env_action)?;
                    let mut reward = s.reward;
                    if s.truncated && !s.terminated {
                        // Bootstrap on truncation (SB3): the time limit is not a terminal state.
                        policy.normalize(chunk.final_obs(j), &mut x);
                        policy.critic.forward(&x, &mut v, &mut scratch);
                        reward += gamma * v[0];
                    }
                    r.rewards[t] = reward;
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
        self.buffer
            .compute_gae(&last_values, gamma, self.config.gae_lambda);
        Ok(())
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
        let loss = policy_loss.clone()
            + value_loss.clone().mul_scalar(self.config.vf_coef)
            + entropy_loss.mul_scalar(self.config.ent_coef);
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

    /// The deterministic action of the current policy for one raw observation.
    pub fn act_deterministic(&mut self, obs: &[f32], action: &mut [f32]) {
        let mut x = obs.to_vec();
        self.normalize_obs(&mut x);
        let mut out = vec![0.0; self.action.actor_outputs()];
        self.actor.forward(&x, &mut out, &mut self.scratch);
        self.action.deterministic_action(&out, action);
    }

    /// The Burn module with the current parameters on the plain device (for tests and tools).
    pub fn module(&self) -> ActorCritic {
        self.store
            .load_into(self.model.clone(), &device::cpu())
            .valid()
    }

    /// Replaces a parameter value (for fault-injection tests of the NaN guard).
    pub fn params_mut(&mut self) -> &mut ParamStore {
        &mut self.store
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
