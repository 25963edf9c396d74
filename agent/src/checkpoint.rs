//! The learner ↔ the checkpoint format of `epersist-checkpoint`.
//!
//! Tensors: every parameter under its store name (`actor.<k>.weight` `[d_in, d_out]`,
//! `actor.<k>.bias`, `critic.<k>.*`, `log_std` or gSDE's `sde_log_std` `[latent, actions or 1]`),
//! `sde.exploration` (gSDE's exploration matrices `[envs, latent, actions]` as last drawn),
//! `obs_norm.mean`/`obs_norm.var` (f32, for readers), `optim.s1`/`optim.s2` (flat optimizer
//! state). The metadata's `learner` is
//! `{"kind": "a2c", "config": A2cConfig}` and `planned_steps` the budget the learning-rate
//! schedule decays over; `state.agent` holds what else resuming needs exactly: optimizer step
//! count, the generators, the normaliser in f64, and the recent episode returns (a format 2
//! file kept the configuration there too).

use std::collections::BTreeMap;

use epersist_checkpoint::FORMAT_VERSION;
use epersist_checkpoint::{
    Checkpoint, CheckpointMeta, EnvSpec, LearnerSpec, NetworkSpec, ObsNormSpec, RewardNormSpec,
    Tensor,
};
use epersist_env::Env;
use serde::{Deserialize, Serialize};

use crate::a2c::{A2c, AgentError, AgentRng, Restored};
use crate::config::A2cConfig;
use crate::normalizer::ObsNormalizer;
use crate::optim::Optimizer;
use crate::reward_normalizer::RewardNormalizer;

#[derive(Serialize, Deserialize)]
struct NormState {
    mean: Vec<f64>,
    var: Vec<f64>,
    count: f64,
}

pub use epersist_config::a2c::LEARNER_KIND;

/// The tensor holding gSDE's exploration matrices, `[envs, latent, actions]`.
pub const SDE_EXPLORATION: &str = "sde.exploration";

#[derive(Serialize, Deserialize)]
struct AgentState {
    /// Format 2 kept the configuration here; format 3 in the metadata's `learner`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    config: Option<A2cConfig>,
    optimizer_steps: u64,
    /// The generator as JSON text: its 128-bit state does not fit a JSON value tree.
    rng: String,
    /// Per-environment sampling generators, each as JSON text.
    #[serde(default)]
    env_rngs: Vec<String>,
    normalizer: Option<NormState>,
    recent_returns: Vec<f64>,
}

fn bad(msg: impl Into<String>) -> AgentError {
    AgentError::Unsupported(msg.into())
}

/// The learner's resume state in `ck` (`state.agent`).
fn agent_state(ck: &Checkpoint) -> Result<AgentState, AgentError> {
    serde_json::from_value(ck.meta.state["agent"].clone()).map_err(|e| {
        bad(format!(
            "checkpoint has no usable agent state (is it a training checkpoint?): {e}"
        ))
    })
}

impl A2c {
    /// The learner as a checkpoint. `env_name` and `max_episode_return` describe the environment;
    /// `config` is the resolved training configuration; `trainer_state` is kept under `state.trainer`.
    pub fn to_checkpoint(
        &self,
        env_name: &str,
        max_episode_return: Option<f32>,
        config: serde_json::Value,
        trainer_state: serde_json::Value,
    ) -> Checkpoint {
        let learner = LearnerSpec {
            kind: LEARNER_KIND.into(),
            config: serde_json::to_value(self.config())
                .expect("the A2C configuration is plain JSON data"),
        };
        self.to_checkpoint_as(learner, env_name, max_episode_return, config, trainer_state)
    }

