//! The `epersist` command line's library half: everything `main` dispatches to.

pub mod bench;
pub mod cli;
