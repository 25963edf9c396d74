//! Gymnasium's `TimeLimit`: an episode is truncated after a number of steps.

use super::forward_env_info;
use crate::env::{Env, Step};
use crate::error::EnvError;
use crate::space::{BoxSpace, Space};

/// Truncates every episode of the wrapped environment after `max_episode_steps` steps (unless
/// it ended before), as Gymnasium's `TimeLimit`: the step that reaches the limit reports
/// `truncated`, and a learner bootstraps from its observation.
///
/// ```
/// use epersist_env::wrappers::TimeLimit;
/// use epersist_env::{CartPole, Env};
///
/// let mut env = TimeLimit::new(CartPole::new(), 10).unwrap();
/// let mut obs = [0.0; 4];
/// env.reset(Some(0), &mut obs).unwrap();
/// let mut steps = 0;
/// loop {
///     steps += 1;
///     // Alternate pushes keep the pole up for ten steps.
///     let s = env.step(&[(steps % 2) as f32], &mut obs).unwrap();
///     if s.done() {
///         assert!(s.truncated && !s.terminated);
///         break;
///     }
/// }
/// assert_eq!(steps, 10);
/// ```
#[derive(Debug, Clone)]
pub struct TimeLimit<E> {
    env: E,
    max_episode_steps: u32,
    elapsed: u32,
}

impl<E: Env> TimeLimit<E> {
    /// Wraps `env` with a limit of `max_episode_steps` (at least 1) steps an episode.
    pub fn new(env: E, max_episode_steps: u32) -> Result<Self, EnvError> {
        if max_episode_steps == 0 {
            return Err(EnvError::custom(
                "TimeLimit: max_episode_steps must be at least 1",
            ));
        }
        Ok(Self {
            env,
            max_episode_steps,
            elapsed: 0,
        })
    }

    /// The limit, steps.
    pub fn max_episode_steps(&self) -> u32 {
        self.max_episode_steps
    }

    /// Steps taken in the current episode.
    pub fn elapsed_steps(&self) -> u32 {
        self.elapsed
    }

    /// The wrapped environment.
    pub fn inner(&self) -> &E {
        &self.env
    }

    /// The wrapped environment, given back.
    pub fn into_inner(self) -> E {
        self.env
    }
}

impl<E: Env> Env for TimeLimit<E> {
    fn observation_space(&self) -> &BoxSpace {
        self.env.observation_space()
    }
    fn action_space(&self) -> &Space {
        self.env.action_space()
    }
    fn reset(&mut self, seed: Option<u64>, obs: &mut [f32]) -> Result<(), EnvError> {
        self.env.reset(seed, obs)?;
        self.elapsed = 0;
        Ok(())
    }
    fn step(&mut self, action: &[f32], obs: &mut [f32]) -> Result<Step, EnvError> {
        let mut s = self.env.step(action, obs)?;
        self.elapsed += 1;
        if self.elapsed >= self.max_episode_steps {
            s.truncated = true;
        }
        Ok(s)
    }
    forward_env_info!();
}
