//! The shipped robot with your own parameters: a heavier, taller pendulum than the paper's
//! Table 1, trained with the robot's recipe from code and evaluated against the firmware's PID
//! cascade on the same seeded ±10° starts.
//!
//! ```sh
//! cargo run --release -p epersist --example robot_params            # 600,000 steps
//! cargo run --release -p epersist --example robot_params -- 200000  # a smaller budget
//! ```

use std::path::Path;

use epersist_checkpoint::Policy;
use epersist_config::train::{EnvName, TrainConfig};
use epersist_control::controllers::{ControlConfig, PidController, PolicyController};
use epersist_evaluation::envs::Scenario;
use epersist_evaluation::episodes::{EpisodeSpec, EvalSummary, run_controlled};
use epersist_recipe::training::{RunOptions, train};
use epersist_robot::TwsbrEnv;

/// Trains the robot with `pendulum_mass` kg at `pendulum_height` m for `steps` into `dir`;
/// returns the evaluation of the best policy and of the PID cascade on 20 tilted starts.
fn run(
    steps: u64,
    dir: &Path,
    quiet: bool,
) -> Result<(EvalSummary, EvalSummary), Box<dyn std::error::Error>> {
    let mut cfg = TrainConfig::defaults_for(EnvName::Twsbr);
    cfg.steps = steps;
    cfg.eval.interval_steps = cfg.eval.interval_steps.min(steps);
    // Your robot: a 90 g pendulum 13 cm above the axle (the paper's: 60 g at an assumed 11 cm).
    cfg.sim.robot.pendulum_mass = 0.090;
    cfg.sim.robot.pendulum_height = 0.13;
    cfg.validate()?;
    let summary = train(
        &cfg,
        &RunOptions {
            out: Some(dir.to_path_buf()),
            quiet,
            resume: false,
        },
    )?;
    if !quiet {
        epersist_recipe::training::print_summary(&summary);
    }

    // The same 20 starts for both controllers, tilted within ±10°, on the robot trained for.
    let ck = epersist_config::upgrade::load(&dir.join("best.safetensors"))?;
    let policy = Policy::from_checkpoint(&ck)?;
    let proto = TwsbrEnv::new(cfg.sim.clone())?;
    let seeds: Vec<u64> = (50_000..50_020).collect();
    let spec = EpisodeSpec {
        seeds: &seeds,
        scenario: Some(Scenario::Tilt10),
        ..EpisodeSpec::default()
    };
    let learned = run_controlled(
        || proto.clone(),
        || Box::new(PolicyController(policy.clone())),
        spec,
    )?;
    let pid = PidController::new(ControlConfig::default().pid.gains(), &cfg.sim)?;
    let cascade = run_controlled(|| proto.clone(), || Box::new(pid.clone()), spec)?;
    Ok((EvalSummary::of(&learned), EvalSummary::of(&cascade)))
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let steps = match std::env::args().nth(1) {
        Some(s) => s
            .parse()
            .map_err(|e| format!("the step budget `{s}`: {e}"))?,
        None => 600_000,
    };
    let dir = std::path::PathBuf::from("runs/example-robot-params");
    let (learned, pid) = run(steps, &dir, false)?;
    for (name, e) in [("learned policy", learned), ("PID cascade", pid)] {
        println!(
            "{name:>14}: upright in {:.0} % of 20 episodes from ±10°, mean return {:.1}, mean drift {:.2} m",
            100.0 * e.success_rate,
            e.mean_return,
            e.mean_drift_m
        );
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_robot_with_its_own_parameters_trains_and_is_compared_with_the_cascade() {
        let dir = std::env::temp_dir().join(format!(
            "epersist-example-robot-params-{}",
            std::process::id()
        ));
        let _ = std::fs::remove_dir_all(&dir);
        let (learned, pid) = run(8_192, &dir, true).unwrap();
        assert_eq!((learned.episodes, pid.episodes), (20, 20));
        // The shipped cascade holds the heavier robot too (the learned one needs its full budget).
        assert_eq!(pid.success_rate, 1.0, "{pid:?}");
        let ck = epersist_config::upgrade::load(&dir.join("best.safetensors")).unwrap();
        let cfg: TrainConfig = serde_json::from_value(ck.meta.config).unwrap();
        assert_eq!(cfg.sim.robot.pendulum_mass, 0.090);
        let _ = std::fs::remove_dir_all(&dir);
    }
}
