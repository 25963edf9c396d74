//! Gymnasium's wrappers by their names: each wraps an [`crate::Env`] and is one itself, so they
//! stack (`TimeLimit::new(RecordEpisodeStatistics::new(env), 500)`) and go into a
//! [`crate::VecEnv`] like any environment.

mod clip_action;
mod record_episode_statistics;
mod rescale_action;
mod time_limit;

pub use clip_action::ClipAction;
pub use record_episode_statistics::{EpisodeStatistics, RecordEpisodeStatistics};
pub use rescale_action::RescaleAction;
pub use time_limit::TimeLimit;

/// The `Env` methods every wrapper here hands to the environment it wraps: none of them
/// changes the name, the largest return, the travel or a step's cost.
macro_rules! forward_env_info {
    () => {
        fn max_episode_return(&self) -> Option<f32> {
            self.env.max_episode_return()
        }
        fn name(&self) -> &str {
            self.env.name()
        }
        fn position(&self) -> Option<f32> {
            self.env.position()
        }
        fn step_cost_hint_ns(&self) -> u32 {
            self.env.step_cost_hint_ns()
        }
    };
}
pub(crate) use forward_env_info;
