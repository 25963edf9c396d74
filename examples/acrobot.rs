//! A user's own environment through Epersist's learner: Gymnasium's Acrobot-v1, written here
//! against the `Env` trait, trained with rl-zoo's A2C recipe (16 environments, observation and
//! reward normalisation, 5e5 steps) and evaluated on 100 fresh episodes.
//!
//! ```sh
//! cargo run --release -p epersist --example acrobot            # seed 0, 500,000 steps
//! cargo run --release -p epersist --example acrobot -- 2 100000  # seed 2, 100,000 steps
//! ```

use std::f64::consts::PI;

use epersist_agent::a2c::A2c;
use epersist_agent::config::A2cConfig;
use epersist_agent::evaluation::{Evaluation, evaluate_policy};
use epersist_agent::export::export_policy;
use epersist_env::rng::{EnvRng, rng_from_seed};
use epersist_env::wrappers::TimeLimit;
use epersist_env::{
    BoxSpace, Env, EnvError, Space, Step, VecEnv, check_obs, check_shapes, discrete_action,
};
use epersist_export::quantize::QFormat;
use rand::RngExt;

/// Acrobot-v1 exactly as `gymnasium/envs/classic_control/acrobot.py` (1.x, the "book"
/// dynamics) defines it: two links swung by a torque of −1, 0 or +1 at the joint between them,
/// integrated by RK4 over 0.2 s a step, −1 a step until the free end rises a link's length above
/// the pivot. The 500-step limit is Gymnasium's registered `TimeLimit` ([`make`]). Only the
/// reset's random stream differs (ours is PCG-64, Gymnasium's numpy's).
#[derive(Debug, Clone)]
struct Acrobot {
    /// θ₁, θ₂, θ̇₁, θ̇₂ (rad, rad/s), in f64 as Gymnasium keeps them.
    state: [f64; 4],
    rng: EnvRng,
    obs_space: BoxSpace,
    action_space: Space,
}

const DT: f64 = 0.2;
const LINK_LENGTH_1: f64 = 1.0;
const LINK_MASS_1: f64 = 1.0;
const LINK_MASS_2: f64 = 1.0;
const LINK_COM_POS_1: f64 = 0.5;
const LINK_COM_POS_2: f64 = 0.5;
const LINK_MOI: f64 = 1.0;
const MAX_VEL_1: f64 = 4.0 * PI;
const MAX_VEL_2: f64 = 9.0 * PI;
const AVAIL_TORQUE: [f64; 3] = [-1.0, 0.0, 1.0];
/// Acrobot-v1's registered `max_episode_steps`.
const MAX_EPISODE_STEPS: u32 = 500;

impl Acrobot {
    fn new() -> Self {
        let high = [1.0, 1.0, 1.0, 1.0, MAX_VEL_1 as f32, MAX_VEL_2 as f32];
        Self {
            state: [0.0; 4],
            rng: rng_from_seed(0),
            obs_space: BoxSpace::new(high.map(|h| -h).to_vec(), high.to_vec())
                .expect("the bounds are ordered"),
            action_space: Space::Discrete(3),
        }
    }

    fn observe(&self, obs: &mut [f32]) {
        let [t1, t2, d1, d2] = self.state;
        let o = [t1.cos(), t1.sin(), t2.cos(), t2.sin(), d1, d2];
        for (x, v) in obs.iter_mut().zip(o) {
            *x = v as f32;
        }
    }

    fn terminal(&self) -> bool {
        let [t1, t2, ..] = self.state;
        -t1.cos() - (t2 + t1).cos() > 1.0
    }
}

