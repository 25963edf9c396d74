//! The training configuration: TOML file, `--set key=value` overrides, validation naming the key.

use std::path::{Path, PathBuf};

use crate::a2c::{A2cConfig, LrSchedule};
use crate::ppo::PpoConfig;
use epersist_robot::RobotEnvConfig;
use serde::{Deserialize, Serialize};

/// Environments `train` knows.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum EnvName {
    /// The paper's robot in rapier3d (the default).
    Twsbr,
    /// The wheeled-pendulum reduced model of the same robot.
    Wheeled,
    /// Gymnasium's CartPole-v1 (for validating the learner).
    Cartpole,
    /// Gymnasium's Pendulum-v1 (the standard continuous-control check).
    Pendulum,
}

impl EnvName {
    /// The name as written in configs and checkpoints.
    pub fn as_str(self) -> &'static str {
        match self {
            Self::Twsbr => "twsbr",
            Self::Wheeled => "wheeled",
            Self::Cartpole => "cartpole",
            Self::Pendulum => "pendulum",
        }
    }

    /// Whether it is the robot (twsbr or wheeled): the firmware loop, the robot's metrics and
    /// scenarios, the control score.
    pub fn is_robot(self) -> bool {
        matches!(self, Self::Twsbr | Self::Wheeled)
    }
}

/// The learners `train` runs.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum Algo {
    /// Advantage actor-critic (the default; the paper's learner).
    #[default]
    A2c,
    /// Proximal policy optimisation.
    Ppo,
}

impl Algo {
    /// The name as written in configurations and checkpoints (`learner.kind`).
    pub fn as_str(self) -> &'static str {
        match self {
            Self::A2c => crate::a2c::LEARNER_KIND,
            Self::Ppo => crate::ppo::LEARNER_KIND,
        }
    }

    /// Whether it is A2C, the default (whose configurations do not write `algo`, so they are
    /// the same bytes as before PPO existed).
    pub fn is_a2c(&self) -> bool {
        *self == Self::A2c
    }
}

/// The `[agent]` section: the settings of the learner the configuration's `algo` names.
#[derive(Debug, Clone, PartialEq, Serialize)]
#[serde(untagged)]
pub enum AgentConfig {
    /// A2C's settings.
    A2c(A2cConfig),
    /// PPO's settings.
    Ppo(PpoConfig),
}

impl AgentConfig {
    /// Which learner these settings are for.
    pub fn algo(&self) -> Algo {
        match self {
            Self::A2c(_) => Algo::A2c,
            Self::Ppo(_) => Algo::Ppo,
        }
    }

    /// The settings of the actor-critic machinery both learners share (networks, rollout,
    /// normalisation, exploration): A2C's own, or PPO's [`PpoConfig::actor_critic`].
    pub fn actor_critic(&self) -> A2cConfig {
        match self {
            Self::A2c(c) => c.clone(),
            Self::Ppo(c) => c.actor_critic(),
        }
    }

    /// A2C's settings, if these are A2C's.
    pub fn a2c(&self) -> Option<&A2cConfig> {
        match self {
            Self::A2c(c) => Some(c),
            Self::Ppo(_) => None,
        }
    }

    /// A2C's settings to change, if these are A2C's.
    pub fn a2c_mut(&mut self) -> Option<&mut A2cConfig> {
        match self {
            Self::A2c(c) => Some(c),
            Self::Ppo(_) => None,
        }
    }

    /// PPO's settings, if these are PPO's.
    pub fn ppo(&self) -> Option<&PpoConfig> {
        match self {
            Self::Ppo(c) => Some(c),
            Self::A2c(_) => None,
        }
    }

    /// Checks every value; the error names the key.
    pub fn validate(&self) -> Result<(), crate::a2c::ConfigError> {
        match self {
            Self::A2c(c) => c.validate(),
            Self::Ppo(c) => c.validate(),
        }
    }
}

impl Default for AgentConfig {
    fn default() -> Self {
        Self::A2c(A2cConfig::default())
    }
}

/// Periodic deterministic evaluation on held-out seeds.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct EvalConfig {
    /// Environment steps between evaluations (and `best` checkpoint updates).
    pub interval_steps: u64,
    /// Episodes per evaluation.
    pub episodes: usize,
    /// Episodes of the `track` speed profile added to each evaluation of a robot run (0: none,
    /// and then left out of configurations). Their upright rate and speed error join the control
    /// score that picks `best`: the evaluation's own episodes hold the command at zero, so
    /// without them `best` is blind to speed following.
    #[serde(skip_serializing_if = "is_zero")]
    pub track_episodes: usize,
    /// No evaluation in this share of `steps` (0: from the first interval, and then left out of
    /// configurations): a share, so that a shorter or longer run (whose learning rate decays
    /// over its own length) skips alike. The points before it still restart the environments
    /// and save `latest`, so training and resuming are as with every evaluation; `best` is
    /// chosen among the later ones.
    #[serde(skip_serializing_if = "is_zero_share")]
    pub start_fraction: f64,
    /// Also keeps each evaluation point's checkpoint (those `start_fraction` skips too), as
    /// `eval-<steps>.safetensors` beside `latest` (false: only `best` and `latest`, and then
    /// left out of configurations): for choosing among a run's checkpoints afterwards.
    #[serde(skip_serializing_if = "std::ops::Not::not")]
    pub keep_checkpoints: bool,
}

