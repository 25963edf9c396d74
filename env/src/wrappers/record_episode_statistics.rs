//! Gymnasium's `RecordEpisodeStatistics`: each finished episode's return, length and time.

use std::collections::VecDeque;
use std::time::Instant;

use super::forward_env_info;
use crate::env::{Env, Step};
use crate::error::EnvError;
use crate::space::{BoxSpace, Space};

/// One finished episode, as Gymnasium's `info["episode"]` gives it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EpisodeStatistics {
    /// The sum of rewards (`r`).
    pub ret: f64,
    /// Steps (`l`).
    pub len: u32,
    /// Seconds from the reset to the last step (`t`).
    pub seconds: f64,
}

/// Keeps the statistics of the wrapped environment's episodes: the last finished one, and the
/// returns and lengths of the most recent `buffer_length` (Gymnasium's `return_queue` and
/// `length_queue`, 100 by default).
///
/// ```
/// use epersist_env::wrappers::RecordEpisodeStatistics;
/// use epersist_env::{CartPole, Env};
///
/// let mut env = RecordEpisodeStatistics::new(CartPole::new());
/// let mut obs = [0.0; 4];
/// env.reset(Some(0), &mut obs).unwrap();
/// while !env.step(&[1.0], &mut obs).unwrap().done() {}
/// let ep = env.last_episode().unwrap();
/// assert_eq!(ep.ret, f64::from(ep.len)); // CartPole pays 1 a step
/// assert_eq!(env.return_queue().len(), 1);
/// ```
#[derive(Debug, Clone)]
pub struct RecordEpisodeStatistics<E> {
    env: E,
    ret: f64,
    len: u32,
    started: Option<Instant>,
    last: Option<EpisodeStatistics>,
    returns: VecDeque<f64>,
    lengths: VecDeque<u32>,
    buffer_length: usize,
}

impl<E: Env> RecordEpisodeStatistics<E> {
    /// Gymnasium's default queue length.
    pub const DEFAULT_BUFFER_LENGTH: usize = 100;

    /// Wraps `env`, keeping the last [`Self::DEFAULT_BUFFER_LENGTH`] episodes.
    pub fn new(env: E) -> Self {
        Self::with_buffer_length(env, Self::DEFAULT_BUFFER_LENGTH)
    }

    /// Wraps `env`, keeping the last `buffer_length` episodes' returns and lengths.
    pub fn with_buffer_length(env: E, buffer_length: usize) -> Self {
        Self {
            env,
            ret: 0.0,
            len: 0,
            started: None,
            last: None,
            returns: VecDeque::with_capacity(buffer_length),
            lengths: VecDeque::with_capacity(buffer_length),
            buffer_length,
        }
    }

    /// The episode that finished last, if one has.
    pub fn last_episode(&self) -> Option<EpisodeStatistics> {
        self.last
    }

    /// The returns of the most recent episodes, oldest first.
    pub fn return_queue(&self) -> &VecDeque<f64> {
        &self.returns
    }

    /// The lengths of the most recent episodes, oldest first.
    pub fn length_queue(&self) -> &VecDeque<u32> {
        &self.lengths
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

impl<E: Env> Env for RecordEpisodeStatistics<E> {
    fn observation_space(&self) -> &BoxSpace {
        self.env.observation_space()
    }
    fn action_space(&self) -> &Space {
        self.env.action_space()
    }
    fn reset(&mut self, seed: Option<u64>, obs: &mut [f32]) -> Result<(), EnvError> {
        self.env.reset(seed, obs)?;
        self.ret = 0.0;
        self.len = 0;
        self.started = Some(Instant::now());
        Ok(())
    }
    fn step(&mut self, action: &[f32], obs: &mut [f32]) -> Result<Step, EnvError> {
        let s = self.env.step(action, obs)?;
        self.ret += f64::from(s.reward);
        self.len += 1;
        if s.done() {
            let ep = EpisodeStatistics {
                ret: self.ret,
                len: self.len,
                seconds: self.started.map_or(0.0, |t| t.elapsed().as_secs_f64()),
            };
            self.last = Some(ep);
            if self.buffer_length > 0 {
                if self.returns.len() == self.buffer_length {
                    self.returns.pop_front();
                    self.lengths.pop_front();
                }
                self.returns.push_back(ep.ret);
                self.lengths.push_back(ep.len);
            }
        }
        Ok(s)
    }
    forward_env_info!();
}
