//! CartPole-v1 exactly as gymnasium 1.x defines it, for validating the learner.
//!
//! Constants, Euler integration, thresholds, the reward of 1 per step (including the terminating
//! one) and the 500-step `TimeLimit` truncation all follow `gymnasium/envs/classic_control/
//! cartpole.py`. The state is kept in `f64` as gymnasium does, and cast to `f32` observations.
//! Only the reset distribution's random stream differs (ours is PCG-64, gymnasium's is numpy's),
//! so fixtures pin the start state with [`CartPole::set_state`].

use rand::RngExt;

use crate::env::{Env, Step, check_obs, check_shapes, discrete_action};
use crate::error::EnvError;
use crate::rng::{EnvRng, rng_from_seed};
use crate::space::{BoxSpace, Space};

const GRAVITY: f64 = 9.8;
const MASS_CART: f64 = 1.0;
const MASS_POLE: f64 = 0.1;
const TOTAL_MASS: f64 = MASS_POLE + MASS_CART;
/// Half the pole's length, as gymnasium's `length`.
const LENGTH: f64 = 0.5;
const POLEMASS_LENGTH: f64 = MASS_POLE * LENGTH;
const FORCE_MAG: f64 = 10.0;
const TAU: f64 = 0.02;
const THETA_THRESHOLD: f64 = 12.0 * 2.0 * std::f64::consts::PI / 360.0;
const X_THRESHOLD: f64 = 2.4;
/// CartPole-v1's registered `max_episode_steps`.
pub const MAX_EPISODE_STEPS: u32 = 500;

/// Gymnasium's CartPole-v1: observation `[x, ẋ, θ, θ̇]`, actions `0` (push left), `1` (push right).
#[derive(Debug, Clone)]
pub struct CartPole {
    state: [f64; 4],
    steps: u32,
    needs_reset: bool,
    rng: EnvRng,
    obs_space: BoxSpace,
    action_space: Space,
}

impl Default for CartPole {
    fn default() -> Self {
        Self::new()
    }
}

impl CartPole {
    /// A CartPole waiting for its first `reset`.
    pub fn new() -> Self {
        let high = [
            (X_THRESHOLD * 2.0) as f32,
            f32::INFINITY,
            (THETA_THRESHOLD * 2.0) as f32,
            f32::INFINITY,
        ];
        let obs_space = BoxSpace::new(high.map(|h| -h).to_vec(), high.to_vec())
            .expect("CartPole's bounds are ordered");
        Self {
            state: [0.0; 4],
            steps: 0,
            needs_reset: true,
            rng: rng_from_seed(0),
            obs_space,
            action_space: Space::Discrete(2),
        }
    }

    /// The physical state `[x, ẋ, θ, θ̇]` in `f64`.
    pub fn state(&self) -> [f64; 4] {
        self.state
    }

    /// Starts an episode from a given state (for fixtures and tests) and writes its observation.
    pub fn set_state(&mut self, state: [f64; 4], obs: &mut [f32]) -> Result<(), EnvError> {
        check_obs(&self.obs_space, obs)?;
        self.state = state;
        self.steps = 0;
        self.needs_reset = false;
        self.write_obs(obs);
        Ok(())
    }

    fn write_obs(&self, obs: &mut [f32]) {
        for (o, s) in obs.iter_mut().zip(self.state) {
            *o = s as f32;
        }
    }
}

impl Env for CartPole {
    fn name(&self) -> &str {
        "cartpole"
    }
    fn observation_space(&self) -> &BoxSpace {
        &self.obs_space
    }

    fn action_space(&self) -> &Space {
        &self.action_space
    }

    fn reset(&mut self, seed: Option<u64>, obs: &mut [f32]) -> Result<(), EnvError> {
        check_obs(&self.obs_space, obs)?;
        if let Some(seed) = seed {
            self.rng = rng_from_seed(seed);
        }
        let rng = &mut self.rng;
        let state = std::array::from_fn(|_| rng.random_range(-0.05..0.05));
        self.set_state(state, obs)
    }

