//! The one place a configured environment name becomes an environment type.

use epersist_env::{CartPole, Env, RobotEnvConfig, TwsbrEnv, WheeledEnv};

use crate::config::EnvName;

/// Work that runs on whichever environment a configuration names, built by `make`.
pub trait WithEnv {
    /// What the work produces.
    type Output;
    /// Runs the work on environments from `make`.
    fn run<E: Env + Clone, F: Fn() -> E + Sync>(self, make: F) -> anyhow::Result<Self::Output>;
}

/// Builds the environment `env` (robot envs from `sim`, checked) and runs `work` on it.
pub fn with_env<W: WithEnv>(
    env: EnvName,
    sim: &RobotEnvConfig,
    work: W,
) -> anyhow::Result<W::Output> {
    match env {
        EnvName::Cartpole => work.run(CartPole::new),
        EnvName::Twsbr => {
            let proto = TwsbrEnv::new(sim.clone())?;
            work.run(|| proto.clone())
        }
        EnvName::Wheeled => {
            let proto = WheeledEnv::new_wheeled(sim.clone())?;
            work.run(|| proto.clone())
        }
    }
}