/// Whether a count is 0 (left out of serialised configurations).
fn is_zero(n: &usize) -> bool {
    *n == 0
}

/// Whether a share is 0 (left out of serialised configurations).
fn is_zero_share(x: &f64) -> bool {
    *x == 0.0
}

impl EvalConfig {
    /// The step count the evaluations start at in a run of `steps` (`start_fraction` of it).
    pub fn start_steps(&self, steps: u64) -> u64 {
        (self.start_fraction * steps as f64) as u64
    }
}

impl Default for EvalConfig {
    fn default() -> Self {
        Self {
            interval_steps: 25_000,
            episodes: 10,
            track_episodes: 0,
            start_fraction: 0.0,
            keep_checkpoints: false,
        }
    }
}

/// Everything `epersist train` runs with. Written with `algo` (the learner, left out for
/// A2C) before `[agent]`, its settings.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(try_from = "TrainConfigDoc")]
pub struct TrainConfig {
    /// Environment to train on.
    pub env: EnvName,
    /// Seed of environments (`seed + i`) and agent; evaluation uses `EVAL_SEED_OFFSET + seed·10000 + i`.
    pub seed: u64,
    /// Environment-step budget.
    pub steps: u64,
    /// Environments stepped in parallel.
    pub envs: usize,
    /// Stop once the mean return of the last 20 training episodes reaches this.
    pub target_return: Option<f64>,
    /// Evaluation settings.
    pub eval: EvalConfig,
    /// The learner and its hyper-parameters (A2C's or PPO's).
    pub agent: AgentConfig,
    /// The robot simulation (`twsbr` and `wheeled`; ignored by `cartpole`).
    pub sim: RobotEnvConfig,
}

impl Serialize for TrainConfig {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        // The order and omissions of the struct before PPO, so an A2C configuration is the
        // same bytes.
        #[derive(Serialize)]
        struct Written<'a> {
            env: EnvName,
            seed: u64,
            steps: u64,
            envs: usize,
            #[serde(skip_serializing_if = "Option::is_none")]
            target_return: Option<f64>,
            #[serde(skip_serializing_if = "Algo::is_a2c")]
            algo: Algo,
            eval: &'a EvalConfig,
            agent: &'a AgentConfig,
            sim: &'a RobotEnvConfig,
        }
        Written {
            env: self.env,
            seed: self.seed,
            steps: self.steps,
            envs: self.envs,
            target_return: self.target_return,
            algo: self.agent.algo(),
            eval: &self.eval,
            agent: &self.agent,
            sim: &self.sim,
        }
        .serialize(s)
    }
}

/// A [`TrainConfig`] as written, its `[agent]` section read once `algo` says whose it is.
#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct TrainConfigDoc {
    env: EnvName,
    seed: u64,
    steps: u64,
    envs: usize,
    #[serde(default)]
    target_return: Option<f64>,
    #[serde(default)]
    algo: Algo,
    #[serde(default)]
    eval: EvalConfig,
    // A TOML value holds what TOML can write (NaN included, which the validation then names);
    // a checkpoint's JSON configuration reads into it as well, as long as no learner setting is
    // written as null or as an integer above i64::MAX (an `Option` setting must skip `None`).
    #[serde(default)]
    agent: Option<toml::Value>,
    #[serde(default)]
    sim: RobotEnvConfig,
}

impl TryFrom<TrainConfigDoc> for TrainConfig {
    type Error = String;
    fn try_from(d: TrainConfigDoc) -> Result<Self, String> {
        let why =
            |e: toml::de::Error| format!("agent ({} settings): {}", d.algo.as_str(), e.message());
        let agent = match (d.algo, d.agent.clone()) {
            (Algo::A2c, None) => AgentConfig::A2c(A2cConfig::default()),
            (Algo::Ppo, None) => AgentConfig::Ppo(PpoConfig::default()),
            (Algo::A2c, Some(v)) => AgentConfig::A2c(v.try_into().map_err(why)?),
            (Algo::Ppo, Some(v)) => AgentConfig::Ppo(v.try_into().map_err(why)?),
        };
        Ok(Self {
            env: d.env,
            seed: d.seed,
            steps: d.steps,
            envs: d.envs,
            target_return: d.target_return,
            eval: d.eval,
            agent,
            sim: d.sim,
        })
    }
}

/// Evaluation seeds start here (plus `seed·10000 + i`), disjoint from training seeds `seed + i`.
pub const EVAL_SEED_OFFSET: u64 = 1_000_000;

