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

/// The `Env` methods a wrapper that changes neither the spaces' meaning nor the episode's end
/// hands to the environment it wraps.
macro_rules! forward_env_info {
    () => {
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
