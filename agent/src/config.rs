//! The A2C settings: defined, with the rest of the configuration, in the Burn-free
//! `epersist-config` crate, so that what reads a configuration need not link Burn.

pub use epersist_config::a2c::{A2cConfig, ConfigError, LrSchedule};