impl TrainConfig {
    /// The defaults for `env`: for CartPole the RL-zoo A2C settings (8 envs, n_steps 5, RMSprop,
    /// lr 7e-4, γ 0.99, λ 1.0, ent_coef 0), 5e5 steps.
    pub fn defaults_for(env: EnvName) -> Self {
        match env {
            EnvName::Cartpole => Self {
                env,
                seed: 0,
                steps: 500_000,
                envs: 8,
                target_return: None,
                eval: EvalConfig::default(),
                agent: AgentConfig::A2c(A2cConfig::default()),
                sim: RobotEnvConfig::default(),
            },
            // rl-zoo's A2C recipe for Pendulum-v1 (`hyperparams/a2c.yml`): 8 envs, n_steps 8, γ 0.99, λ 0.9,
            // ent_coef 0, vf_coef 0.4, max_grad_norm 0.5, lr linear from 7e-4, RMSprop,
            // observation and reward normalisation, gSDE with log_std_init −2, no orthogonal
            // init, 1e6 steps.
            EnvName::Pendulum => Self {
                env,
                seed: 0,
                steps: 1_000_000,
                envs: 8,
                target_return: None,
                eval: EvalConfig::default(),
                agent: AgentConfig::A2c(A2cConfig {
                    n_steps: 8,
                    gamma: 0.99,
                    gae_lambda: 0.9,
                    ent_coef: 0.0,
                    vf_coef: 0.4,
                    max_grad_norm: 0.5,
                    learning_rate: 7e-4,
                    lr_schedule: LrSchedule::Linear,
                    normalize_obs: true,
                    normalize_reward: true,
                    use_sde: true,
                    log_std_init: -2.0,
                    ortho_init: false,
                    ..A2cConfig::default()
                }),
                sim: RobotEnvConfig::default(),
            },
            EnvName::Twsbr | EnvName::Wheeled => Self::robot_defaults(env),
        }
    }

    /// The robot's training defaults: IMU noise and domain randomisation on, observation
    /// normalisation, and the settings chosen by the measurements in the guide and docs/results.
    fn robot_defaults(env: EnvName) -> Self {
        let mut sim = RobotEnvConfig::default();
        sim.randomize.enabled = true;
        // No two motors match: ±5 %, which turned the robot 4–38° in 30 s without the loop's
        // yaw-rate hold (docs/results/2026-12-24-heading-drift.md).
        sim.randomize.motor_mismatch = 0.05;
        sim.commands.enabled = true;
        // The smooth controller's recipe (docs/results/2026-12-24-smooth-candidate.md): the loop
        // rests a motor rather than reverse it for |u| < 0.15, a quarter of the dead-zone jump
        // every reversal costs; pushes up to 0.25 N·s at 0.25 Hz, and the pitch rate weighed
        // twice, keep the calmer policy firm when pushed.
        sim.reversal_band = 0.15;
        sim.randomize.push_rate_hz = 0.25;
        sim.randomize.push_impulse = 0.25;
        sim.reward.rate = 0.2;
        // Speed errors weighed 1.5 times, and a small cost on each reversal: with `best` chosen
        // by the track episodes too, the policy follows the link's speed steps as closely as the
        // reference before the band (docs/results/2026-12-24-smooth-candidate.md, "The recipe
        // shipped").
        sim.reward.speed = 0.3;
        sim.reward.reversal = 0.03;
        Self {
            env,
            seed: 0,
            steps: 600_000,
            envs: 24,
            target_return: None,
            // Evaluations twice as often: checkpoints 50k steps apart differ by up to a third of
            // the heavy body's episodes, so `best` needs the closer choice.
            // Ten `track` episodes per evaluation, so that `best` follows speed commands
            // (docs/results/2026-12-24-smooth-candidate.md, "best does not see speed following").
            // No evaluation in the first 30 % (180k steps): training seeds 0–4 found their best
            // at 225k–450k, and the seven points before took a sixth of the run's time (same
            // results doc, "Evaluations after the first 30 %").
            eval: EvalConfig {
                interval_steps: 25_000,
                episodes: 50,
                track_episodes: 10,
                start_fraction: 0.3,
                keep_checkpoints: false,
            },
            agent: AgentConfig::A2c(A2cConfig {
                n_steps: 8,
                // A 0.5 s horizon: the banded loop's policy overshot less with it.
                gamma: 0.98,
                gae_lambda: 0.92,
                max_grad_norm: 1.0,
                ent_coef: 0.0,
                learning_rate: 1.3e-3,
                lr_schedule: LrSchedule::Linear,
                normalize_obs: true,
                log_std_init: -0.5,
                // An actor that fits the chip's budget (1,280 MACs on 7 inputs) with a critic
                // that never ships (docs/results/2026-12-24-pid-vs-rl.md, "A network for the chip's budget").
                hidden: vec![32, 32],
                critic_hidden: vec![64, 64],
                ..A2cConfig::default()
            }),
            sim,
        }
    }

