//! Environment step throughput: one env single-threaded, and VecEnv batches through rayon.

use criterion::{BenchmarkId, Criterion, Throughput, criterion_group, criterion_main};
use epersist_env::{CartPole, Env, VecEnv};

fn single_env(c: &mut Criterion) {
    let mut g = c.benchmark_group("env_step/single");
    g.throughput(Throughput::Elements(1));
    let mut env = CartPole::new();
    let mut obs = [0.0f32; 4];
    env.reset(Some(0), &mut obs).unwrap();
    let mut k = 0u32;
    g.bench_function("cartpole", |b| {
        b.iter(|| {
            k = k.wrapping_add(1);
            let s = env.step(&[(k & 1) as f32], &mut obs).unwrap();
            if s.done() {
                env.reset(None, &mut obs).unwrap();
            }
            s.reward
        })
    });
    g.finish();
}

fn vec_env(c: &mut Criterion) {
    let mut g = c.benchmark_group("env_step/vec");
    for n in [1usize, 8, 64] {
        g.throughput(Throughput::Elements(n as u64));
        let mut v = VecEnv::from_fn(n, |_| CartPole::new()).unwrap();
        v.reset(0).unwrap();
        let acts: Vec<f32> = (0..n).map(|i| (i & 1) as f32).collect();
        g.bench_with_input(BenchmarkId::new("cartpole", n), &n, |b, _| {
            b.iter(|| v.step(&acts).unwrap())
        });
    }
    g.finish();
}

criterion_group!(benches, single_env, vec_env);
criterion_main!(benches);
