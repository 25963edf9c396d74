//! The A2C learner: roll out a [`VecEnv`](epersist_env::VecEnv), compute GAE, update actor and
//! critic with Burn.

use std::collections::VecDeque;

use burn::module::{Module, Param};
use burn::prelude::*;
use epersist_checkpoint::mlp::MlpScratch;
use epersist_checkpoint::{ActionSpec, Mlp, Policy};
use epersist_env::{Env, EnvError, Space};
use rand::{RngExt, SeedableRng};

use crate::buffer::RolloutBuffer;
use crate::config::{A2cConfig, ConfigError};
use crate::network::{ActorCritic, Mlp as BurnMlp};
use crate::normalizer::ObsNormalizer;
use crate::optim::Optimizer;
use crate::params::ParamStore;
use crate::reward_normalizer::RewardNormalizer;
use crate::{device, init};

/// The agent's random generator (action sampling, initialisation).
pub type AgentRng = rand_pcg::Pcg64Mcg;

/// Why training could not go on.
#[derive(Debug, thiserror::Error)]
pub enum AgentError {
    /// A bad setting.
    #[error(transparent)]
    Config(#[from] ConfigError),
    /// The environment refused a call (its error in the message, not `source()`, so a printed
    /// chain says it once).
    #[error("environment: {0}")]
    Env(EnvError),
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
    /// A callback of the learner loop failed (its message as given; the type is
    /// `callbacks::CallbackError`).
    #[error("{0}")]
    Callback(Box<dyn std::error::Error + Send + Sync>),
    /// A checkpoint could not be saved or loaded.
    #[error(transparent)]
    Checkpoint(#[from] epersist_checkpoint::CheckpointError),
}

impl From<EnvError> for AgentError {
    fn from(e: EnvError) -> Self {
        Self::Env(e)
    }
}

pub use crate::stats::{PpoStats, UpdateStats};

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

/// The shape of gSDE's log-std parameter: `[latent, actions]` with `full_std`, else
/// `[latent, 1]` (SB3's `proba_distribution_net`), the latent being the last hidden width.
pub(crate) fn sde_shape(config: &A2cConfig, actions: usize) -> [usize; 2] {
    let latent = config.hidden.last().copied().unwrap_or(0);
    [latent, if config.full_std { actions } else { 1 }]
}

/// Everything a checkpoint restores into a fresh learner.
pub(crate) struct Restored {
    pub(crate) values: Vec<f32>,
    pub(crate) optimizer: Optimizer,
    pub(crate) normalizer: Option<ObsNormalizer>,
    pub(crate) reward_normalizer: Option<RewardNormalizer>,
    pub(crate) rng: AgentRng,
    pub(crate) env_rngs: Vec<AgentRng>,
    pub(crate) sde_exploration: Vec<f32>,
    /// Steps, updates, episodes.
    pub(crate) counters: (u64, u64, u64),
    pub(crate) recent: Vec<f64>,
}

/// The A2C learner and its state: parameters, optimizer, normaliser, generator, counters.
pub struct A2c {
    pub(crate) config: A2cConfig,
    /// The environment's name and largest return, for [`A2c::save`].
    pub(crate) env_name: String,
    pub(crate) max_episode_return: Option<f32>,
    pub(crate) obs_dim: usize,
    pub(crate) action: ActionSpec,
    pub(crate) n_envs: usize,
    pub(crate) store: ParamStore,
    pub(crate) optimizer: Optimizer,
    pub(crate) normalizer: Option<ObsNormalizer>,
    pub(crate) reward_normalizer: Option<RewardNormalizer>,
    pub(crate) model: ActorCritic,
    pub(crate) device: Device,
    pub(crate) actor: Mlp,
    pub(crate) critic: Mlp,
    pub(crate) scratch: MlpScratch,
    pub(crate) rng: AgentRng,
    pub(crate) buffer: RolloutBuffer,
    pub(crate) last_raw: Vec<f32>,
    pub(crate) env_rngs: Vec<AgentRng>,
    /// gSDE's exploration matrices, one `[latent, actions]` per environment, row-major, as last
    /// drawn (empty without gSDE or before the first rollout).
    pub(crate) sde_exploration: Vec<f32>,
    pub(crate) steps: u64,
    pub(crate) updates: u64,
    pub(crate) episodes: u64,
    pub(crate) planned_steps: u64,
    pub(crate) recent: VecDeque<f64>,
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
        let continuous = matches!(action, ActionSpec::Box { .. });
        if config.use_sde && !continuous {
            return Err(AgentError::Unsupported(
                "`use_sde` (gSDE) needs continuous actions; this environment's are discrete".into(),
            ));
        }
        let model = ActorCritic {
            actor: BurnMlp::new(obs_dim, &config.hidden, outputs, config.activation, &device),
            critic: BurnMlp::new(
                obs_dim,
                config.critic_widths(),
                1,
                config.activation,
                &device,
            ),
            log_std: (continuous && !config.use_sde).then(|| {
                Param::from_tensor(Tensor::<1>::full([outputs], config.log_std_init, &device))
            }),
            sde_log_std: (continuous && config.use_sde).then(|| {
                let shape = sde_shape(&config, outputs);
                Param::from_tensor(Tensor::<2>::full(shape, config.log_std_init, &device))
            }),
        };
        let mut store = ParamStore::from_module(&model);
        let mut rng = AgentRng::seed_from_u64(seed);
        if config.ortho_init {
            init::init_network(&mut store, "actor", init::POLICY_GAIN, &mut rng);
            init::init_network(&mut store, "critic", init::VALUE_GAIN, &mut rng);
        } else {
            init::default_init_network(&mut store, "actor", &mut rng);
            init::default_init_network(&mut store, "critic", &mut rng);
        }
        let optimizer = Optimizer::new(config.optimizer.clone(), store.len());
        let normalizer = config
            .normalize_obs
            .then(|| ObsNormalizer::new(obs_dim, config.obs_clip));
        let reward_normalizer = config
            .normalize_reward
            .then(|| RewardNormalizer::new(n_envs, config.gamma, config.reward_clip));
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
            env_name: env.name().to_string(),
            max_episode_return: env.max_episode_return(),
            obs_dim,
            action,
            n_envs,
            store,
            optimizer,
            normalizer,
            reward_normalizer,
            model,
            device,
            scratch: MlpScratch::default(),
            rng,
            last_raw: vec![0.0; n_envs * obs_dim],
            env_rngs: Vec::new(),
            sde_exploration: Vec::new(),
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

    /// The name of the environment the learner trains on ([`Env::name`]).
    pub fn env_name(&self) -> &str {
        &self.env_name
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

    /// The reward normaliser, if enabled.
    pub fn reward_normalizer(&self) -> Option<&RewardNormalizer> {
        self.reward_normalizer.as_ref()
    }

    /// The initialisation generator, for checkpoints.
    pub fn rng(&self) -> &AgentRng {
        &self.rng
    }

    /// The per-environment sampling generators, for checkpoints.
    pub fn env_rngs(&self) -> &[AgentRng] {
        &self.env_rngs
    }

    /// gSDE's exploration matrices as last drawn, one `[latent, actions]` per environment,
    /// row-major (empty without gSDE or before the first rollout).
    pub fn sde_exploration(&self) -> &[f32] {
        &self.sde_exploration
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
        self.sde_exploration = r.sde_exploration;
        self.store.values = r.values;
        self.optimizer = r.optimizer;
        self.normalizer = r.normalizer;
        self.reward_normalizer = r.reward_normalizer;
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
    pub(crate) fn refresh_f32(&mut self) {
        self.actor = self.f32_net("actor", self.action.actor_outputs());
        self.critic = self.f32_net("critic", 1);
    }

    fn f32_net(&self, prefix: &str, d_out: usize) -> Mlp {
        let mut widths = vec![self.obs_dim];
        widths.extend_from_slice(if prefix == "critic" {
            self.config.critic_widths()
        } else {
            &self.config.hidden
        });
        widths.push(d_out);
        let layers = widths
            .windows(2)
            .enumerate()
            .map(|(k, w)| epersist_checkpoint::Dense {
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

    /// The current deterministic policy, exactly as a checkpoint of the learner would hold it
    /// (for periodic evaluation, without serialising the learner).
    pub fn policy(&self) -> Policy {
        let f32s = |v: &[f64]| v.iter().map(|x| *x as f32).collect::<Vec<_>>();
        let stats = self
            .normalizer
            .as_ref()
            .map(|n| (f32s(n.mean()), f32s(n.var()), n.epsilon(), n.clip()));
        let norm = stats
            .as_ref()
            .map(|(m, v, e, c)| (m.as_slice(), v.as_slice(), *e, *c));
        Policy::new(self.actor.clone(), self.action.clone(), norm)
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