    /// The defaults for `env` and the learner `algo`: A2C's are [`TrainConfig::defaults_for`];
    /// PPO's are rl-zoo's recipes (`hyperparams/ppo.yml`) for CartPole and Pendulum, and for the
    /// robot the recipe the guide's measurements chose, on the same robot, budget and networks
    /// as A2C's.
    pub fn defaults_for_algo(env: EnvName, algo: Algo) -> Self {
        let a2c = Self::defaults_for(env);
        let agent = match (algo, env) {
            (Algo::A2c, _) => return a2c,
            // CartPole-v1: 8 envs, n_steps 32, batch 256, λ 0.8, γ 0.98, 20 epochs, learning
            // rate and clip linear from 1e-3 and 0.2, ent_coef 0, 1e5 steps.
            (Algo::Ppo, EnvName::Cartpole) => PpoConfig {
                n_steps: 32,
                batch_size: 256,
                gae_lambda: 0.8,
                gamma: 0.98,
                n_epochs: 20,
                learning_rate: 1e-3,
                lr_schedule: LrSchedule::Linear,
                clip_range: 0.2,
                clip_schedule: LrSchedule::Linear,
                ..PpoConfig::default()
            },
            // Pendulum-v1: 4 envs, n_steps 1024, λ 0.95, γ 0.9, 10 epochs, 1e-3, clip 0.2,
            // gSDE resampled every 4 steps, 1e5 steps.
            (Algo::Ppo, EnvName::Pendulum) => PpoConfig {
                n_steps: 1024,
                gae_lambda: 0.95,
                gamma: 0.9,
                n_epochs: 10,
                learning_rate: 1e-3,
                clip_range: 0.2,
                use_sde: true,
                sde_sample_freq: 4,
                ..PpoConfig::default()
            },
            (Algo::Ppo, EnvName::Twsbr | EnvName::Wheeled) => {
                let shared = a2c.agent.actor_critic();
                PpoConfig {
                    n_steps: 128,
                    batch_size: 256,
                    n_epochs: 10,
                    // PPO's robot recipe as measured (docs/results/2026-12-24-ppo.md), before the
                    // A2C defaults took the smooth controller's shorter horizon.
                    gamma: 0.99,
                    gae_lambda: 0.95,
                    learning_rate: 3e-4,
                    lr_schedule: LrSchedule::Linear,
                    normalize_obs: shared.normalize_obs,
                    log_std_init: shared.log_std_init,
                    hidden: shared.hidden,
                    critic_hidden: shared.critic_hidden,
                    ..PpoConfig::default()
                }
            }
        };
        let (steps, envs) = match env {
            EnvName::Cartpole => (100_000, 8),
            EnvName::Pendulum => (100_000, 4),
            // 16 environments, as PPO's robot recipe was measured.
            EnvName::Twsbr | EnvName::Wheeled => (a2c.steps, 16),
        };
        Self {
            steps,
            envs,
            agent: AgentConfig::Ppo(agent),
            // PPO's robot recipe was measured evaluating from the first interval.
            eval: EvalConfig {
                start_fraction: 0.0,
                ..a2c.eval
            },
            ..a2c
        }
    }

    /// Checks every value against the validation table ([`crate::ranges`]), then the rules
    /// that relate values; the error names the key.
    pub fn validate(&self) -> Result<(), ConfigError> {
        let doc = serde_json::to_value(self).map_err(|e| ConfigError::Parse {
            origin: "configuration".into(),
            message: e.to_string(),
        })?;
        crate::ranges::check(&doc)?;
        let bad = |key: &str, reason: &str| {
            Err(ConfigError::Invalid {
                key: key.into(),
                reason: reason.into(),
            })
        };
        if self.steps == 0 {
            return bad("steps", "must be at least 1");
        }
        if self.envs == 0 || self.envs > 65_536 {
            return bad("envs", "must be in 1..=65536");
        }
        if self.target_return.is_some_and(|r| !r.is_finite()) {
            return bad("target_return", "must be a finite number");
        }
        if self.eval.interval_steps == 0 {
            return bad("eval.interval_steps", "must be at least 1");
        }
        if self.eval.episodes == 0 {
            return bad("eval.episodes", "must be at least 1");
        }
        if self.eval.track_episodes > 0 && !self.env.is_robot() {
            return bad(
                "eval.track_episodes",
                "only the robot environments follow speed commands; leave it at 0",
            );
        }
        let shared = self.agent.actor_critic();
        if shared.use_sde && self.env == EnvName::Cartpole {
            return bad(
                "agent.use_sde",
                "gSDE needs continuous actions; cartpole's are discrete",
            );
        }
        let rollout = shared.n_steps as u64 * self.envs as u64;
        if rollout > 1 << 20 {
            return bad(
                "agent.n_steps",
                "times envs must be at most 1,048,576 environment steps per rollout",
            );
        }
        if rollout > self.steps {
            return Err(ConfigError::Invalid {
                key: "steps".into(),
                reason: format!(
                    "must be at least one rollout (agent.n_steps {} x envs {} = {rollout})",
                    shared.n_steps, self.envs
                ),
            });
        }
        if let AgentConfig::Ppo(ppo) = &self.agent
            && ppo.batch_size as u64 > rollout
        {
            return Err(ConfigError::Invalid {
                key: "agent.batch_size".into(),
                reason: format!(
                    "must be at most one rollout (agent.n_steps {} x envs {} = {rollout} rows)",
                    shared.n_steps, self.envs
                ),
            });
        }
        if shared.hidden.is_empty() || shared.hidden.len() > 8 {
            return bad("agent.hidden", "must have 1 to 8 layers");
        }
        if shared.critic_widths().is_empty() || shared.critic_widths().len() > 8 {
            return bad("agent.critic_hidden", "must have 1 to 8 layers");
        }
        self.agent.validate().map_err(|e| ConfigError::Invalid {
            key: e.key,
            reason: e.reason,
        })?;
        self.sim.validate().map_err(|e| ConfigError::Invalid {
            key: e.key,
            reason: e.reason,
        })
    }

    /// The training configuration a checkpoint carries, checked like one given to `train` (a
    /// checkpoint is a file a user can hand us from anywhere).
    pub fn of_checkpoint(
        ck: &epersist_checkpoint::Checkpoint,
        path: &Path,
    ) -> anyhow::Result<Self> {
        use anyhow::Context;
        let cfg: Self = serde_json::from_value(ck.meta.config.clone()).with_context(|| {
            format!(
                "{}: the checkpoint carries no usable training config",
                path.display()
            )
        })?;
        cfg.validate()
            .with_context(|| format!("{}: its training configuration", path.display()))?;
        if ck.meta.env.name != cfg.env.as_str() {
            anyhow::bail!(
                "{}: the checkpoint says it was trained on `{}` but its configuration on `{}`",
                path.display(),
                ck.meta.env.name,
                cfg.env.as_str()
            );
        }
        Ok(cfg)
    }

