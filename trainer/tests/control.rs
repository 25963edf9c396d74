//! Classical control and the PID-versus-RL comparison: the acceptance runs of the controllers
//! issue, the encoderless speed estimate, and the refusals.

use std::path::PathBuf;

use epersist_control::controllers::ControlConfig;
use epersist_env::Env;
use epersist_evaluation::envs::Scenario;
use epersist_firmware::Balance;
use epersist_robot::imu::ImuParams;
use epersist_robot::loop_config::speed_estimator_config;
use epersist_robot::{RobotEnvConfig, TwsbrEnv};
use epersist_trainer::cmd::eval::{EvalArgs, eval, fall_note};
use epersist_trainer::cmd::tune_pid::{TuneArgs, tune};

mod common;
use common::{Scratch, reference_policy, root};

/// This test's scratch directory: a fresh path, not created, removed when the test passes.
fn tmp(name: &str) -> Scratch {
    Scratch::unmade("control", name)
}

/// The robot the training defaults simulate (the reversal band included).
fn training_sim() -> RobotEnvConfig {
    epersist_config::train::TrainConfig::defaults_for(epersist_config::train::EnvName::Twsbr).sim
}

#[test]
fn tuned_pid_and_lqr_hold_all_50_randomised_episodes_and_fig6_comes_out_of_one_call() {
    let plots = tmp("fig6");
    let csv = plots.join("metrics.csv");
    let policy = reference_policy();
    let args = EvalArgs {
        plot: Some(plots.to_path_buf()),
        csv: Some(csv.clone()),
        json: true,
        ..EvalArgs::new(&["pid", "lqr", &policy])
    };
    let r = eval(&args).unwrap();
    // The training distribution: randomised robot, IMU noise and residual offsets, ±10° starts.
    assert_eq!(r.episodes, 50);
    for c in &r.controllers[..2] {
        assert_eq!(c.success_rate, 1.0, "{} fell: {c:?}", c.name);
        let settle = c.metrics.settling_time_s.unwrap();
        assert!(settle > 0.0 && settle < 10.0, "{}: {settle}", c.name);
    }
    let v = serde_json::to_value(&r).unwrap();
    for k in [
        "success_rate",
        "settling_time_s",
        "overshoot_deg",
        "oscillations",
        "distance_m",
        "effort",
        "smoothness",
        "duty_smoothness",
        "rms_pitch_deg",
    ] {
        assert!(v["controllers"][0].get(k).is_some(), "JSON lacks {k}");
    }
    for f in ["fig6.png", "fig6.svg", "fig6.csv"] {
        let bytes = std::fs::read(plots.join(f)).unwrap();
        assert!(bytes.len() > 1000, "{f} is {} bytes", bytes.len());
    }
    assert_eq!(
        &std::fs::read(plots.join("fig6.png")).unwrap()[..4],
        b"\x89PNG"
    );
    let svg = std::fs::read_to_string(plots.join("fig6.svg")).unwrap();
    assert!(svg.contains("<svg") && svg.contains("lqr"));
    // A top view is a path scenario's only.
    assert!(!plots.join("path.png").exists());
    let table = std::fs::read_to_string(&csv).unwrap();
    assert_eq!(table.lines().count(), 4, "{table}");
    let traces = std::fs::read_to_string(plots.join("fig6.csv")).unwrap();
    // One episode of 10 s at 100 decisions/s per controller that stays up, plus the start.
    assert!(traces.lines().filter(|l| l.starts_with("\"pid\"")).count() == 1001);
    // Each sample's motor duties: off, or past the compensated dead zone (0.2) and at most 1.
    assert!(traces.starts_with("controller,t_s,pitch_deg,position_m,u,duty_left,duty_right\n"));
    for line in traces.lines().skip(1) {
        for d in line.rsplit(',').take(2) {
            let d: f64 = d.parse().unwrap();
            assert!(
                d == 0.0 || (0.2 - 1e-6..=1.0 + 1e-6).contains(&d.abs()),
                "{line}"
            );
        }
    }
}

