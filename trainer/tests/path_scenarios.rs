//! `eval --scenario square|eight`: the firmware's path follower drives the simulated robot, and
//! the path metrics measure the true and the estimated trajectory against the path.

use epersist_evaluation::envs::Scenario;
use epersist_trainer::cmd::eval::{EvalArgs, eval};

mod common;
use common::{reference_policy, root};

/// On the nominal robot (the loop's model matches it; IMU noise on), the reference policy and
/// the PID cascade with the speed-following gains complete both paths upright, within the
/// bounds the path work set: the true cross-track error RMS ≤ 0.10 m and at most 0.25 m, the
/// follower's own (its estimate against the path) RMS ≤ 0.05 m.
#[test]
fn the_policy_and_the_speed_pid_complete_both_paths_on_the_nominal_robot() {
    // The follower slows at corners: the square's 4 m take longer than 40 s at 0.1 m/s, the
    // eight's 6.2 m longer than 60 s (measured: 43–46 s and 63–64 s).
    for (scenario, fastest) in [(Scenario::Square, 40.0), (Scenario::Eight, 60.0)] {
        let plots = std::env::temp_dir().join(format!(
            "epersist-path-plot-{}-{}",
            std::process::id(),
            scenario.name()
        ));
        let _ = std::fs::remove_dir_all(&plots);
        let args = EvalArgs {
            scenario: Some(scenario),
            episodes: 3,
            nominal: true,
            control: Some(root().join("configs/control-speed.toml")),
            plot: Some(plots.clone()),
            ..EvalArgs::new(&[&reference_policy(), "pid"])
        };
        let r = eval(&args).unwrap();
        // The top view: the path, and each controller's true and estimated trajectory.
        assert_eq!(
            &std::fs::read(plots.join("path.png")).unwrap()[..4],
            b"\x89PNG"
        );
        let svg = std::fs::read_to_string(plots.join("path.svg")).unwrap();
        assert!(svg.contains("Top view") && svg.contains("pid, its estimate"));
        let _ = std::fs::remove_dir_all(&plots);
        for c in &r.controllers {
            let p = c.path.expect("a path scenario reports path metrics");
            let what = format!("{} on {}: {p:?}", c.name, scenario.name());
            assert_eq!(c.success_rate, 1.0, "{what}");
            assert_eq!(p.completed_rate, 1.0, "{what}");
            assert!(
                p.cross_track_rms_m <= 0.10 && p.cross_track_max_m <= 0.25,
                "{what}"
            );
            assert!(p.follower_rms_m <= 0.05, "{what}");
            let t = p.time_s.unwrap();
            assert!(t > fastest && t < 1.5 * fastest, "{what}");
            // Drift is measured from the path's end, where the command put the robot.
            assert!(c.drift_m < 0.1, "{what}");
        }
    }
}

/// The shipped PID gains, which do not follow speed well, fall on the square in most episodes
/// even on the nominal robot (measured: 11 of 20) and complete few: the scenario tells a
/// controller that cannot drive a path from one that can.
#[test]
fn the_shipped_pid_falls_on_the_square_and_rarely_completes_it() {
    let args = EvalArgs {
        scenario: Some(Scenario::Square),
        episodes: 20,
        nominal: true,
        ..EvalArgs::new(&["pid"])
    };
    let r = eval(&args).unwrap();
    let pid = &r.controllers[0];
    let completed = pid.path.unwrap().completed_rate;
    assert!(
        pid.success_rate < 0.8 && completed < 0.8,
        "upright in {}, completed {completed}",
        pid.success_rate
    );
}

/// A path needs its time and a robot: a short `--duration` is refused, as are `--nominal` and a
/// path on an environment without the robot.
#[test]
fn a_path_scenario_refuses_a_short_episode_and_a_non_robot_environment() {
    let short = EvalArgs {
        scenario: Some(Scenario::Eight),
        duration: Some(30.0),
        ..EvalArgs::new(&["pid"])
    };
    let e = format!("{:#}", eval(&short).unwrap_err());
    assert!(e.contains("--scenario eight lasts 120 s"), "{e}");
    let cartpole = EvalArgs {
        env: Some(epersist_config::train::EnvName::Cartpole),
        nominal: true,
        ..EvalArgs::new(&[])
    };
    let e = format!("{:#}", eval(&cartpole).unwrap_err());
    assert!(e.contains("--nominal"), "{e}");
    let cartpole_path = EvalArgs {
        env: Some(epersist_config::train::EnvName::Cartpole),
        scenario: Some(Scenario::Square),
        episodes: 1,
        ..EvalArgs::new(&["pid"])
    };
    let e = format!("{:#}", eval(&cartpole_path).unwrap_err());
    assert!(e.contains("robot environment"), "{e}");
    // The planar model cannot turn: it would drive straight off any path.
    let wheeled = EvalArgs {
        env: Some(epersist_config::train::EnvName::Wheeled),
        scenario: Some(Scenario::Eight),
        episodes: 1,
        ..EvalArgs::new(&["pid"])
    };
    let e = format!("{:#}", eval(&wheeled).unwrap_err());
    assert!(e.contains("cannot turn"), "{e}");
}