    /// The configuration as TOML text.
    pub fn to_toml(&self) -> String {
        toml::to_string_pretty(self).unwrap_or_default()
    }
}

/// A configuration that cannot be used; every variant names the key or file.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    /// The config file could not be read.
    #[error("cannot read config file {}", path.display())]
    Read {
        /// The file.
        path: PathBuf,
        /// Why.
        source: std::io::Error,
    },
    /// TOML syntax error, unknown key or wrong type.
    #[error("{origin}: {message}")]
    Parse {
        /// The file, or `--set`.
        origin: String,
        /// The parser's message (it names the key and position).
        message: String,
    },
    /// A `--set` argument that is not `key=value`.
    #[error("--set `{0}`: expected key=value, e.g. --set sim.robot.body_mass=0.15")]
    SetSyntax(String),
    /// A key that no setting has (a typo, or a setting of another version).
    #[error("{origin}: unknown key `{key}`")]
    UnknownKey {
        /// The file, or `--set`.
        origin: String,
        /// The full dotted key.
        key: String,
    },
    /// A value outside the validation table's range.
    #[error(transparent)]
    Range(#[from] crate::ranges::RangeError),
    /// A value out of range.
    #[error("invalid `{key}`: {reason}")]
    Invalid {
        /// The key.
        key: String,
        /// What it must be.
        reason: String,
    },
}

impl ConfigError {
    /// The key a value error is about (out of range or invalid), if it is one.
    pub fn key(&self) -> Option<&str> {
        match self {
            Self::Range(r) => Some(&r.key),
            Self::Invalid { key, .. } => Some(key),
            _ => None,
        }
    }
}

/// Sets `key` (dotted path) in a TOML table to `raw`, read as a TOML value when it parses as
/// one (numbers, booleans, arrays) and as a string otherwise.
fn set_dotted(table: &mut toml::Table, key: &str, raw: &str) -> Result<(), ConfigError> {
    if raw.chars().any(char::is_control) {
        return Err(ConfigError::SetSyntax(format!(
            "{key}=… (a control character in the value)"
        )));
    }
    // TOML spells the special floats in lower case only; `NaN` or `Inf` mean the same.
    let lowered = raw.to_ascii_lowercase();
    let raw = match lowered.trim_start_matches(['+', '-']) {
        "nan" | "inf" => lowered.as_str(),
        _ => raw,
    };
    let value = match format!("v = {raw}").parse::<toml::Table>() {
        Ok(mut t) => t
            .remove("v")
            .unwrap_or_else(|| toml::Value::String(raw.into())),
        Err(_) => toml::Value::String(raw.into()),
    };
    if key.split('.').any(str::is_empty) {
        return Err(ConfigError::SetSyntax(format!("{key}={raw}")));
    }
    insert_dotted(table, key, value)
}

/// Puts `value` at the dotted `key` of `table`, creating the sections on the way.
fn insert_dotted(
    table: &mut toml::Table,
    key: &str,
    value: toml::Value,
) -> Result<(), ConfigError> {
    let parts: Vec<&str> = key.split('.').collect();
    let mut t = table;
    for p in &parts[..parts.len() - 1] {
        let entry = t
            .entry(p.to_string())
            .or_insert_with(|| toml::Value::Table(toml::Table::new()));
        t = match entry {
            toml::Value::Table(inner) => inner,
            _ => {
                return Err(ConfigError::Parse {
                    origin: "--set".into(),
                    message: format!("`{p}` in `{key}` is a value, not a section"),
                });
            }
        };
    }
    t.insert(parts[parts.len() - 1].to_string(), value);
    Ok(())
}

/// Builds the configuration: defaults for the environment, then the file, then `--set`s.
/// `env_override` (from `--env`) picks the defaults and wins over the file's `env`.
pub fn resolve(
    file: Option<&Path>,
    sets: &[String],
    env_override: Option<EnvName>,
    default_env: EnvName,
) -> Result<TrainConfig, ConfigError> {
    match file {
        Some(p) => {
            let text = read_file(p)?;
            resolve_text(
                Some((&text, &p.display().to_string())),
                sets,
                env_override,
                default_env,
            )
        }
        None => resolve_text(None, sets, env_override, default_env),
    }
}

/// A configuration file's text (bounded: a device or a huge file is refused).
fn read_file(path: &Path) -> Result<String, ConfigError> {
    epersist_checkpoint::atomic::read_text(path).map_err(|source| ConfigError::Read {
        path: path.into(),
        source,
    })
}

/// `text` (from `origin`, for errors) as a TOML table.
fn parse_table(text: &str, origin: &str) -> Result<toml::Table, ConfigError> {
    text.parse()
        .map_err(|e: toml::de::Error| ConfigError::Parse {
            origin: origin.to_string(),
            message: e.to_string(),
        })
}