#[test]
fn the_paper_gains_and_a_push_scenario_run() {
    let args = EvalArgs {
        episodes: 8,
        scenario: Some(Scenario::Push),
        ..EvalArgs::new(&["pid", "pid:paper", "lqr"])
    };
    let r = eval(&args).unwrap();
    assert_eq!(r.controllers.len(), 3);
    assert_eq!(r.controllers[0].success_rate, 1.0);
    assert_eq!(r.controllers[2].success_rate, 1.0);
    // Metrics count from the push at 2 s: settling takes a measurable time after it.
    assert!(r.controllers[0].metrics.settling_time_s.unwrap() > 0.05);
}

#[test]
fn unknown_controllers_bad_checkpoints_and_wrong_environments_are_refused() {
    let e = format!("{:#}", eval(&EvalArgs::new(&["pdi"])).unwrap_err());
    assert!(e.contains("unknown controller `pdi`"), "{e}");
    let bad = tmp("bad");
    std::fs::create_dir_all(&bad).unwrap();
    let file = bad.join("corrupt.safetensors");
    std::fs::write(&file, b"not a checkpoint").unwrap();
    let e = format!(
        "{:#}",
        eval(&EvalArgs::new(&["pid", file.to_str().unwrap()])).unwrap_err()
    );
    assert!(e.contains("corrupt.safetensors"), "{e}");
    let args = EvalArgs {
        env: Some(epersist_config::train::EnvName::Cartpole),
        ..EvalArgs::new(&["lqr"])
    };
    let e = format!("{:#}", eval(&args).unwrap_err());
    assert!(e.contains("robot environments"), "{e}");
    let args = EvalArgs {
        plot_episode: 50,
        ..EvalArgs::new(&["pid"])
    };
    assert!(format!("{:#}", eval(&args).unwrap_err()).contains("--plot-episode"));
}

#[test]
fn the_shipped_control_file_equals_the_defaults_and_bad_files_name_the_key() {
    let c = ControlConfig::load(&root().join("configs/control.toml")).unwrap();
    assert_eq!(c, ControlConfig::default());
    let dir = tmp("cfg");
    std::fs::create_dir_all(&dir).unwrap();
    let f = dir.join("c.toml");
    std::fs::write(&f, "[pid]\nkq = 1.0\n").unwrap();
    let e = format!("{:#}", ControlConfig::load(&f).unwrap_err());
    assert!(e.contains("kq"), "{e}");
    std::fs::write(&f, "[lqr]\nr = -1.0\n").unwrap();
    let e = format!("{:#}", ControlConfig::load(&f).unwrap_err());
    assert!(e.contains("lqr.r"), "{e}");
    // A tuned loop's reversal band is read, bounded, and carried into the loop the gains run on.
    let hold = std::fs::read_to_string(root().join("configs/control-hold.toml")).unwrap();
    let banded = hold.replace("[tuned_on]\n", "[tuned_on]\nreversal_band = 0.2\n");
    std::fs::write(&f, &banded).unwrap();
    let c = ControlConfig::load(&f).unwrap();
    let tuned = c.tuned_on.unwrap();
    let contract = tuned
        .loop_config(&RobotEnvConfig::default(), c.pid.gains())
        .unwrap();
    assert_eq!(contract.actuation.reversal_band(), 0.2);
    std::fs::write(
        &f,
        banded.replace("reversal_band = 0.2", "reversal_band = 0.7"),
    )
    .unwrap();
    let e = format!("{:#}", ControlConfig::load(&f).unwrap_err());
    assert!(e.contains("tuned_on.reversal_band"), "{e}");
    // Without one (the shipped hold file) the loop has none.
    let c = ControlConfig::load(&root().join("configs/control-hold.toml")).unwrap();
    let contract = c
        .tuned_on
        .unwrap()
        .loop_config(&RobotEnvConfig::default(), c.pid.gains())
        .unwrap();
    assert_eq!(contract.actuation.reversal_band(), 0.0);
}

