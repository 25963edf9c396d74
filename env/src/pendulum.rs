//! Pendulum-v1 exactly as gymnasium 1.x defines it: the standard continuous-control check that
//! learners are compared on.
//!
//! Constants, the semi-implicit Euler step, the speed clip, the cost
//! `θ̂² + 0.1·θ̇² + 0.001·u²` (θ̂ the angle wrapped into [−π, π)), the observation
//! `[cos θ, sin θ, θ̇]` and the 200-step `TimeLimit` truncation follow
//! `gymnasium/envs/classic_control/pendulum.py`. The state is kept in `f64` as gymnasium does;
//! the torque is the `f32` an agent sends, and the two terms gymnasium computes in `f32` under
//! NumPy 2's promotion rules (`3·u` and `0.001·u²`) are computed so here too. Only the reset
//! distribution's random stream differs (ours is PCG-64, gymnasium's numpy's), so fixtures pin
//! the start state with [`Pendulum::set_state`].

use std::f64::consts::PI;

use rand::RngExt;

use crate::env::{Env, Step, check_obs, check_shapes};
use crate::error::EnvError;
use crate::rng::{EnvRng, rng_from_seed};
use crate::space::{BoxSpace, Space};

const MAX_SPEED: f64 = 8.0;
const MAX_TORQUE: f32 = 2.0;
const DT: f64 = 0.05;
/// Gymnasium's default `g` for Pendulum-v1.
const G: f64 = 10.0;
const M: f64 = 1.0;
const L: f64 = 1.0;
/// Pendulum-v1's registered `max_episode_steps`.
pub const MAX_EPISODE_STEPS: u32 = 200;

/// `x` wrapped into [−π, π), as gymnasium's `angle_normalize` (NumPy's floored remainder).
fn angle_normalize(x: f64) -> f64 {
    (x + PI).rem_euclid(2.0 * PI) - PI
}

/// Gymnasium's Pendulum-v1: observation `[cos θ, sin θ, θ̇]`, one torque in [−2, 2] (clipped),
/// reward the negative cost; never terminates, truncated after 200 steps.
#[derive(Debug, Clone)]
pub struct Pendulum {
    state: [f64; 2],
    steps: u32,
    needs_reset: bool,
    rng: EnvRng,
    obs_space: BoxSpace,
    action_space: Space,
}

impl Default for Pendulum {
    fn default() -> Self {
        Self::new()
    }
}

impl Pendulum {
    /// A pendulum waiting for its first `reset`.
    pub fn new() -> Self {
        let high = [1.0, 1.0, MAX_SPEED as f32];
        let obs_space = BoxSpace::new(high.map(|h| -h).to_vec(), high.to_vec())
            .expect("Pendulum's bounds are ordered");
        let action_space = Space::Box(
            BoxSpace::new(vec![-MAX_TORQUE], vec![MAX_TORQUE])
                .expect("Pendulum's torque bounds are ordered"),
        );
        Self {
            state: [0.0; 2],
            steps: 0,
            needs_reset: true,
            rng: rng_from_seed(0),
            obs_space,
            action_space,
        }
    }

    /// The physical state `[θ, θ̇]` in `f64` (θ = 0 upright).
    pub fn state(&self) -> [f64; 2] {
        self.state
    }

    /// Starts an episode from a given state (for fixtures and tests) and writes its observation.
    pub fn set_state(&mut self, state: [f64; 2], obs: &mut [f32]) -> Result<(), EnvError> {
        check_obs(&self.obs_space, obs)?;
        self.state = state;
        self.steps = 0;
        self.needs_reset = false;
        self.write_obs(obs);
        Ok(())
    }

    fn write_obs(&self, obs: &mut [f32]) {
        let [theta, theta_dot] = self.state;
        obs[0] = theta.cos() as f32;
        obs[1] = theta.sin() as f32;
        obs[2] = theta_dot as f32;
    }
}

impl Env for Pendulum {
    fn name(&self) -> &str {
        "pendulum"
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
        let theta = self.rng.random_range(-PI..PI);
        let theta_dot = self.rng.random_range(-1.0..1.0);
        self.set_state([theta, theta_dot], obs)
    }

    fn step(&mut self, action: &[f32], obs: &mut [f32]) -> Result<Step, EnvError> {
        check_shapes(&self.action_space, &self.obs_space, action, obs)?;
        if self.needs_reset {
            return Err(EnvError::NeedsReset);
        }
        // NaN is refused rather than clipped to a bound (gymnasium would carry it into the state).
        if !action[0].is_finite() {
            return Err(EnvError::custom(
                "Pendulum's torque must be a finite number",
            ));
        }
        let u = action[0].clamp(-MAX_TORQUE, MAX_TORQUE);
        let [theta, theta_dot] = self.state;
        // The f32 terms as NumPy 2 computes them (a Python float times an np.float32 stays f32).
        let effort = f64::from(0.001f32 * (u * u));
        let drive = f64::from((3.0 / (M * L * L)) as f32 * u);
        let cost = angle_normalize(theta).powi(2) + 0.1 * theta_dot * theta_dot + effort;
        let new_theta_dot = (theta_dot + (3.0 * G / (2.0 * L) * theta.sin() + drive) * DT)
            .clamp(-MAX_SPEED, MAX_SPEED);
        self.state = [theta + new_theta_dot * DT, new_theta_dot];
        self.steps += 1;
        let truncated = self.steps >= MAX_EPISODE_STEPS;
        self.needs_reset = truncated;
        self.write_obs(obs);
        Ok(Step {
            reward: -cost as f32,
            terminated: false,
            truncated,
        })
    }

    fn step_cost_hint_ns(&self) -> u32 {
        40
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reset_is_reproducible_and_inside_gymnasiums_start_box() {
        let (mut a, mut b) = (Pendulum::new(), Pendulum::new());
        let (mut oa, mut ob) = ([0.0; 3], [0.0; 3]);
        a.reset(Some(3), &mut oa).unwrap();
        b.reset(Some(3), &mut ob).unwrap();
        assert_eq!(oa, ob);
        let [theta, theta_dot] = a.state();
        assert!((-PI..PI).contains(&theta) && (-1.0..1.0).contains(&theta_dot));
        b.reset(Some(4), &mut ob).unwrap();
        assert_ne!(oa, ob);
    }

    #[test]
    fn truncates_at_200_steps_never_terminates_and_refuses_bad_torques() {
        let mut env = Pendulum::new();
        let mut obs = [0.0; 3];
        env.reset(Some(1), &mut obs).unwrap();
        for k in 1..=MAX_EPISODE_STEPS {
            let s = env.step(&[1.0], &mut obs).unwrap();
            assert!(!s.terminated && s.reward <= 0.0);
            assert_eq!(s.truncated, k == MAX_EPISODE_STEPS);
        }
        assert_eq!(env.step(&[0.0], &mut obs), Err(EnvError::NeedsReset));
        env.reset(None, &mut obs).unwrap();
        assert!(env.step(&[f32::NAN], &mut obs).is_err());
        assert!(env.step(&[0.0, 0.0], &mut obs).is_err());
    }

    #[test]
    fn the_angle_wraps_into_minus_pi_to_pi() {
        for (x, want) in [
            (0.0, 0.0),
            (PI + 0.5, -PI + 0.5),
            (-PI - 0.5, PI - 0.5),
            (7.0, 7.0 - 2.0 * PI),
        ] {
            assert!((angle_normalize(x) - want).abs() < 1e-12, "{x}");
        }
    }
}