/// [`resolve`] with the file's text given (and its name, for errors).
pub fn resolve_text(
    file: Option<(&str, &str)>,
    sets: &[String],
    env_override: Option<EnvName>,
    default_env: EnvName,
) -> Result<TrainConfig, ConfigError> {
    let (file_table, origin) = match file {
        Some((text, origin)) => (parse_table(text, origin)?, origin.to_string()),
        None => (toml::Table::new(), "--set".to_string()),
    };
    // `--set env=…` chooses the environment like `--env` (it picks that environment's defaults);
    // the two must agree.
    let mut set_env = None;
    for s in sets {
        if let Some((k, v)) = s.split_once('=')
            && k.trim() == "env"
        {
            let name = v.trim().trim_matches('"');
            let e: EnvName =
                toml::Value::String(name.into())
                    .try_into()
                    .map_err(|e: toml::de::Error| ConfigError::Parse {
                        origin: "--set".into(),
                        message: format!("`env`: {e}"),
                    })?;
            if env_override.is_some_and(|o| o != e) {
                return Err(ConfigError::Invalid {
                    key: "env".into(),
                    reason: format!(
                        "--set env={} and --env {} disagree",
                        e.as_str(),
                        env_override.map_or("", |o| o.as_str())
                    ),
                });
            }
            set_env = Some(e);
        }
    }
    let env = match (env_override.or(set_env), file_table.get("env")) {
        (Some(e), _) => e,
        (None, Some(v)) => {
            v.clone()
                .try_into()
                .map_err(|e: toml::de::Error| ConfigError::Parse {
                    origin: origin.clone(),
                    message: format!("`env`: {e}"),
                })?
        }
        (None, None) => default_env,
    };
    // The learner is chosen as the environment is, by `--set algo=…` (what `--algo` gives) or
    // the file's `algo`, and picks its own defaults for `[agent]`.
    let set_algo = sets.iter().rev().find_map(|s| {
        let (k, v) = s.split_once('=')?;
        (k.trim() == "algo").then(|| v.trim().trim_matches('"').to_string())
    });
    let algo = match (set_algo, file_table.get("algo")) {
        (Some(name), _) => parse_algo(toml::Value::String(name), "--set")?,
        (None, Some(v)) => parse_algo(v.clone(), &origin)?,
        (None, None) => Algo::default(),
    };
    let defaults = TrainConfig::defaults_for_algo(env, algo);
    let mut table: toml::Table =
        toml::Table::try_from(&defaults).map_err(|e| ConfigError::Parse {
            origin: "defaults".into(),
            message: e.to_string(),
        })?;
    check_known(&table, &file_table, "", &origin)?;
    // A tagged section whose `kind` changes starts from that kind's own defaults, not the
    // default kind's keys (the Adam optimizer has no `alpha`).
    let set_kind = sets.iter().rev().find_map(|s| {
        let (k, v) = s.split_once('=')?;
        (k.trim() == "agent.optimizer.kind").then(|| v.trim().trim_matches('"').to_string())
    });
    let file_kind = file_table
        .get("agent")
        .and_then(|a| a.get("optimizer"))
        .and_then(|o| o.get("kind"))
        .and_then(|k| k.as_str())
        .map(String::from);
    if let Some(kind) = set_kind.or(file_kind)
        && let Some(opt) = table
            .get_mut("agent")
            .and_then(|a| a.as_table_mut())
            .and_then(|a| a.get_mut("optimizer"))
            .and_then(|o| o.as_table_mut())
        && opt.get("kind").and_then(|k| k.as_str()) != Some(kind.as_str())
    {
        opt.clear();
        opt.insert("kind".into(), toml::Value::String(kind));
    }
    // The defaults with the kind asked for: only that kind can make them fail to load.
    if let Some(reason) = type_error(&table) {
        return Err(ConfigError::Invalid {
            key: "agent.optimizer.kind".into(),
            reason,
        });
    }
    let base = table.clone();
    let file_copy = file_table.clone();
    merge(&mut table, file_table);
    // A value of the wrong type is named by its key: the file's here, a `--set`'s below.
    if let Some(reason) = type_error(&table) {
        return Err(ConfigError::Parse {
            origin: origin.clone(),
            message: match leaf_type_error(&base, &file_copy, "") {
                Some((key, why)) => format!("invalid `{key}`: {why}"),
                None => reason,
            },
        });
    }
    for s in sets {
        let (k, v) = s
            .split_once('=')
            .ok_or_else(|| ConfigError::SetSyntax(s.clone()))?;
        let k = k.trim();
        if k == "env" {
            continue;
        }
        // The Gymnasium environments read nothing of `[sim]`: a robot setting asked for there
        // would be recorded and silently ignored. (Files keep their `[sim]`: every recorded
        // configuration has one.)
        if !env.is_robot() && (k == "sim" || k.starts_with("sim.")) {
            return Err(ConfigError::Invalid {
                key: k.into(),
                reason: format!(
                    "the {} environment simulates no robot: `sim` settings are for twsbr and wheeled",
                    env.as_str()
                ),
            });
        }
        apply_set(&mut table, k, v.trim(), "--set")?;
    }
    table.insert("env".into(), toml::Value::String(env.as_str().into()));
    // Round-trip through text so the parser's messages name the offending key.
    let text = toml::to_string(&table).map_err(|e| ConfigError::Parse {
        origin: origin.clone(),
        message: e.to_string(),
    })?;
    let cfg: TrainConfig = toml::from_str(&text).map_err(|e| ConfigError::Parse {
        origin: format!("{origin} (merged with defaults)"),
        message: e.to_string(),
    })?;
    cfg.validate()?;
    Ok(cfg)
}

/// `algo`'s value (from `origin`) as a learner, or an error naming the key.
fn parse_algo(v: toml::Value, origin: &str) -> Result<Algo, ConfigError> {
    v.try_into()
        .map_err(|e: toml::de::Error| ConfigError::Parse {
            origin: origin.into(),
            message: format!("`algo`: {}", e.message()),
        })
}

