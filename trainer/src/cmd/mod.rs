//! One file per `epersist` command, each with its own arguments.

pub mod analyze;
pub mod bench;
pub mod capture;
pub mod compare;
pub mod eval;
pub mod export;
pub mod sysid;
pub mod tradeoff;
pub mod train;
pub mod tune_pid;
pub mod upgrade;

pub use crate::outputs::*;