/// `_dsdt`: the derivatives of (θ₁, θ₂, θ̇₁, θ̇₂) under torque `a`.
fn dsdt(s: [f64; 4], a: f64) -> [f64; 4] {
    let (m1, m2, l1, lc1, lc2, i1, i2, g) = (
        LINK_MASS_1,
        LINK_MASS_2,
        LINK_LENGTH_1,
        LINK_COM_POS_1,
        LINK_COM_POS_2,
        LINK_MOI,
        LINK_MOI,
        9.8,
    );
    let [theta1, theta2, dtheta1, dtheta2] = s;
    let d1 = m1 * lc1 * lc1 + m2 * (l1 * l1 + lc2 * lc2 + 2.0 * l1 * lc2 * theta2.cos()) + i1 + i2;
    let d2 = m2 * (lc2 * lc2 + l1 * lc2 * theta2.cos()) + i2;
    let phi2 = m2 * lc2 * g * (theta1 + theta2 - PI / 2.0).cos();
    let phi1 = -m2 * l1 * lc2 * dtheta2 * dtheta2 * theta2.sin()
        - 2.0 * m2 * l1 * lc2 * dtheta2 * dtheta1 * theta2.sin()
        + (m1 * lc1 + m2 * l1) * g * (theta1 - PI / 2.0).cos()
        + phi2;
    let ddtheta2 = (a + d2 / d1 * phi1 - m2 * l1 * lc2 * dtheta1 * dtheta1 * theta2.sin() - phi2)
        / (m2 * lc2 * lc2 + i2 - d2 * d2 / d1);
    let ddtheta1 = -(d2 * ddtheta2 + phi1) / d1;
    [dtheta1, dtheta2, ddtheta1, ddtheta2]
}

/// Gymnasium's `rk4` over one step of `DT` (the torque is held).
fn rk4(y0: [f64; 4], a: f64) -> [f64; 4] {
    let add = |y: [f64; 4], k: [f64; 4], h: f64| std::array::from_fn(|i| y[i] + h * k[i]);
    let dt2 = DT / 2.0;
    let k1 = dsdt(y0, a);
    let k2 = dsdt(add(y0, k1, dt2), a);
    let k3 = dsdt(add(y0, k2, dt2), a);
    let k4 = dsdt(add(y0, k3, DT), a);
    std::array::from_fn(|i| y0[i] + DT / 6.0 * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i]))
}

/// Gymnasium's `wrap`: `x` into `[lo, hi]` by whole turns.
fn wrap(mut x: f64, lo: f64, hi: f64) -> f64 {
    let diff = hi - lo;
    while x > hi {
        x -= diff;
    }
    while x < lo {
        x += diff;
    }
    x
}

impl Env for Acrobot {
    fn name(&self) -> &str {
        "acrobot"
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
        self.state = std::array::from_fn(|_| self.rng.random_range(-0.1..0.1));
        self.observe(obs);
        Ok(())
    }
    fn step(&mut self, action: &[f32], obs: &mut [f32]) -> Result<Step, EnvError> {
        check_shapes(&self.action_space, &self.obs_space, action, obs)?;
        let torque = AVAIL_TORQUE[discrete_action(action, 3)?];
        let mut ns = rk4(self.state, torque);
        ns[0] = wrap(ns[0], -PI, PI);
        ns[1] = wrap(ns[1], -PI, PI);
        ns[2] = ns[2].clamp(-MAX_VEL_1, MAX_VEL_1);
        ns[3] = ns[3].clamp(-MAX_VEL_2, MAX_VEL_2);
        self.state = ns;
        let terminated = self.terminal();
        self.observe(obs);
        Ok(Step {
            reward: if terminated { 0.0 } else { -1.0 },
            terminated,
            truncated: false,
        })
    }
    fn step_cost_hint_ns(&self) -> u32 {
        400
    }
}

/// Acrobot-v1 as `gymnasium.make` builds it: with its 500-step time limit.
fn make() -> TimeLimit<Acrobot> {
    TimeLimit::new(Acrobot::new(), MAX_EPISODE_STEPS).expect("the limit is positive")
}

/// rl-zoo's A2C hyperparameters for Acrobot-v1: SB3's defaults, `ent_coef` 0, 16 environments,
/// `normalize: true` (observations and rewards, `VecNormalize`'s defaults).
fn zoo_recipe() -> A2cConfig {
    A2cConfig {
        ent_coef: 0.0,
        normalize_obs: true,
        normalize_reward: true,
        ..A2cConfig::default()
    }
}

/// Environments per rollout in the recipe.
const N_ENVS: usize = 16;