/// Keys (dotted) that are valid although the defaults leave them out: an unset option, and a
/// setting not written at its default value (so configurations and checkpoints from before it
/// existed are the same bytes).
const OPTIONAL_KEYS: [&str; 18] = [
    "sim.reversal_band",
    "eval.track_episodes",
    "eval.start_fraction",
    "eval.keep_checkpoints",
    "sim.reward.reversal",
    "sim.reward.smoothness_scale_deg",
    "sim.commands.differential_turn",
    "target_return",
    "sim.randomize.motor_mismatch",
    "algo",
    "agent.clip_range_vf",
    "agent.target_kl",
    "sim.estimator_time_constant_scale",
    "agent.use_sde",
    "agent.sde_sample_freq",
    "agent.full_std",
    "agent.use_expln",
    "agent.learn_features",
];
/// Sections whose keys depend on a `kind` tag; serde checks them.
const TAGGED_SECTIONS: [&str; 1] = ["agent.optimizer"];

/// Refuses any key of `over` that the defaults do not have, naming its full dotted path.
fn check_known(
    defaults: &toml::Table,
    over: &toml::Table,
    prefix: &str,
    origin: &str,
) -> Result<(), ConfigError> {
    for (k, v) in over {
        let key = if prefix.is_empty() {
            k.clone()
        } else {
            format!("{prefix}.{k}")
        };
        match (defaults.get(k), v) {
            (None, _)
                if OPTIONAL_KEYS.contains(&key.as_str()) || (prefix.is_empty() && k == "env") => {}
            (None, _) => {
                return Err(ConfigError::UnknownKey {
                    origin: origin.into(),
                    key,
                });
            }
            (Some(toml::Value::Table(d)), toml::Value::Table(o))
                if !TAGGED_SECTIONS.contains(&key.as_str()) =>
            {
                check_known(d, o, &key, origin)?
            }
            _ => {}
        }
    }
    Ok(())
}

/// Overlays `over` onto `base`, section by section.
fn merge(base: &mut toml::Table, over: toml::Table) {
    for (k, v) in over {
        match (base.get_mut(&k), v) {
            (Some(toml::Value::Table(b)), toml::Value::Table(o)) => merge(b, o),
            (_, v) => {
                base.insert(k, v);
            }
        }
    }
}

/// The keys that describe the simulated robot rather than its controller or its training
/// (`--set` prefixes; `sim.latency_ticks` whole): the robot a robot file holds and what `eval` and
/// `capture --sim` let a `--set` change.
pub const ROBOT_KEYS: [&str; 3] = ["sim.robot.", "sim.imu.", "sim.latency_ticks"];

/// Whether `key` is one of [`ROBOT_KEYS`].
pub fn is_robot_key(key: &str) -> bool {
    ROBOT_KEYS.iter().any(|k| key.starts_with(k))
}

/// What a robot file holds: its robot as `--set` items, and the loop made for it.
#[derive(Debug, Clone, PartialEq)]
pub struct RobotFile {
    /// `[sim] latency_ticks`, `[sim.robot]` and `[sim.imu]` as `key=value` items.
    pub sets: Vec<String>,
    /// `[sim] dead_zone_compensation`, the firmware's compensation `sysid` writes beside the
    /// robot: a loop value, not the robot's.
    pub dead_zone_compensation: Option<f32>,
}

/// The robot file at `path` (`[sim]` `latency_ticks`, `[sim.robot]`, `[sim.imu]`, as
/// `configs/robot.toml` and `sysid` write them, and `sysid`'s `[sim] dead_zone_compensation`),
/// for commands that simulate another robot than the one a controller was made for; any other
/// key is refused, naming it, and every value is checked.
pub fn robot_file(path: &Path) -> Result<RobotFile, ConfigError> {
    let origin = path.display().to_string();
    let t = parse_table(&read_file(path)?, &origin)?;
    let not_robot = |key: String| ConfigError::Invalid {
        key,
        reason: format!(
            "{origin} is used as a robot file: only [sim] latency_ticks and dead_zone_compensation, [sim.robot] and [sim.imu] belong in it"
        ),
    };
    let mut file = RobotFile {
        sets: Vec::new(),
        dead_zone_compensation: None,
    };
    for (k, v) in &t {
        let toml::Value::Table(sim) = v else {
            return Err(not_robot(k.clone()));
        };
        if k != "sim" {
            return Err(not_robot(k.clone()));
        }
        for (k, v) in sim {
            match (k.as_str(), v) {
                ("robot" | "imu", toml::Value::Table(inner)) => {
                    for (key, value) in inner {
                        file.sets.push(format!("sim.{k}.{key}={value}"));
                    }
                }
                ("latency_ticks", value) => file.sets.push(format!("sim.latency_ticks={value}")),
                ("dead_zone_compensation", value) => {
                    let key = "sim.dead_zone_compensation";
                    let checked = apply_sets_from(
                        &TrainConfig::defaults_for(EnvName::Twsbr),
                        &[format!("{key}={value}")],
                        &[key],
                        &origin,
                    )
                    .map_err(|e| match e {
                        ConfigError::Parse { .. } => e,
                        other => ConfigError::Parse {
                            origin: origin.clone(),
                            message: other.to_string(),
                        },
                    })?;
                    file.dead_zone_compensation = Some(checked.sim.dead_zone_compensation);
                }
                ("robot" | "imu", other) => {
                    return Err(ConfigError::Invalid {
                        key: format!("sim.{k}"),
                        reason: format!(
                            "{origin}: must be one table, [sim.{k}]; the file gives {}",
                            if other.is_array() {
                                format!("an array ([[sim.{k}]] or sim.{k} = [...])")
                            } else {
                                format!("the {} {other}", other.type_str())
                            }
                        ),
                    });
                }
                _ => return Err(not_robot(format!("sim.{k}"))),
            }
        }
    }
    // Its keys and types are checked here, so an error names this file; how its values go
    // together is checked on the robot they are put onto.
    checked_sets(
        &TrainConfig::defaults_for(EnvName::Twsbr),
        &file.sets,
        &ROBOT_KEYS,
        &origin,
    )?;
    Ok(file)
}

