//! `epersist bench`: throughput measurements a user can run on their own machine.

use std::time::{Duration, Instant};

use anyhow::Context;
use clap::Subcommand;
use epersist_env::rng::rng_from_seed;
use epersist_env::{Env, Space, VecEnv};
use epersist_robot::RobotEnvConfig;
use rand::RngExt;

use epersist_config::train::EnvName;
use epersist_evaluation::envs::{SimEnv, WithEnv, with_env};

/// What `epersist bench` measures.
#[derive(Debug, Subcommand)]
pub enum BenchCommand {
    /// Environment step throughput of a VecEnv (random actions, or the robot held upright by the
    /// firmware's PID cascade); last line `steps_per_s=<n>`.
    Env(BenchEnvArgs),
}

/// What drives the environments while they are measured.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum BenchController {
    /// Uniformly random actions: the robot falls within about a second and resets.
    Random,
    /// The robot's own firmware loop runs the shipped PID cascade, so it stays up (the
    /// workload of the PyBullet peer script, which balances the robot with a feedback law).
    Pid,
}

/// Arguments of `epersist bench env`.
#[derive(Debug, Clone, clap::Args)]
pub struct BenchEnvArgs {
    /// Environment to step.
    #[arg(long, value_enum, default_value_t = EnvName::Twsbr)]
    pub env: EnvName,
    /// Number of environments in the VecEnv.
    #[arg(long, default_value_t = 8, value_parser = clap::value_parser!(u32).range(1..=65536))]
    pub envs: u32,
    /// Seconds to measure for (after a short warm-up).
    #[arg(long, default_value_t = 3.0, value_parser = parse_seconds)]
    pub seconds: f64,
    /// Rayon threads (default: all cores; at most 1024).
    #[arg(long, value_parser = clap::value_parser!(u16).range(1..=1024))]
    pub threads: Option<u16>,
    /// Steps per fork-join: 1 measures `VecEnv::step`; more measures `VecEnv::par_chunks`, the
    /// path rollouts take (each chunk runs this many steps per parallel section).
    #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u32).range(1..=4096))]
    pub steps_per_join: u32,
    /// What drives the environments (`pid`: robot environments only).
    #[arg(long, value_enum, default_value_t = BenchController::Random)]
    pub controller: BenchController,
}

fn parse_seconds(s: &str) -> Result<f64, String> {
    let v: f64 = s
        .parse()
        .map_err(|_| format!("`{s}` is not a number of seconds"))?;
    if v.is_finite() && v > 0.0 && v <= 3600.0 {
        Ok(v)
    } else {
        Err(format!("`{s}` must be in (0, 3600] seconds"))
    }
}

/// Measures VecEnv step throughput with uniformly random actions and prints `steps_per_s=<n>`.
pub fn env(args: &BenchEnvArgs) -> anyhow::Result<()> {
    let mut pool = rayon::ThreadPoolBuilder::new();
    if let Some(t) = args.threads {
        pool = pool.num_threads(usize::from(t));
    }
    let pool = pool.build().context("building the rayon thread pool")?;
    let n = args.envs as usize;
    let rate = pool.install(|| with_env(args.env, &bench_robot_config(), Throughput { args }))?;
    println!(
        "env={:?} envs={} threads={} controller={:?}",
        args.env,
        n,
        pool.current_num_threads(),
        args.controller
    );
    println!("steps_per_s={rate:.0}");
    Ok(())
}

struct Throughput<'a> {
    args: &'a BenchEnvArgs,
}

impl WithEnv for Throughput<'_> {
    type Output = f64;
    fn run<E: SimEnv, F: Fn() -> E + Sync>(self, make: F) -> anyhow::Result<f64> {
        let mut v = VecEnv::from_fn(self.args.envs as usize, |_| make())?;
        if self.args.controller == BenchController::Pid {
            let gains = epersist_control::controllers::PidConfig::default().gains();
            for e in v.envs_mut() {
                e.use_cascade(gains)
                    .context("--controller pid needs a robot environment")?;
            }
        }
        measure(v, self.args)
    }
}

/// The default robot, one control tick per env step, so `steps_per_s` counts 5 ms control
/// steps (physics, motor, IMU, filter).
fn bench_robot_config() -> RobotEnvConfig {
    RobotEnvConfig {
        decision_ticks: 1,
        ..RobotEnvConfig::default()
    }
}

/// Refuses `--envs` × `--steps-per-join` whose single fork-join would far outlast `--seconds`
/// (the clock is read only between joins, so such a run would not stop for minutes or hours),
/// estimating a join from one step of every environment.
fn refuse_overlong_joins<E: Env>(
    v: &mut VecEnv<E>,
    actions: &[f32],
    args: &BenchEnvArgs,
) -> anyhow::Result<()> {
    let probe = Instant::now();
    v.step(actions)?;
    let step = probe.elapsed().as_secs_f64();
    let join = step * f64::from(args.steps_per_join);
    // The warm-up lasts 0.2 s; ten times the whole run leaves ordinary configurations alone.
    let limit = 10.0 * (args.seconds + 0.2);
    if join > limit {
        anyhow::bail!(
            "one fork-join of {} environments × {} steps would take about {join:.0} s here (one step of all of them took {:.1} ms), far beyond --seconds {}: the measurement stops only between joins; lower --envs or --steps-per-join, or raise --seconds",
            args.envs,
            args.steps_per_join,
            step * 1e3,
            args.seconds
        );
    }
    Ok(())
}

/// Steps `v` with random actions for about `seconds` and returns env steps per second.
fn measure<E: Env>(mut v: VecEnv<E>, args: &BenchEnvArgs) -> anyhow::Result<f64> {
    let seconds = args.seconds;
    let per_join = args.steps_per_join as usize;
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
    let ad = v.act_dim();
    if per_join > 1 {
        refuse_overlong_joins(&mut v, &actions[..width], args)?;
    }
    let mut k = 0;
    // One call advances every environment `per_join` steps: `step` per step, or one
    // `par_chunks` section per `per_join` steps.
    let advance = |v: &mut VecEnv<E>, k: &mut usize| -> Result<(), epersist_env::EnvError> {
        if per_join == 1 {
            v.step(&actions[(*k % block) * width..][..width])?;
        } else {
            let mut idx: Vec<usize> = (0..v.len()).collect();
            let base = *k;
            v.par_chunks(&mut idx, |chunk, idx| {
                for (j, &e) in idx.iter().enumerate() {
                    for t in 0..per_join {
                        let row = ((base + t) % block) * width + e * ad;
                        chunk.step(j, &actions[row..row + ad])?;
                    }
                }
                Ok(())
            })?;
        }
        *k += per_join;
        Ok(())
    };
    let warm = Instant::now();
    let mut warm_calls = 0u64;
    while warm.elapsed() < Duration::from_millis(200) {
        advance(&mut v, &mut k)?;
        warm_calls += 1;
    }
    // The clock is read once per batch of about a millisecond's calls, not after every call: a
    // read takes ≈ 40 ns on this VM, 0.5–0.7 % of a robot step, and the peer scripts time their
    // loops only at the ends.
    let batch = (warm_calls / 200).max(1);
    let budget = Duration::from_secs_f64(seconds);
    let start = Instant::now();
    let mut steps = 0u64;
    while start.elapsed() < budget {
        for _ in 0..batch {
            advance(&mut v, &mut k)?;
        }
        steps += batch * per_join as u64;
    }
    Ok((steps * v.len() as u64) as f64 / start.elapsed().as_secs_f64())
}
