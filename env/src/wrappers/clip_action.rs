//! Gymnasium's `ClipAction`: continuous actions are clipped to the action space's bounds.

use super::forward_env_info;
use crate::env::{Env, Step};
use crate::error::EnvError;
use crate::space::{BoxSpace, Space};

/// Clips every continuous action into the wrapped environment's `Box` bounds before the step,
/// so a Gaussian policy's out-of-range samples act as the nearest bound. A NaN stays NaN, for
/// the environment to refuse.
///
/// ```
/// use epersist_env::wrappers::ClipAction;
/// use epersist_env::{CartPole, Env};
///
/// // CartPole's actions are discrete: there is nothing to clip.
/// assert!(ClipAction::new(CartPole::new()).is_err());
/// ```
#[derive(Debug, Clone)]
pub struct ClipAction<E> {
    env: E,
    low: Vec<f32>,
    high: Vec<f32>,
    clipped: Vec<f32>,
}

impl<E: Env> ClipAction<E> {
    /// Wraps `env`, whose action space must be continuous (`Box`).
    pub fn new(env: E) -> Result<Self, EnvError> {
        let Space::Box(b) = env.action_space() else {
            return Err(EnvError::custom(
                "ClipAction needs a continuous (Box) action space; this environment's is discrete",
            ));
        };
        let (low, high) = (b.low().to_vec(), b.high().to_vec());
        Ok(Self {
            clipped: vec![0.0; low.len()],
            env,
            low,
            high,
        })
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

impl<E: Env> Env for ClipAction<E> {
    fn observation_space(&self) -> &BoxSpace {
        self.env.observation_space()
    }
    fn action_space(&self) -> &Space {
        self.env.action_space()
    }
    fn reset(&mut self, seed: Option<u64>, obs: &mut [f32]) -> Result<(), EnvError> {
        self.env.reset(seed, obs)
    }
    fn step(&mut self, action: &[f32], obs: &mut [f32]) -> Result<Step, EnvError> {
        if action.len() != self.clipped.len() {
            return Err(EnvError::ActionShape {
                expected: self.clipped.len(),
                got: action.len(),
            });
        }
        for (c, ((a, lo), hi)) in self
            .clipped
            .iter_mut()
            .zip(action.iter().zip(&self.low).zip(&self.high))
        {
            *c = if a.is_nan() { *a } else { a.clamp(*lo, *hi) };
        }
        self.env.step(&self.clipped, obs)
    }
    forward_env_info!();
}