#[test]
fn the_encoderless_speed_estimate_tracks_the_true_speed() {
    let cfg = RobotEnvConfig {
        imu: ImuParams {
            noise: false,
            ..ImuParams::default()
        },
        ..RobotEnvConfig::default()
    };
    let mut env = TwsbrEnv::new(cfg.clone()).unwrap();
    let dt = cfg.control_dt * cfg.decision_ticks as f32;
    let mut b = Balance::new(
        ControlConfig::default().pid.gains(),
        speed_estimator_config(&cfg.robot),
        dt,
    )
    .unwrap();
    let mut obs = vec![0.0; env.observation_space().dim()];
    env.reset_with_pitch(Some(1), 8f32.to_radians(), &mut obs)
        .unwrap();
    let (mut err2, mut speed2) = (0.0f64, 0.0f64);
    for _ in 0..300 {
        let u = b.update(obs[0], obs[1]);
        env.step(&[u], &mut obs).unwrap();
        let truth = f64::from(env.truth().speed);
        err2 += (f64::from(b.estimator().speed()) - truth).powi(2);
        speed2 += truth * truth;
    }
    // The recovery from 8° moves the robot; the estimate follows it within a third of its size.
    let rel = (err2 / speed2).sqrt();
    assert!(speed2 / 300.0 > 1e-4, "the robot hardly moved");
    assert!(rel < 0.35, "relative RMS speed error {rel}");
}

#[test]
fn tune_pid_is_seeded_and_writes_a_loadable_control_file() {
    let dir = tmp("tune");
    let run = |name: &str, scenarios: &[Scenario]| {
        let out = dir.join(name);
        let args = TuneArgs {
            seed: 5,
            episodes: 4,
            random: 3,
            local: 2,
            env: Some(epersist_config::train::EnvName::Twsbr),
            out: out.clone(),
            control: None,
            config: None,
            sets: Vec::new(),
            scenarios: scenarios.to_vec(),
            no_regression: false,
            search_estimator: false,
            drift_weight: 1.0,
            duration: None,
        };
        let r = tune(&args).unwrap();
        (r.cost, ControlConfig::load(&out).unwrap())
    };
    let (cost_a, a) = run("a.toml", &[]);
    let (cost_b, b) = run("b.toml", &[]);
    assert_eq!((cost_a, &a), (cost_b, &b));
    // The file records the loop the gains were tuned on: the training defaults' (the reversal
    // band included).
    assert_eq!(
        a.tuned_on,
        Some(epersist_control::controllers::TunedLoop::of(&training_sim()))
    );
    // And how the search ran, so the file can be made again; a key it does not know is refused.
    let with = a.tuned_with.clone().expect("tune-pid records its settings");
    assert_eq!(
        (with.seed, with.episodes, with.random, with.local),
        (5, 4, 3, 2)
    );
    assert_eq!(with.scenarios, ["tilt10"]);
    assert_eq!(with.env, epersist_config::train::EnvName::Twsbr);
    assert_eq!((with.config, with.control), (None, None));
    assert_eq!((with.drift_weight, with.duration), (1.0, None));
    let text = std::fs::read_to_string(dir.join("a.toml")).unwrap();
    let odd = dir.join("odd.toml");
    std::fs::write(&odd, text.replace("drift_weight", "drift_wieght")).unwrap();
    let e = format!("{:#}", ControlConfig::load(&odd).unwrap_err());
    assert!(e.contains("drift_wieght"), "{e}");
    // The default scenario is the tilt the shipped gains were tuned on; a speed track added is
    // scored too (its own 20 s episodes), and changes the search.
    assert_eq!(run("c.toml", &[Scenario::Tilt10]), (cost_a, a));
    let (cost_d, _) = run("d.toml", &[Scenario::Tilt10, Scenario::Track]);
    assert!(
        cost_d.is_finite() && cost_d != cost_a,
        "{cost_d} vs {cost_a}"
    );
    // A control file is never overwritten, and the refusal comes before anything else (even
    // before the start file is read: this one does not exist).
    let kept = std::fs::read(dir.join("a.toml")).unwrap();
    let args = TuneArgs {
        seed: 6,
        episodes: 4,
        random: 3,
        local: 2,
        env: Some(epersist_config::train::EnvName::Twsbr),
        out: dir.join("a.toml"),
        control: Some(dir.join("no-such-start.toml")),
        config: None,
        sets: Vec::new(),
        scenarios: Vec::new(),
        no_regression: false,
        search_estimator: false,
        drift_weight: 1.0,
        duration: None,
    };
    let e = format!("{:#}", tune(&args).unwrap_err());
    assert!(e.contains("does not overwrite a control file"), "{e}");
    assert_eq!(std::fs::read(dir.join("a.toml")).unwrap(), kept);
    // An asked-for episode length a scenario cannot run in is refused, as `eval` refuses it,
    // not quietly lengthened.
    let short = TuneArgs {
        out: dir.join("short.toml"),
        control: None,
        scenarios: vec![Scenario::Track],
        duration: Some(10.0),
        ..args.clone()
    };
    let e = format!("{:#}", tune(&short).unwrap_err());
    assert!(e.contains("--scenario track lasts 20 s"), "{e}");
    assert!(!dir.join("short.toml").exists());
    // The shipped gains are candidate 0, so the result is never worse than them on this set.
    assert!(cost_a.is_finite());
}