    fn step(&mut self, action: &[f32], obs: &mut [f32]) -> Result<Step, EnvError> {
        check_shapes(&self.action_space, &self.obs_space, action, obs)?;
        if self.needs_reset {
            return Err(EnvError::NeedsReset);
        }
        let a = discrete_action(action, 2)?;
        let [x, x_dot, theta, theta_dot] = self.state;
        let force = if a == 1 { FORCE_MAG } else { -FORCE_MAG };
        let (sintheta, costheta) = theta.sin_cos();
        let temp = (force + POLEMASS_LENGTH * (theta_dot * theta_dot) * sintheta) / TOTAL_MASS;
        let thetaacc = (GRAVITY * sintheta - costheta * temp)
            / (LENGTH * (4.0 / 3.0 - MASS_POLE * (costheta * costheta) / TOTAL_MASS));
        let xacc = temp - POLEMASS_LENGTH * thetaacc * costheta / TOTAL_MASS;
        // Explicit Euler, gymnasium's default `kinematics_integrator = "euler"`.
        self.state = [
            x + TAU * x_dot,
            x_dot + TAU * xacc,
            theta + TAU * theta_dot,
            theta_dot + TAU * thetaacc,
        ];
        self.steps += 1;
        let [x, _, theta, _] = self.state;
        let terminated = !(-X_THRESHOLD..=X_THRESHOLD).contains(&x)
            || !(-THETA_THRESHOLD..=THETA_THRESHOLD).contains(&theta);
        let truncated = self.steps >= MAX_EPISODE_STEPS;
        self.needs_reset = terminated || truncated;
        self.write_obs(obs);
        Ok(Step {
            reward: 1.0,
            terminated,
            truncated,
        })
    }

    fn max_episode_return(&self) -> Option<f32> {
        Some(MAX_EPISODE_STEPS as f32)
    }

    fn position(&self) -> Option<f32> {
        Some(self.state[0] as f32)
    }

    fn step_cost_hint_ns(&self) -> u32 {
        30
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    #[test]
    fn reset_is_reproducible_and_inside_the_start_box() {
        let (mut a, mut b) = (CartPole::new(), CartPole::new());
        let (mut oa, mut ob) = ([0.0; 4], [0.0; 4]);
        a.reset(Some(7), &mut oa).unwrap();
        b.reset(Some(7), &mut ob).unwrap();
        assert_eq!(oa, ob);
        assert!(oa.iter().all(|v| v.abs() <= 0.05));
        b.reset(Some(8), &mut ob).unwrap();
        assert_ne!(oa, ob);
    }

    /// A bang-bang state-feedback law that keeps the pole up for the whole episode.
    pub(crate) fn balancing_action(obs: &[f32]) -> f32 {
        let u = 0.1 * obs[0] + 0.5 * obs[1] + 10.0 * obs[2] + 2.0 * obs[3];
        if u > 0.0 { 1.0 } else { 0.0 }
    }

    #[test]
    fn truncates_at_500_steps_and_refuses_to_step_after() {
        let mut env = CartPole::new();
        let mut obs = [0.0; 4];
        env.set_state([0.0; 4], &mut obs).unwrap();
        let mut last = Step::default();
        for _ in 0..MAX_EPISODE_STEPS {
            last = env.step(&[balancing_action(&obs)], &mut obs).unwrap();
            if last.terminated {
                break;
            }
        }
        assert!(last.truncated && !last.terminated, "{last:?}");
        assert_eq!(env.step(&[0.0], &mut obs), Err(EnvError::NeedsReset));
    }

    #[test]
    fn refuses_bad_actions() {
        let mut env = CartPole::new();
        let mut obs = [0.0; 4];
        env.reset(Some(0), &mut obs).unwrap();
        assert!(matches!(
            env.step(&[2.0], &mut obs),
            Err(EnvError::InvalidAction { .. })
        ));
        assert!(matches!(
            env.step(&[0.5], &mut obs),
            Err(EnvError::InvalidAction { .. })
        ));
        assert!(matches!(
            env.step(&[f32::NAN], &mut obs),
            Err(EnvError::InvalidAction { .. })
        ));
        assert!(matches!(
            env.step(&[0.0, 1.0], &mut obs),
            Err(EnvError::ActionShape { .. })
        ));
        assert!(matches!(
            env.step(&[0.0], &mut [0.0; 3]),
            Err(EnvError::ObservationShape { .. })
        ));
    }
}
