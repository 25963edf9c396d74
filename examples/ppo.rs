//! PPO from code on rl-zoo's recipes, timed as `../shared/peers/sb3_ppo.py` times SB3:
//!
//! ```sh
//! cargo run --release -p epersist --example ppo -- cartpole SEED   # until the last 20 average 475
//! cargo run --release -p epersist --example ppo -- pendulum SEED   # 1e5 steps, then 100 episodes
//! ```

use std::time::Instant;

use epersist_agent::callbacks::StopOnReturnThreshold;
use epersist_agent::evaluation::evaluate_policy;
use epersist_agent::learn::Learner;
use epersist_agent::ppo::{Ppo, PpoConfig};
use epersist_config::train::{Algo, EnvName, TrainConfig};
use epersist_env::{CartPole, Pendulum, VecEnv};

/// The PPO recipe `epersist train --algo ppo` uses for `env` (rl-zoo's for CartPole-v1 and
/// Pendulum-v1), from the one place it is defined.
fn recipe(env: EnvName) -> PpoConfig {
    let cfg = TrainConfig::defaults_for_algo(env, Algo::Ppo);
    cfg.agent
        .ppo()
        .cloned()
        .expect("PPO's defaults are PPO settings")
}

/// CartPole until the last 20 training episodes average 475 (or `budget`): seconds and steps.
fn cartpole(seed: u64, budget: u64) -> Result<(f64, u64, bool), Box<dyn std::error::Error>> {
    let mut envs = VecEnv::from_fn(8, |_| CartPole::new())?;
    let mut model = Ppo::new(recipe(EnvName::Cartpole), &CartPole::new(), 8, seed)?;
    let mut stop = StopOnReturnThreshold::new(475.0);
    let t = Instant::now();
    // On a rayon worker, as `epersist train` runs: the update's actor/critic join hands work to
    // the other worker without waking the pool.
    rayon::scope(|_| model.learn(&mut envs, budget, seed, &mut [&mut stop]))?;
    Ok((t.elapsed().as_secs_f64(), model.steps(), stop.reached()))
}

/// Pendulum for `budget` steps: seconds, then the deterministic mean and std of the return over
/// 100 fresh episodes.
fn pendulum(seed: u64, budget: u64) -> Result<(f64, f64, f64), Box<dyn std::error::Error>> {
    let mut envs = VecEnv::from_fn(4, |_| Pendulum::new())?;
    let mut model = Ppo::new(recipe(EnvName::Pendulum), &Pendulum::new(), 4, seed)?;
    let t = Instant::now();
    rayon::scope(|_| model.learn(&mut envs, budget, seed, &mut []))?;
    let wall = t.elapsed().as_secs_f64();
    let e = evaluate_policy(&model.policy(), Pendulum::new, 100, 10_000)?;
    Ok((wall, e.mean_return, e.std_return))
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let mut args = std::env::args().skip(1);
    let task = args.next().unwrap_or_else(|| "cartpole".into());
    let seed: u64 = match args.next() {
        Some(s) => s.parse().map_err(|e| format!("the seed `{s}`: {e}"))?,
        None => 0,
    };
    match task.as_str() {
        "cartpole" => {
            let (s, steps, solved) = cartpole(seed, 500_000)?;
            if solved {
                println!("seed={seed} solved_s={s:.2} solved_steps={steps}");
            } else {
                println!("seed={seed} unsolved after {steps} steps in {s:.2}s");
            }
        }
        "pendulum" => {
            let (s, mean, std) = pendulum(seed, 100_000)?;
            println!("seed={seed} train_s={s:.2} mean_return={mean:.1} std_return={std:.1}");
        }
        other => return Err(format!("task `{other}`: cartpole | pendulum").into()),
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A short CartPole run improves on the random policy's ~22 steps an episode, and a short
    /// Pendulum run with gSDE trains and evaluates.
    #[test]
    fn ppo_learns_cartpole_and_trains_pendulum_with_gsde() {
        let mut envs = VecEnv::from_fn(8, |_| CartPole::new()).unwrap();
        let mut model = Ppo::new(recipe(EnvName::Cartpole), &CartPole::new(), 8, 0).unwrap();
        model.learn(&mut envs, 20_000, 0, &mut []).unwrap();
        let e = evaluate_policy(&model.policy(), CartPole::new, 10, 5_000).unwrap();
        assert!(
            e.mean_return > 100.0,
            "CartPole after 20k steps: {}",
            e.mean_return
        );
        let (_, mean, _) = pendulum(0, 8_192).unwrap();
        assert!(mean.is_finite());
    }
}
