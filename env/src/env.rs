//! The environment contract.

use crate::error::EnvError;
use crate::space::{BoxSpace, Space};

/// What one step returned besides the observation (gymnasium's `reward, terminated, truncated`).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Step {
    /// Reward for this transition.
    pub reward: f32,
    /// The episode ended in a terminal state (fell, left the track): do not bootstrap.
    pub terminated: bool,
    /// The episode was cut by its time limit: bootstrap from the final observation.
    pub truncated: bool,
}

impl Step {
    /// True when the episode ended either way.
    pub fn done(&self) -> bool {
        self.terminated || self.truncated
    }
}

/// A gymnasium-style environment writing observations into caller-owned buffers, so that
/// [`crate::VecEnv`] keeps every observation in one contiguous block without copies.
pub trait Env: Send {
    /// The observation space; `obs` buffers passed in must have its dimension.
    fn observation_space(&self) -> &BoxSpace;

    /// The action space; actions are passed as [`Space::flat_dim`] values.
    fn action_space(&self) -> &Space;

    /// Starts an episode. `Some(seed)` reseeds the environment's generator (gymnasium's
    /// `reset(seed=…)`); `None` continues its stream. Writes the first observation into `obs`.
    fn reset(&mut self, seed: Option<u64>, obs: &mut [f32]) -> Result<(), EnvError>;

    /// Applies `action` for one step and writes the next observation into `obs`.
    fn step(&mut self, action: &[f32], obs: &mut [f32]) -> Result<Step, EnvError>;

    /// The environment's name as checkpoints and reports record it (`cartpole`, `twsbr`), like
    /// Gymnasium's id; an environment that does not name itself is `custom`.
    fn name(&self) -> &str {
        "custom"
    }

    /// The largest return an episode can earn, for normalised scores (`None` if unbounded).
    fn max_episode_return(&self) -> Option<f32> {
        None
    }

    /// Horizontal travel since the last reset, m (for drift reports), if the environment has one.
    fn position(&self) -> Option<f32> {
        None
    }

    /// Rough cost of one `step` in nanoseconds; [`crate::VecEnv`] sizes its rayon chunks from it
    /// so a microsecond step is not drowned in task overhead.
    fn step_cost_hint_ns(&self) -> u32 {
        2_000
    }
}

/// Checks the lengths of an action and an observation buffer against an environment's spaces
/// (what every `step` should do first).
pub fn check_shapes(
    action_space: &Space,
    obs_space: &BoxSpace,
    action: &[f32],
    obs: &[f32],
) -> Result<(), EnvError> {
    if action.len() != action_space.flat_dim() {
        return Err(EnvError::ActionShape {
            expected: action_space.flat_dim(),
            got: action.len(),
        });
    }
    check_obs(obs_space, obs)
}

/// Checks the length of an observation buffer against an observation space (what every
/// `reset` should do first).
pub fn check_obs(obs_space: &BoxSpace, obs: &[f32]) -> Result<(), EnvError> {
    if obs.len() != obs_space.dim() {
        return Err(EnvError::ObservationShape {
            expected: obs_space.dim(),
            got: obs.len(),
        });
    }
    Ok(())
}

/// Reads a discrete action index from its flat `f32` encoding (one value, a whole number in
/// `0..n`).
pub fn discrete_action(action: &[f32], n: usize) -> Result<usize, EnvError> {
    let Some(&v) = action.first() else {
        return Err(EnvError::ActionShape {
            expected: 1,
            got: 0,
        });
    };
    if v.is_finite() && v >= 0.0 && v.fract() == 0.0 && (v as usize) < n {
        Ok(v as usize)
    } else {
        Err(EnvError::InvalidAction {
            index: 0,
            value: v,
            reason: "a discrete action must be an integer index in range",
        })
    }
}
