//! Evaluation of controllers on the built-in environments: the environments by name and the
//! scenarios episodes start from, episodes run in parallel through the one episode loop
//! (`epersist_agent::evaluation::run_episode`), the robot's metrics and the path scenarios', the significance of a
//! difference between controllers, the shortfall of a training run, and the per-episode table
//! `eval` writes and `compare` reads.

pub mod envs;
pub mod episode_table;
pub mod episodes;
pub mod metrics;
pub mod paths;
pub mod shortfall;
pub mod significance;