/// Why `table` does not deserialise as a configuration (a value of the wrong type), if it does
/// not.
fn type_error(table: &toml::Table) -> Option<String> {
    match toml::to_string(table) {
        Ok(text) => toml::from_str::<TrainConfig>(&text)
            .err()
            .map(|e| e.message().to_string()),
        Err(e) => Some(e.to_string()),
    }
}

/// The first leaf of `over` (under `prefix`) that, put alone into `base`, makes it fail to
/// deserialise: its dotted key and why.
fn leaf_type_error(
    base: &toml::Table,
    over: &toml::Table,
    prefix: &str,
) -> Option<(String, String)> {
    for (k, v) in over {
        let key = if prefix.is_empty() {
            k.clone()
        } else {
            format!("{prefix}.{k}")
        };
        if let toml::Value::Table(inner) = v
            && !inner.is_empty()
        {
            if let Some(found) = leaf_type_error(base, inner, &key) {
                return Some(found);
            }
            continue;
        }
        let mut one = toml::Table::new();
        insert_dotted(&mut one, &key, v.clone()).ok()?;
        let mut trial = base.clone();
        merge(&mut trial, one);
        if let Some(reason) = type_error(&trial) {
            return Some((key, reason));
        }
    }
    None
}

/// Refuses `table` if the `--set` of `key` just applied to it gave a value of the wrong type,
/// naming the key rather than a line of the merged document the user never wrote.
fn set_type_check(table: &toml::Table, key: &str) -> Result<(), ConfigError> {
    match type_error(table) {
        Some(reason) => Err(ConfigError::Invalid {
            key: key.into(),
            reason,
        }),
        None => Ok(()),
    }
}

/// `cfg` with `sets` (`key=value`) applied, each key starting with one of `allowed` (e.g.
/// `sim.robot.`); unknown or other keys and values outside the validation table are refused,
/// naming the key.
pub fn apply_sets(
    cfg: &TrainConfig,
    sets: &[String],
    allowed: &[&str],
) -> Result<TrainConfig, ConfigError> {
    apply_sets_from(cfg, sets, allowed, "--set")
}

/// [`apply_sets`] with the items' origin (`--set`, or the file they came from) for errors.
fn apply_sets_from(
    cfg: &TrainConfig,
    sets: &[String],
    allowed: &[&str],
    origin: &str,
) -> Result<TrainConfig, ConfigError> {
    let table = checked_sets(cfg, sets, allowed, origin)?;
    let text = toml::to_string(&table).map_err(|e| ConfigError::Parse {
        origin: origin.into(),
        message: e.to_string(),
    })?;
    let out: TrainConfig = toml::from_str(&text).map_err(|e| ConfigError::Parse {
        origin: origin.into(),
        message: e.to_string(),
    })?;
    out.validate()?;
    Ok(out)
}

/// `cfg` as a table with `sets` applied, each item's key and type checked (errors naming
/// `origin`), the whole not yet validated: what holds for any configuration they go onto.
fn checked_sets(
    cfg: &TrainConfig,
    sets: &[String],
    allowed: &[&str],
    origin: &str,
) -> Result<toml::Table, ConfigError> {
    let mut table: toml::Table = toml::Table::try_from(cfg).map_err(|e| ConfigError::Parse {
        origin: "configuration".into(),
        message: e.to_string(),
    })?;
    for s in sets {
        let (k, v) = s
            .split_once('=')
            .ok_or_else(|| ConfigError::SetSyntax(s.clone()))?;
        let k = k.trim();
        if !allowed.iter().any(|a| k.starts_with(a)) {
            return Err(ConfigError::Invalid {
                key: k.into(),
                reason: format!("only keys under {} can be set here", allowed.join(", ")),
            });
        }
        apply_set(&mut table, k, v.trim(), origin)?;
    }
    Ok(table)
}

/// Puts `key = raw` (from `origin`: `--set`, or a file) into `table`: a key the configuration
/// does not have, or a value of the wrong type, is refused naming the key.
fn apply_set(
    table: &mut toml::Table,
    key: &str,
    raw: &str,
    origin: &str,
) -> Result<(), ConfigError> {
    let mut one = toml::Table::new();
    set_dotted(&mut one, key, raw)?;
    check_known(table, &one, "", origin)?;
    set_dotted(table, key, raw)?;
    set_type_check(table, key).map_err(|e| match origin {
        "--set" => e,
        _ => ConfigError::Parse {
            origin: origin.into(),
            message: e.to_string(),
        },
    })
}