    /// [`A2c::to_checkpoint`] recording `learner` as the learner (PPO's checkpoints hold this
    /// state under their own kind and configuration).
    pub(crate) fn to_checkpoint_as(
        &self,
        learner: LearnerSpec,
        env_name: &str,
        max_episode_return: Option<f32>,
        config: serde_json::Value,
        trainer_state: serde_json::Value,
    ) -> Checkpoint {
        let mut tensors = BTreeMap::new();
        let store = self.params();
        for slot in &store.slots {
            tensors.insert(
                slot.name.clone(),
                Tensor {
                    shape: slot.shape.clone(),
                    data: store.values[slot.range()].to_vec(),
                },
            );
        }
        let (s1, s2) = self.optimizer().state();
        tensors.insert(
            "optim.s1".into(),
            Tensor {
                shape: vec![s1.len()],
                data: s1.to_vec(),
            },
        );
        if !s2.is_empty() {
            tensors.insert(
                "optim.s2".into(),
                Tensor {
                    shape: vec![s2.len()],
                    data: s2.to_vec(),
                },
            );
        }
        if !self.sde_exploration.is_empty() {
            let [latent, _] = crate::a2c::sde_shape(self.config(), self.action().actor_outputs());
            tensors.insert(
                SDE_EXPLORATION.into(),
                Tensor {
                    shape: vec![self.n_envs(), latent, self.action().actor_outputs()],
                    data: self.sde_exploration.clone(),
                },
            );
        }
        let norm = self.normalizer();
        if let Some(n) = norm {
            let f = |v: &[f64]| v.iter().map(|x| *x as f32).collect::<Vec<_>>();
            tensors.insert(
                "obs_norm.mean".into(),
                Tensor {
                    shape: vec![n.mean().len()],
                    data: f(n.mean()),
                },
            );
            tensors.insert(
                "obs_norm.var".into(),
                Tensor {
                    shape: vec![n.var().len()],
                    data: f(n.var()),
                },
            );
        }
        let agent = AgentState {
            config: None,
            optimizer_steps: self.optimizer().steps(),
            rng: serde_json::to_string(self.rng()).unwrap_or_default(),
            env_rngs: self
                .env_rngs()
                .iter()
                .map(|r| serde_json::to_string(r).unwrap_or_default())
                .collect(),
            normalizer: norm.map(|n| NormState {
                mean: n.mean().to_vec(),
                var: n.var().to_vec(),
                count: n.count(),
            }),
            recent_returns: self.recent_returns(),
        };
        let meta = CheckpointMeta {
            format_version: FORMAT_VERSION,
            env: EnvSpec {
                name: env_name.to_string(),
                obs_dim: self.obs_dim(),
                action: self.action().clone(),
                max_episode_return,
            },
            network: NetworkSpec {
                actor_hidden: self.config().hidden.clone(),
                critic_hidden: self.config().critic_widths().to_vec(),
                activation: self.config().activation,
            },
            learner: Some(learner),
            planned_steps: Some(self.planned_steps),
            reward_norm: self.reward_normalizer().map(|n| RewardNormSpec {
                gamma: n.gamma(),
                clip: n.clip(),
                epsilon: n.epsilon(),
                mean: n.mean(),
                var: n.var(),
                count: n.count(),
            }),
            // The trainer fills in the loop contract of robot environments.
            loop_config: None,
            obs_norm: norm.map(|n| ObsNormSpec {
                clip: n.clip(),
                epsilon: n.epsilon(),
                count: n.count(),
            }),
            steps: self.steps(),
            updates: self.updates(),
            episodes: self.episodes(),
            config,
            state: serde_json::json!({
                "agent": serde_json::to_value(&agent).expect("agent state is plain JSON data"),
                "trainer": trainer_state,
            }),
        };
        Checkpoint { meta, tensors }
    }

    /// A learner restored from a checkpoint, for `n_envs` environments shaped like `env`:
    /// parameters, optimizer state, normaliser, generator and counters all continue.
    pub fn from_checkpoint<E: Env>(
        ck: &Checkpoint,
        env: &E,
        n_envs: usize,
    ) -> Result<Self, AgentError> {
        let state = agent_state(ck)?;
        let config = match (&ck.meta.learner, state.config) {
            (Some(l), _) if l.kind != LEARNER_KIND => {
                return Err(bad(format!(
                    "the checkpoint was written by the `{}` learner, not A2C",
                    l.kind
                )));
            }
            (Some(l), _) => serde_json::from_value::<A2cConfig>(l.config.clone())
                .map_err(|e| bad(format!("the checkpoint's A2C configuration: {e}")))?,
            (None, Some(c)) => c,
            (None, None) => return Err(bad("the checkpoint has no A2C configuration")),
        };
        Self::restore_from(ck, env, n_envs, config)
    }

