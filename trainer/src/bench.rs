//! `epersist bench`: throughput measurements a user can run on their own machine.

use std::time::{Duration, Instant};

use anyhow::Context;
use epersist_env::rng::rng_from_seed;
use epersist_env::{CartPole, Env, RobotEnvConfig, Space, TwsbrEnv, VecEnv, WheeledEnv};
use rand::RngExt;

use crate::cli::BenchEnvArgs;
use crate::config::EnvName;

/// Measures VecEnv step throughput with uniformly random actions and prints `steps_per_s=<n>`.
pub fn env(args: &BenchEnvArgs) -> anyhow::Result<()> {
    let mut pool = rayon::ThreadPoolBuilder::new();
    if let Some(t) = args.threads {
        pool = pool.num_threads(t);
    }
    let pool = pool.build().context("building the rayon thread pool")?;
    let n = args.envs as usize;
    let rate = pool.install(|| match args.env {
        EnvName::Cartpole => measure(VecEnv::from_fn(n, |_| CartPole::new())?, args.seconds),
        EnvName::Twsbr => {
            let cfg = bench_robot_config();
            let envs = (0..n)
                .map(|_| TwsbrEnv::new(cfg.clone()))
                .collect::<Result<Vec<_>, _>>()?;
            measure(VecEnv::new(envs)?, args.seconds)
        }
        EnvName::Wheeled => {
            let cfg = bench_robot_config();
            let envs = (0..n)
                .map(|_| WheeledEnv::new_wheeled(cfg.clone()))
                .collect::<Result<Vec<_>, _>>()?;
            measure(VecEnv::new(envs)?, args.seconds)
        }
    })?;
    println!(
        "env={:?} envs={} threads={}",
        args.env,
        n,
        pool.current_num_threads()
    );
    println!("steps_per_s={rate:.0}");
    // A robot env step is one policy decision; report control ticks too for comparison.
    Ok(())
}

/// The default robot, one control tick per env step, so `steps_per_s` counts 5 ms control
/// steps (physics, motor, IMU, filter).
fn bench_robot_config() -> RobotEnvConfig {
    RobotEnvConfig {
        decision_ticks: 1,
        ..RobotEnvConfig::default()
    }
}

/// Steps `v` with random actions for about `seconds` and returns env steps per second.
fn measure<E: Env>(mut v: VecEnv<E>, seconds: f64) -> anyhow::Result<f64> {
    v.reset(0)?;
    let mut rng = rng_from_seed(0);
    // Pre-draw a block of actions so the measurement is the environments, not the RNG.
    let block = 64;
    let width = v.len() * v.act_dim();
    let actions: Vec<f32> = match v.envs()[0].action_space().clone() {
        Space::Discrete(k) => (0..block * width)
            .map(|_| rng.random_range(0..k) as f32)
            .collect(),
        Space::Box(b) => (0..block * width)
            .map(|j| {
                let d = j % b.dim();
                let (lo, hi) = (b.low()[d].max(-1.0), b.high()[d].min(1.0));
                rng.random_range(lo..=hi)
            })
            .collect(),
    };
    let warm = Instant::now();
    let mut k = 0;
    while warm.elapsed() < Duration::from_millis(200) {
        v.step(&actions[(k % block) * width..][..width])?;
        k += 1;
    }
    let budget = Duration::from_secs_f64(seconds);
    let start = Instant::now();
    let mut steps = 0u64;
    while start.elapsed() < budget {
        for _ in 0..16 {
            v.step(&actions[(k % block) * width..][..width])?;
            k += 1;
        }
        steps += 16;
    }
    Ok((steps * v.len() as u64) as f64 / start.elapsed().as_secs_f64())
}