#[test]
fn tune_pid_no_regression_keeps_to_gains_at_least_as_good_as_the_start_on_every_measure() {
    let dir = tmp("tune-no-regression");
    let run = |name: &str, no_regression: bool| {
        tune(&TuneArgs {
            seed: 2,
            episodes: 4,
            random: 6,
            local: 0,
            env: Some(epersist_config::train::EnvName::Twsbr),
            out: dir.join(name),
            control: None,
            config: None,
            sets: Vec::new(),
            scenarios: vec![Scenario::Tilt10, Scenario::Push],
            no_regression,
            search_estimator: false,
            drift_weight: 1.0,
            duration: None,
        })
        .unwrap()
    };
    // On the defaults the shipped gains run on their own loop: candidate 0 falls short of
    // itself by nothing, so a result is always found and no measure is reported worse.
    let kept = run("kept.toml", true);
    assert!(kept.regressions.is_empty(), "{:?}", kept.regressions);
    // On one candidate pool (no local phase), the plain search takes the lowest cost and the
    // constrained one the lowest among those that hold every measure: never lower.
    let plain = run("plain.toml", false);
    assert!(kept.cost >= plain.cost, "{} vs {}", kept.cost, plain.cost);
}

#[test]
fn tune_pid_search_estimator_tunes_the_loops_time_constant_and_records_it() {
    let dir = tmp("tune-estimator");
    // A start that cannot balance (a tenth of the shipped pitch gains), so a random candidate,
    // with its random estimator scale, wins.
    let mut weak = ControlConfig::default();
    weak.pid.kp *= 0.1;
    weak.pid.kd *= 0.1;
    std::fs::create_dir_all(&dir).unwrap();
    let start = dir.join("weak.toml");
    std::fs::write(&start, toml::to_string(&weak).unwrap()).unwrap();
    let run = |name: &str, search_estimator: bool| {
        let out = dir.join(name);
        let r = tune(&TuneArgs {
            seed: 3,
            episodes: 3,
            random: 6,
            local: 2,
            env: Some(epersist_config::train::EnvName::Twsbr),
            out: out.clone(),
            control: Some(start.clone()),
            config: None,
            sets: Vec::new(),
            scenarios: Vec::new(),
            no_regression: false,
            search_estimator,
            drift_weight: 1.0,
            duration: None,
        })
        .unwrap();
        (r, ControlConfig::load(&out).unwrap())
    };
    let model = speed_estimator_config(&RobotEnvConfig::default().robot);
    // Off, the loop is the configuration's.
    let (plain, file) = run("plain.toml", false);
    assert_eq!(plain.estimator_time_constant_scale, 1.0);
    assert_eq!(file.tuned_on.unwrap().estimator, model);
    // On, the scale is searched (log-uniform over 0.3–3 at random) and the control file's loop
    // runs the estimator it was scored with; a policy trained with the same scale shares it.
    let (searched, file) = run("searched.toml", true);
    let scale = searched.estimator_time_constant_scale;
    assert!(scale != 1.0 && (0.05..=20.0).contains(&scale), "{scale}");
    let sim = RobotEnvConfig {
        estimator_time_constant_scale: scale,
        ..training_sim()
    };
    assert_eq!(
        file.tuned_on.unwrap(),
        epersist_control::controllers::TunedLoop::of(&sim)
    );
    assert_eq!(
        file.tuned_on.unwrap().estimator.time_constant,
        model.time_constant * scale
    );
}

