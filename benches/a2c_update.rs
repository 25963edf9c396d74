//! Training throughput: one rollout (n_steps × n_envs env steps) plus one A2C update, in env
//! steps per second, on CartPole (8 and 32 envs, SB3 zoo settings), on Pendulum (rl-zoo's
//! recipe, with and without gSDE) and on the robot (the default training config, with and
//! without gSDE). Prints which Burn backend was built.

use std::hint::black_box;
use std::time::Instant;

use criterion::{BenchmarkId, Criterion, Throughput, criterion_group, criterion_main};
use epersist_agent::a2c::A2c;
use epersist_agent::config::A2cConfig;
use epersist_agent::device::BACKEND;
use epersist_config::{EnvName, TrainConfig};
use epersist_env::{CartPole, Env, Pendulum, VecEnv};
use epersist_robot::{RobotEnvConfig, TwsbrEnv};

fn bench_train<E: Env>(
    c: &mut Criterion,
    name: &str,
    cfg: A2cConfig,
    n: usize,
    make: impl Fn() -> E,
) {
    let mut g = c.benchmark_group(format!("a2c_update/{BACKEND}"));
    g.throughput(Throughput::Elements((n * cfg.n_steps) as u64));
    let mut envs = VecEnv::from_fn(n, |_| make()).unwrap();
    let mut agent = A2c::new(cfg, &envs.envs()[0], n, 0).unwrap();
    agent.start(&mut envs, 0).unwrap();
    g.bench_with_input(BenchmarkId::new(name, n), &n, |b, _| {
        // On a rayon worker, as `train` runs: the rollout's and the update's joins hand off to
        // the other worker without waking the pool.
        b.iter_custom(|iters| {
            rayon::scope(|_| {
                let start = Instant::now();
                for _ in 0..iters {
                    agent.collect(&mut envs).unwrap();
                    black_box(agent.update().unwrap());
                }
                start.elapsed()
            })
        })
    });
    g.finish();
}

fn benches(c: &mut Criterion) {
    for n in [8, 32] {
        bench_train(c, "cartpole", A2cConfig::default(), n, CartPole::new);
    }
    let mut sim = RobotEnvConfig::default();
    sim.randomize.enabled = true;
    let cfg = A2cConfig {
        n_steps: 8,
        gae_lambda: 0.95,
        normalize_obs: true,
        log_std_init: -0.5,
        ..A2cConfig::default()
    };
    bench_train(c, "twsbr", cfg.clone(), 16, || {
        TwsbrEnv::new(sim.clone()).unwrap()
    });
    let sde = A2cConfig {
        use_sde: true,
        ..cfg
    };
    bench_train(c, "twsbr-gsde", sde, 16, || {
        TwsbrEnv::new(sim.clone()).unwrap()
    });
    let recipe = TrainConfig::defaults_for(EnvName::Pendulum)
        .agent
        .actor_critic();
    let plain = A2cConfig {
        use_sde: false,
        ..recipe.clone()
    };
    bench_train(c, "pendulum-gsde", recipe, 8, Pendulum::new);
    bench_train(c, "pendulum", plain, 8, Pendulum::new);
}

criterion_group!(a2c_update, benches);
criterion_main!(a2c_update);
