//! Epersist's configuration, free of Burn: the A2C learner's settings, the training run's
//! (`TrainConfig`: environment, budget, evaluation, learner, simulator), how a file and `--set`
//! resolve into one, the one validation table every numeric setting is checked against, and
//! the upgrade of older checkpoints (their configurations migrated) to the current format.
//! Everything that reads a configuration or a checkpoint's (the live simulator, the exporter)
//! depends on this crate, not on the learner.

/// The one validation table (the `epersist-ranges` crate, below every configuration).
pub use epersist_ranges as ranges;

pub mod a2c;
pub mod optimizer;
pub mod ppo;
pub mod train;
pub mod upgrade;

pub use a2c::{A2cConfig, LrSchedule};
pub use optimizer::OptimizerConfig;
pub use ppo::PpoConfig;
pub use train::{AgentConfig, Algo, ConfigError, EnvName, EvalConfig, TrainConfig};
