//! Environment step throughput: one env single-threaded, and VecEnv batches through rayon.
//! Robot envs are built with one control tick per step, so an element is one 5 ms control
//! step (physics, motor, IMU model, the firmware's filter). `twsbr_pid` is the robot held
//! upright by its own firmware loop's PID cascade, the workload of the PyBullet peer script.

use criterion::{BenchmarkId, Criterion, Throughput, criterion_group, criterion_main};
use epersist_env::{CartPole, Env, VecEnv};
use epersist_robot::{RobotEnvConfig, TwsbrEnv, WheeledEnv};

fn robot_cfg() -> RobotEnvConfig {
    RobotEnvConfig {
        decision_ticks: 1,
        ..RobotEnvConfig::default()
    }
}

/// Steps one env with a small alternating action, resetting when an episode ends.
fn bench_single<E: Env>(c: &mut Criterion, name: &str, mut env: E) {
    let mut g = c.benchmark_group("env_step/single");
    g.throughput(Throughput::Elements(1));
    let mut obs = vec![0.0f32; env.observation_space().dim()];
    env.reset(Some(0), &mut obs).unwrap();
    let discrete = matches!(env.action_space(), epersist_env::Space::Discrete(_));
    let mut k = 0u32;
    g.bench_function(name, |b| {
        b.iter(|| {
            k = k.wrapping_add(1);
            let a = if discrete {
                (k & 1) as f32
            } else if k & 1 == 0 {
                0.3
            } else {
                -0.3
            };
            let s = env.step(&[a], &mut obs).unwrap();
            if s.done() {
                env.reset(None, &mut obs).unwrap();
            }
            s.reward
        })
    });
    g.finish();
}

fn bench_vec<E: Env>(c: &mut Criterion, name: &str, make: impl Fn() -> E) {
    let mut g = c.benchmark_group("env_step/vec");
    for n in [1usize, 8, 64] {
        g.throughput(Throughput::Elements(n as u64));
        let mut v = VecEnv::from_fn(n, |_| make()).unwrap();
        v.reset(0).unwrap();
        let discrete = matches!(v.envs()[0].action_space(), epersist_env::Space::Discrete(_));
        let acts: Vec<f32> = (0..n)
            .map(|i| {
                if discrete {
                    (i & 1) as f32
                } else {
                    0.2 - 0.1 * (i % 4) as f32
                }
            })
            .collect();
        g.bench_with_input(BenchmarkId::new(name, n), &n, |b, _| {
            b.iter(|| v.step(&acts).unwrap())
        });
    }
    g.finish();
}

fn benches(c: &mut Criterion) {
    bench_single(c, "cartpole", CartPole::new());
    bench_single(c, "twsbr", TwsbrEnv::new(robot_cfg()).unwrap());
    let mut upright = TwsbrEnv::new(robot_cfg()).unwrap();
    upright
        .set_gains(epersist_firmware::defaults::SHIPPED_GAINS)
        .unwrap();
    upright.set_mode(epersist_firmware::Mode::Pid);
    bench_single(c, "twsbr_pid", upright);
    bench_single(c, "wheeled", WheeledEnv::new_wheeled(robot_cfg()).unwrap());
    bench_vec(c, "cartpole", CartPole::new);
    bench_vec(c, "twsbr", || TwsbrEnv::new(robot_cfg()).unwrap());
    bench_vec(c, "wheeled", || {
        WheeledEnv::new_wheeled(robot_cfg()).unwrap()
    });
}

criterion_group!(env_step, benches);
criterion_main!(env_step);
