//! The `epersist` command line's library half: its arguments and one module per command, on
//! the crates that hold the work (configuration, the recipe, evaluation, control, sysid).

pub mod cli;
pub mod cmd;
pub mod outputs;
pub mod plot;