#[test]
fn the_loop_contract_carries_the_shipped_gains_and_the_table_1_estimator() {
    use epersist_firmware::defaults::SHIPPED_GAINS;
    assert_eq!(ControlConfig::default().pid.gains(), SHIPPED_GAINS);
    let sim = epersist_robot::RobotEnvConfig::default();
    let contract = epersist_robot::loop_config(&sim, SHIPPED_GAINS).unwrap();
    assert_eq!(contract.estimator, speed_estimator_config(&sim.robot));
    assert_eq!(contract.gains, SHIPPED_GAINS);
}

#[test]
fn the_estimator_time_constant_scale_shortens_the_loops_estimate_and_is_carried() {
    use epersist_firmware::defaults::SHIPPED_GAINS;
    let model = speed_estimator_config(&RobotEnvConfig::default().robot);
    let sim = RobotEnvConfig {
        estimator_time_constant_scale: 0.5,
        ..RobotEnvConfig::default()
    };
    // The contract (what a checkpoint stores and the exporter hands the chip) and a tuned
    // PID's loop both run the scaled estimate; the no-load speed stays the model's.
    let contract = epersist_robot::loop_config(&sim, SHIPPED_GAINS).unwrap();
    assert_eq!(contract.estimator.time_constant, 0.5 * model.time_constant);
    assert_eq!(contract.estimator.full_speed, model.full_speed);
    let tuned = epersist_control::controllers::TunedLoop::of(&sim);
    assert_eq!(tuned.estimator, contract.estimator);
    // At its default the setting is not written, so configurations (and the checkpoints that
    // store them) are the bytes they were before it existed; set, it is.
    let written = |c: &RobotEnvConfig| serde_json::to_string(c).unwrap();
    assert!(!written(&RobotEnvConfig::default()).contains("estimator_time_constant_scale"));
    assert!(written(&sim).contains("\"estimator_time_constant_scale\":0.5"));
    let back: RobotEnvConfig = serde_json::from_str(&written(&sim)).unwrap();
    assert_eq!(back, sim);
    // A scale that cannot be a time constant is refused by its key.
    for bad in ["0", "-1", "nan", "21"] {
        let e = epersist_config::train::resolve(
            None,
            &[format!("sim.estimator_time_constant_scale={bad}")],
            None,
            epersist_config::train::EnvName::Twsbr,
        )
        .unwrap_err()
        .to_string();
        assert!(
            e.contains("sim.estimator_time_constant_scale"),
            "{bad}: {e}"
        );
    }
    let ok = epersist_config::train::resolve(
        None,
        &["sim.estimator_time_constant_scale=0.613".into()],
        None,
        epersist_config::train::EnvName::Twsbr,
    )
    .unwrap();
    assert_eq!(ok.sim.estimator_time_constant_scale, 0.613);
}

#[test]
fn the_track_scenario_commands_speed_through_the_firmware_loop_and_scores_the_tracking() {
    let args = EvalArgs {
        scenario: Some(Scenario::Track),
        episodes: 3,
        ..EvalArgs::new(&["lqr", &reference_policy()])
    };
    let r = eval(&args).unwrap();
    let lqr = &r.controllers[0];
    let policy = &r.controllers[1];
    // The commands reach the loop: LQR (on the loop's tracking errors) and the policy (which
    // observes the command) follow them; the policy more closely (docs/results/2026-12-24-pid-vs-rl.md).
    let (e_lqr, e_policy) = (
        lqr.metrics.speed_rms_error_mps.unwrap(),
        policy.metrics.speed_rms_error_mps.unwrap(),
    );
    assert!(
        e_policy < e_lqr && e_policy < 0.06,
        "lqr {e_lqr} vs policy {e_policy}"
    );
    // The track takes the robot 0.6 m forward: a policy that follows it has not drifted, so
    // drift is measured from where the command put it (about 0.08 m), not from the start.
    assert!(
        policy.drift_m < 0.3,
        "drift {} from the commanded path",
        policy.drift_m
    );
    // The default scenario holds the command at zero: no tracking score.
    let args = EvalArgs {
        episodes: 2,
        ..EvalArgs::new(&["pid"])
    };
    assert_eq!(
        eval(&args).unwrap().controllers[0]
            .metrics
            .speed_rms_error_mps,
        None
    );
    let args = EvalArgs {
        scenario: Some(Scenario::Track),
        duration: Some(10.0),
        ..EvalArgs::new(&["pid"])
    };
    assert!(format!("{:#}", eval(&args).unwrap_err()).contains("at least"));
}

