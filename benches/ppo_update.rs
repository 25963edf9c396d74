//! One PPO update (all its epochs and minibatches) on a collected rollout, for the recipes
//! `train --algo ppo` uses on CartPole, Pendulum and the robot. Throughput is counted in
//! floating-point operations of the networks' products (forward, parameter gradients and the
//! hidden layers' input gradients), so criterion's `elem/s` is the update's FLOP/s; the
//! `sgemm_peak` group measures what one core reaches on a large square product with the same
//! kernels, the practical ceiling to compare with (two cores: twice it).

use std::hint::black_box;
use std::time::Instant;

use criterion::{BenchmarkId, Criterion, Throughput, criterion_group, criterion_main};
use epersist_agent::ppo::{Ppo, PpoConfig};
use epersist_config::{Algo, EnvName, TrainConfig};
use epersist_env::{CartPole, Env, Pendulum, VecEnv};
use epersist_robot::TwsbrEnv;

/// Multiply-adds per row through a network `widths[0] → … → widths[n]`: all layers forward and
/// for their weights, the layers after the first for their inputs.
fn flops_per_row(widths: &[usize]) -> u64 {
    let macs: Vec<u64> = widths.windows(2).map(|w| (w[0] * w[1]) as u64).collect();
    let all: u64 = macs.iter().sum();
    2 * (2 * all + macs.iter().skip(1).sum::<u64>())
}

/// The recipe's PPO settings for `env`.
fn recipe(env: EnvName) -> (PpoConfig, usize) {
    let cfg = TrainConfig::defaults_for_algo(env, Algo::Ppo);
    (cfg.agent.ppo().cloned().unwrap(), cfg.envs)
}

fn bench_update<E: Env>(c: &mut Criterion, name: &str, env: EnvName, make: impl Fn() -> E) {
    let (cfg, n) = recipe(env);
    let mut envs = VecEnv::from_fn(n, |_| make()).unwrap();
    let probe = make();
    let (obs, actions) = (
        probe.observation_space().dim(),
        match probe.action_space() {
            epersist_env::Space::Box(b) => b.dim(),
            epersist_env::Space::Discrete(n) => *n,
        },
    );
    let actor: Vec<usize> = [vec![obs], cfg.hidden.clone(), vec![actions]].concat();
    let critic_hidden = if cfg.critic_hidden.is_empty() {
        &cfg.hidden
    } else {
        &cfg.critic_hidden
    };
    let critic: Vec<usize> = [vec![obs], critic_hidden.clone(), vec![1]].concat();
    let rows = (cfg.n_steps * n) as u64;
    let flops = cfg.n_epochs as u64 * rows * (flops_per_row(&actor) + flops_per_row(&critic));
    let mut model = Ppo::new(cfg, &probe, n, 0).unwrap();
    let mut g = c.benchmark_group("ppo_update");
    g.throughput(Throughput::Elements(flops));
    g.bench_with_input(BenchmarkId::new(name, rows), &rows, |b, _| {
        rayon::scope(|_| {
            epersist_agent::learn::Learner::start(&mut model, &mut envs, 0).unwrap();
            epersist_agent::learn::Learner::collect(&mut model, &mut envs).unwrap();
        });
        // On a rayon worker, as `train` runs.
        b.iter_custom(|iters| {
            rayon::scope(|_| {
                let start = Instant::now();
                for _ in 0..iters {
                    black_box(model.update().unwrap());
                }
                start.elapsed()
            })
        })
    });
    g.finish();
}

fn sgemm_peak(c: &mut Criterion) {
    let n = 512;
    let a = vec![1.0f32; n * n];
    let bm = vec![0.5f32; n * n];
    let mut out = vec![0.0f32; n * n];
    let mut g = c.benchmark_group("sgemm_peak");
    g.throughput(Throughput::Elements(2 * (n * n * n) as u64));
    g.bench_function(BenchmarkId::new("one_core", n), |b| {
        b.iter(|| {
            // SAFETY: row-major n×n matrices, each of n·n elements, `out` distinct from both.
            unsafe {
                matrixmultiply::sgemm(
                    n,
                    n,
                    n,
                    1.0,
                    a.as_ptr(),
                    n as isize,
                    1,
                    bm.as_ptr(),
                    n as isize,
                    1,
                    0.0,
                    out.as_mut_ptr(),
                    n as isize,
                    1,
                );
            }
            black_box(&out);
        })
    });
    g.finish();
}

fn benches(c: &mut Criterion) {
    bench_update(c, "cartpole", EnvName::Cartpole, CartPole::new);
    bench_update(c, "pendulum-gsde", EnvName::Pendulum, Pendulum::new);
    let sim = TrainConfig::defaults_for(EnvName::Twsbr).sim;
    bench_update(c, "twsbr", EnvName::Twsbr, || {
        TwsbrEnv::new(sim.clone()).unwrap()
    });
    sgemm_peak(c);
}

criterion_group!(ppo_update, benches);
criterion_main!(ppo_update);