    /// The learner state of `ck` restored into a fresh learner with `config` (the shared part of
    /// A2C's and PPO's loading).
    pub(crate) fn restore_from<E: Env>(
        ck: &Checkpoint,
        env: &E,
        n_envs: usize,
        config: A2cConfig,
    ) -> Result<Self, AgentError> {
        let state = agent_state(ck)?;
        let rng: AgentRng = serde_json::from_str(&state.rng)
            .map_err(|e| bad(format!("checkpoint's generator state is unreadable: {e}")))?;
        let env_rngs = state
            .env_rngs
            .iter()
            .map(|r| serde_json::from_str::<AgentRng>(r))
            .collect::<Result<Vec<_>, _>>()
            .map_err(|e| {
                bad(format!(
                    "checkpoint's sampling generators are unreadable: {e}"
                ))
            })?;
        let mut agent = A2c::new(config.clone(), env, n_envs, 0)?;
        if agent.obs_dim() != ck.meta.env.obs_dim || *agent.action() != ck.meta.env.action {
            return Err(bad(format!(
                "checkpoint was trained on `{}` with {} observations and action {:?}; this environment has {} and {:?}",
                ck.meta.env.name,
                ck.meta.env.obs_dim,
                ck.meta.env.action,
                agent.obs_dim(),
                agent.action()
            )));
        }
        let mut values = vec![0.0; agent.params().len()];
        for slot in &agent.params().slots {
            let t = ck
                .tensor(&slot.name, &slot.shape)
                .map_err(|e| bad(e.to_string()))?;
            values[slot.range()].copy_from_slice(&t.data);
        }
        let n = values.len();
        let take = |name: &str| {
            ck.tensors
                .get(name)
                .map(|t| t.data.clone())
                .unwrap_or_default()
        };
        let optimizer = Optimizer::from_state(
            config.optimizer.clone(),
            n,
            take("optim.s1"),
            take("optim.s2"),
            state.optimizer_steps,
        )
        .ok_or_else(|| bad("optimizer state does not match the parameters"))?;
        let normalizer = match (config.normalize_obs, state.normalizer) {
            (true, Some(s))
                if s.mean.len() == agent.obs_dim() && s.var.len() == agent.obs_dim() =>
            {
                Some(ObsNormalizer::from_stats(
                    s.mean,
                    s.var,
                    s.count,
                    config.obs_clip,
                    ObsNormalizer::EPSILON,
                ))
            }
            (false, None) => None,
            _ => {
                return Err(bad(
                    "observation normaliser state does not match the configuration",
                ));
            }
        };
        let reward_normalizer = match (config.normalize_reward, &ck.meta.reward_norm) {
            (true, Some(s))
                if s.var.is_finite() && s.var >= 0.0 && s.count.is_finite() && s.count > 0.0 =>
            {
                Some(RewardNormalizer::from_stats(
                    n_envs,
                    config.gamma,
                    config.reward_clip,
                    s.mean,
                    s.var,
                    s.count,
                ))
            }
            (false, None) => None,
            _ => {
                return Err(bad(
                    "reward normaliser state does not match the configuration",
                ));
            }
        };
        // The matrices in effect when the checkpoint was saved; a run resumed with another
        // number of environments draws its own at its first rollout.
        let sde_exploration = match ck.tensors.get(SDE_EXPLORATION) {
            Some(t) if agent.config.use_sde => {
                let [latent, _] =
                    crate::a2c::sde_shape(&agent.config, agent.action.actor_outputs());
                let want = [n_envs, latent, agent.action.actor_outputs()];
                if t.shape.len() != 3 || t.data.len() != t.shape.iter().product::<usize>() {
                    return Err(bad(format!(
                        "`{SDE_EXPLORATION}` holds {} values for shape {:?}",
                        t.data.len(),
                        t.shape
                    )));
                }
                if t.shape[1..] != want[1..] {
                    return Err(bad(format!(
                        "`{SDE_EXPLORATION}` has shape {:?}; this policy's matrices are [{}, {}]",
                        t.shape, want[1], want[2]
                    )));
                }
                if t.data.iter().any(|v| !v.is_finite()) {
                    return Err(bad(format!("`{SDE_EXPLORATION}` holds a non-finite value")));
                }
                if t.shape[0] == n_envs {
                    t.data.clone()
                } else {
                    Vec::new()
                }
            }
            _ => Vec::new(),
        };
        agent.env_name.clone_from(&ck.meta.env.name);
        agent.max_episode_return = ck.meta.env.max_episode_return;
        agent.restore(Restored {
            values,
            optimizer,
            normalizer,
            reward_normalizer,
            rng,
            env_rngs,
            sde_exploration,
            counters: (ck.meta.steps, ck.meta.updates, ck.meta.episodes),
            recent: state.recent_returns,
        });
        if let Some(planned) = ck.meta.planned_steps {
            agent.planned_steps = planned;
        }
        Ok(agent)
    }

    /// Saves the learner to `path` (written atomically: a crash leaves the old file or the new
    /// one), with its A2C configuration as the checkpoint's configuration. [`A2c::load`]
    /// restores it to continue training; `Policy::from_checkpoint`, `epersist eval` and
    /// `epersist export` read its policy.
    ///
    /// ```
    /// use epersist_agent::{a2c::A2c, config::A2cConfig};
    /// use epersist_env::CartPole;
    ///
    /// let path = std::env::temp_dir().join(format!("a2c-save-doc-{}.safetensors", std::process::id()));
    /// let agent = A2c::new(A2cConfig::default(), &CartPole::new(), 4, 1).unwrap();
    /// agent.save(&path).unwrap();
    /// let back = A2c::load(&path, &CartPole::new(), 4).unwrap();
    /// assert_eq!(back.params().values, agent.params().values);
    /// # std::fs::remove_file(&path).unwrap();
    /// ```
    pub fn save(&self, path: &std::path::Path) -> Result<(), AgentError> {
        self.save_with_state(path, serde_json::Value::Null)
    }

    /// [`A2c::save`] with the loop's resume state kept under `state.trainer` (what
    /// [`crate::callbacks::ResumePoint::of`] reads back).
    pub fn save_with_state(
        &self,
        path: &std::path::Path,
        loop_state: serde_json::Value,
    ) -> Result<(), AgentError> {
        let config = serde_json::to_value(self.config())
            .map_err(|e| bad(format!("the configuration does not serialise: {e}")))?;
        self.to_checkpoint(&self.env_name, self.max_episode_return, config, loop_state)
            .save(path)?;
        Ok(())
    }

    /// A learner loaded from the checkpoint at `path`, for `n_envs` environments shaped like
    /// `env` ([`A2c::from_checkpoint`]).
    pub fn load<E: Env>(
        path: &std::path::Path,
        env: &E,
        n_envs: usize,
    ) -> Result<Self, AgentError> {
        let ck = Checkpoint::load(path)?;
        Self::from_checkpoint(&ck, env, n_envs)
    }
}