/// Trains seed `seed` for `steps`, then evaluates the deterministic policy on 100 fresh
/// episodes (seeds 10,000–10,099, as the SB3 peer script does).
/// Also gives the trained learner back.
fn run(seed: u64, steps: u64) -> Result<(Evaluation, f64, A2c), Box<dyn std::error::Error>> {
    let mut envs = VecEnv::from_fn(N_ENVS, |_| make())?;
    let mut model = A2c::new(zoo_recipe(), &make(), N_ENVS, seed)?;
    let t = std::time::Instant::now();
    model.learn(&mut envs, steps, seed, &mut [])?;
    let seconds = t.elapsed().as_secs_f64();
    Ok((
        evaluate_policy(&model.policy(), make, 100, 10_000)?,
        seconds,
        model,
    ))
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let arg = |i: usize, default: u64| -> Result<u64, String> {
        std::env::args().nth(i).map_or(Ok(default), |s| {
            s.parse().map_err(|e| format!("argument {i} `{s}`: {e}"))
        })
    };
    let (seed, steps) = (arg(1, 0)?, arg(2, 500_000)?);
    let (e, seconds, model) = run(seed, steps)?;
    println!(
        "seed={seed} steps={steps} train_s={seconds:.1} steps_per_s={:.0} mean_return={:.1} std_return={:.1}",
        steps as f64 / seconds,
        e.mean_return,
        e.std_return
    );
    // The policy in fixed point for a microcontroller, checked against the float one.
    let exported = export_policy(&model.policy(), QFormat::Q15, make, 20, 20_000);
    match &exported {
        Ok(x) => println!("q15 export: {:?}", x.check),
        Err(e) => println!("q15 export refused: {e}"),
    }
    if let (Some(path), Ok(x)) = (std::env::var_os("ACROBOT_POLICY_OUT"), &exported) {
        std::fs::write(&path, &x.source)?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The swing-up's physics: at rest hanging down the links stay put; the end's height
    /// decides termination; velocities are bounded and angles wrapped as Gymnasium does.
    #[test]
    fn the_dynamics_are_gymnasiums() {
        // (cos(−π/2) is 6e-17 in floating point, as in Gymnasium.)
        assert!(dsdt([0.0; 4], 0.0).iter().all(|v| v.abs() < 1e-12));
        let mut env = Acrobot::new();
        let mut obs = [0.0; 6];
        env.reset(Some(3), &mut obs).unwrap();
        assert!(env.state.iter().all(|v| v.abs() <= 0.1));
        assert_eq!(obs[0], env.state[0].cos() as f32);
        // Pushing one way keeps the joint accelerating until the velocity bound.
        for _ in 0..200 {
            env.step(&[2.0], &mut obs).unwrap();
            assert!(env.state[0].abs() <= PI && env.state[1].abs() <= PI);
            assert!(env.state[2].abs() <= MAX_VEL_1 && env.state[3].abs() <= MAX_VEL_2);
        }
        // Upright (θ₁ = π) is past the line: terminal.
        env.state = [PI, 0.0, 0.0, 0.0];
        assert!(env.terminal());
        env.state = [0.0, 0.0, 0.0, 0.0];
        assert!(!env.terminal());
        assert!(env.step(&[3.0], &mut obs).is_err());
        assert_eq!(wrap(3.0 * PI / 2.0, -PI, PI), -PI / 2.0);
    }

    /// The one RK4 step Gymnasium 1.4.0's `Acrobot-v1` takes from `[0.1, -0.05, 0.2, -0.3]` with
    /// torque +1 (`env.unwrapped.state = …; env.step(2)`), printed with `repr`.
    #[test]
    fn one_step_matches_gymnasium() {
        let mut env = Acrobot::new();
        let mut obs = [0.0; 6];
        env.reset(Some(0), &mut obs).unwrap();
        env.state = [0.1, -0.05, 0.2, -0.3];
        let s = env.step(&[2.0], &mut obs).unwrap();
        assert_eq!((s.reward, s.terminated), (-1.0, false));
        let want = GYMNASIUM_ONE_STEP;
        for (got, want) in env.state.iter().zip(want) {
            assert!((got - want).abs() < 1e-12, "{:?} vs {want:?}", env.state);
        }
    }

    /// Gymnasium's state after the step above.
    const GYMNASIUM_ONE_STEP: [f64; 4] = [
        0.11168085571005006,
        -0.05806457262143008,
        -0.08540039067648086,
        0.22178662004399446,
    ];

    #[test]
    fn the_recipe_trains_from_code_on_a_small_budget() {
        let (e, _, _) = run(0, 16_000).unwrap();
        assert_eq!(e.episodes.len(), 100);
        // Every episode ends by the limit or the swing-up, −1 a step until then.
        assert!(e.episodes.iter().all(|ep| ep.len <= MAX_EPISODE_STEPS));
        assert!(e.mean_return >= -500.0 && e.mean_return <= 0.0, "{e:?}");
    }
}