#[test]
fn eval_set_simulates_another_robot_with_the_controllers_made_for_the_nominal_one() {
    let weak = EvalArgs {
        episodes: 4,
        sets: vec!["sim.robot.motor_stall_torque=0.004".into()],
        ..EvalArgs::new(&["pid"])
    };
    let fell = eval(&weak).unwrap();
    assert_eq!(fell.controllers[0].success_rate, 0.0);
    // Its means end with its falls, and eval says so.
    let note = fall_note(&fell).unwrap();
    assert!(
        note.contains("pid in 4 of 4 episodes") && note.contains("end with its fall"),
        "{note}"
    );
    let nominal = EvalArgs {
        episodes: 4,
        ..EvalArgs::new(&["pid"])
    };
    let upright = eval(&nominal).unwrap();
    assert_eq!(upright.controllers[0].success_rate, 1.0);
    assert_eq!(fall_note(&upright), None);
    for (set, key) in [
        ("agent.gamma=0.5", "agent.gamma"),
        ("sim.robot.body_mass=1e30", "sim.robot.body_mass"),
        ("sim.robot.nothing=1", "sim.robot.nothing"),
    ] {
        let args = EvalArgs {
            episodes: 1,
            sets: vec![set.into()],
            ..EvalArgs::new(&["pid"])
        };
        let e = format!("{:#}", eval(&args).unwrap_err());
        assert!(e.contains(key), "{set}: {e}");
    }
}

/// The position-holding PID (`configs/control-hold.toml`) drifts within LQR's + 0.05 m over
/// 30 s from ±10°, where the shipped gains drift several times as far: the reference the
/// learned controller's smoothness is compared with at equal position holding.
#[test]
fn the_position_holding_pid_drifts_no_more_than_lqr_and_the_shipped_pid_does() {
    let run = |control: Option<PathBuf>| {
        let args = EvalArgs {
            scenario: Some(Scenario::Tilt10),
            episodes: 10,
            duration: Some(30.0),
            seed: 1,
            control,
            ..EvalArgs::new(&["pid", "lqr"])
        };
        eval(&args).unwrap()
    };
    let hold = run(Some(root().join("configs/control-hold.toml")));
    let shipped = run(None);
    let (pid, lqr) = (&hold.controllers[0], &hold.controllers[1]);
    assert_eq!(pid.success_rate, 1.0);
    assert!(
        pid.drift_m <= lqr.drift_m + 0.05,
        "hold {} vs lqr {}",
        pid.drift_m,
        lqr.drift_m
    );
    assert!(
        shipped.controllers[0].drift_m > 2.0 * pid.drift_m,
        "shipped {} vs hold {}",
        shipped.controllers[0].drift_m,
        pid.drift_m
    );
}

#[test]
fn a_track_scenario_on_ten_second_episodes_runs_its_whole_twenty_second_profile() {
    // Training's own evaluation runs `track` on its 10 s episodes (`eval.track_episodes`).
    let cfg = training_sim();
    assert_eq!(cfg.episode_seconds, 10.0);
    let proto = TwsbrEnv::new(cfg).unwrap();
    let ck = epersist_checkpoint::Checkpoint::load(&common::reference()).unwrap();
    let policy = epersist_checkpoint::Policy::from_checkpoint(&ck).unwrap();
    let make = || proto.clone();
    let track =
        epersist_evaluation::episodes::run_scenario(make, &policy, &[1, 2], Some(Scenario::Track))
            .unwrap();
    for r in &track {
        assert!(!r.terminated, "{r:?}");
        assert_eq!(r.len, 2_000, "20 s of 10 ms decisions");
        assert!(r.metrics.speed_rms_error_mps.unwrap() < 0.05);
    }
    // The environment's own episodes keep their configured length.
    let own = epersist_evaluation::episodes::run_episodes(make, &policy, &[1]).unwrap();
    assert_eq!(own[0].len, 1_000);
}
