//! The `epersist` command line's library half: everything `main` dispatches to.

pub mod analyze;
pub mod bench;
pub mod checkpoint;
pub mod cli;
pub mod config;
pub mod control;
pub mod envs;
pub mod eval;
pub mod evaluate;
pub mod export_cmd;
pub mod logger;
pub mod lqr;
pub mod metrics;
pub mod plot;
pub mod train;
pub mod tune;
