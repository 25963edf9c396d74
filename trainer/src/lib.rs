//! The `epersist` command line's library half: everything `main` dispatches to.

/// The one validation table (the `epersist-config` crate's).
pub use epersist_config::ranges;
/// The training configuration (the `epersist-config` crate's `train`).
pub use epersist_config::train as config;
/// The simulated board (the `epersist-sim-board` crate).
pub use epersist_sim_board as sim_robot;

pub mod analysis;
pub mod capture;
pub mod checkpoint;
pub mod cli;
pub mod cmd;
pub mod control;
pub mod envs;
pub mod episode_table;
pub mod episodes;
pub mod lqr;
pub mod metrics;
pub mod outputs;
pub mod plot;
pub mod run_lock;
pub mod shortfall;
pub mod significance;
pub mod sysid;
pub mod training;
