//! Gymnasium's `RescaleAction`: the agent acts in `[min, max]`, the environment gets its own
//! range.

use super::forward_env_info;
use crate::env::{Env, Step};
use crate::error::EnvError;
use crate::space::{BoxSpace, Space};

/// Presents the wrapped environment's continuous action space as `[min_action, max_action]` in
/// every dimension and maps each action linearly onto the environment's own bounds, clipped to
/// them (Gymnasium's `RescaleAction`): a policy whose outputs live in `[−1, 1]` drives an
/// environment whose torque is `[−2, 2]`.
///
/// ```
/// use epersist_env::wrappers::RescaleAction;
/// use epersist_env::{CartPole, Env};
///
/// // A discrete action space has no range to rescale.
/// assert!(RescaleAction::new(CartPole::new(), -1.0, 1.0).is_err());
/// ```
#[derive(Debug, Clone)]
pub struct RescaleAction<E> {
    env: E,
    space: Space,
    min: f32,
    max: f32,
    low: Vec<f32>,
    high: Vec<f32>,
    scaled: Vec<f32>,
}

impl<E: Env> RescaleAction<E> {
    /// Wraps `env` (continuous actions with finite bounds) so that its actions are given in
    /// `[min_action, max_action]` (finite, `min_action < max_action`).
    pub fn new(env: E, min_action: f32, max_action: f32) -> Result<Self, EnvError> {
        let Space::Box(b) = env.action_space() else {
            return Err(EnvError::custom(
                "RescaleAction needs a continuous (Box) action space; this environment's is discrete",
            ));
        };
        if !(min_action.is_finite() && max_action.is_finite() && min_action < max_action) {
            return Err(EnvError::custom(format!(
                "RescaleAction: the range [{min_action}, {max_action}] must be finite with min < max"
            )));
        }
        if b.low().iter().chain(b.high()).any(|v| !v.is_finite()) {
            return Err(EnvError::custom(
                "RescaleAction needs finite action bounds to map onto",
            ));
        }
        let dim = b.dim();
        let (low, high) = (b.low().to_vec(), b.high().to_vec());
        Ok(Self {
            space: Space::Box(BoxSpace::uniform(dim, min_action, max_action)),
            env,
            min: min_action,
            max: max_action,
            low,
            high,
            scaled: vec![0.0; dim],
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

impl<E: Env> Env for RescaleAction<E> {
    fn observation_space(&self) -> &BoxSpace {
        self.env.observation_space()
    }
    fn action_space(&self) -> &Space {
        &self.space
    }
    fn reset(&mut self, seed: Option<u64>, obs: &mut [f32]) -> Result<(), EnvError> {
        self.env.reset(seed, obs)
    }
    fn step(&mut self, action: &[f32], obs: &mut [f32]) -> Result<Step, EnvError> {
        if action.len() != self.scaled.len() {
            return Err(EnvError::ActionShape {
                expected: self.scaled.len(),
                got: action.len(),
            });
        }
        let span = self.max - self.min;
        for (s, ((a, lo), hi)) in self
            .scaled
            .iter_mut()
            .zip(action.iter().zip(&self.low).zip(&self.high))
        {
            let v = lo + (hi - lo) * ((a - self.min) / span);
            *s = if v.is_nan() { v } else { v.clamp(*lo, *hi) };
        }
        self.env.step(&self.scaled, obs)
    }
    forward_env_info!();
}
