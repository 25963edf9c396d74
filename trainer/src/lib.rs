//! The `epersist` command line's library half: everything `main` dispatches to.

pub mod analysis;
pub mod capture;
pub mod checkpoint;
pub mod cli;
pub mod cmd;
pub mod config;
pub mod control;
pub mod envs;
pub mod episode_table;
pub mod episodes;
pub mod lqr;
pub mod metrics;
pub mod plot;
pub mod ranges;
pub mod run_lock;
pub mod shortfall;
pub mod significance;
pub mod sim_robot;
pub mod sysid;
pub mod training;
