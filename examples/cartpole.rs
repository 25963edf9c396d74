//! Train A2C on CartPole-v1 from code, evaluate, save, load and predict: the Rust twin of
//! Stable-Baselines3's quick start.
//!
//! ```sh
//! cargo run --release -p epersist --example cartpole            # until the last 20 average 475
//! cargo run --release -p epersist --example cartpole -- 20000   # a budget of 20,000 steps
//! ```

use std::path::{Path, PathBuf};

use epersist_agent::a2c::A2c;
use epersist_agent::callbacks::{EvalCallback, ProgressBar, StopOnReturnThreshold};
use epersist_agent::config::A2cConfig;
use epersist_agent::evaluation::{Evaluation, evaluate_policy};
use epersist_env::{CartPole, Env, VecEnv};

/// What a run of the example gives.
struct Report {
    steps: u64,
    solved: bool,
    best: Evaluation,
    action: f32,
}

/// Trains for at most `steps` into `dir`, then evaluates the best policy on fresh episodes.
fn run(steps: u64, dir: &Path, quiet: bool) -> Result<Report, Box<dyn std::error::Error>> {
    std::fs::create_dir_all(dir)?;
    // The rl-zoo recipe for CartPole-v1 is SB3's defaults with 8 environments.
    let n_envs = 8;
    let mut envs = VecEnv::from_fn(n_envs, |_| CartPole::new())?;
    let mut model = A2c::new(A2cConfig::default(), &CartPole::new(), n_envs, 0)?;

    // Every 10,000 steps: 10 evaluation episodes (seeds apart from training's), keeping
    // best.safetensors and latest.safetensors in `dir`.
    let mut eval = EvalCallback::in_dir(dir, 10_000, CartPole::new, 10, 1_000_000);
    let mut stop = StopOnReturnThreshold::new(475.0);
    let mut bar = ProgressBar::new(quiet);
    let outcome = model.learn(&mut envs, steps, 0, &mut [&mut eval, &mut stop, &mut bar])?;

    // SB3's `evaluate_policy`: 20 deterministic episodes of the best policy.
    let best_path = dir.join("best.safetensors");
    let best = A2c::load(&best_path, &CartPole::new(), n_envs)?;
    let evaluation = evaluate_policy(&best.policy(), CartPole::new, 20, 2_000_000)?;

    // `model.predict(obs, deterministic=True)`.
    let mut env = CartPole::new();
    let mut obs = vec![0.0; env.observation_space().dim()];
    env.reset(Some(7), &mut obs)?;
    let mut policy = best.policy();
    let mut action = [0.0];
    policy.act(&obs, &mut action);
    Ok(Report {
        steps: outcome.steps,
        solved: stop.reached(),
        best: evaluation,
        action: action[0],
    })
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let steps = match std::env::args().nth(1) {
        Some(s) => s
            .parse()
            .map_err(|e| format!("the step budget `{s}`: {e}"))?,
        None => 500_000,
    };
    let dir = PathBuf::from("runs/example-cartpole");
    let t = std::time::Instant::now();
    let r = run(steps, &dir, false)?;
    println!(
        "{} steps in {:.2} s{}; best policy: mean return {:.1} ± {:.1} over {} episodes; \
         action at the first state of seed 7: {}",
        r.steps,
        t.elapsed().as_secs_f64(),
        if r.solved {
            " (solved: last-20 mean ≥ 475)"
        } else {
            ""
        },
        r.best.mean_return,
        r.best.std_return,
        r.best.episodes.len(),
        r.action
    );
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_quick_start_trains_saves_loads_and_predicts() {
        let dir =
            std::env::temp_dir().join(format!("epersist-example-cartpole-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let r = run(20_000, &dir, true).unwrap();
        assert_eq!(r.steps, 20_000);
        assert!(dir.join("latest.safetensors").is_file());
        assert_eq!(r.best.episodes.len(), 20);
        assert!(r.best.mean_return >= 9.0, "{:?}", r.best.mean_return);
        assert!(r.action == 0.0 || r.action == 1.0);
        let _ = std::fs::remove_dir_all(&dir);
    }
}
