//! System identification end to end: the simulated robot, with parameters away from the defaults
//! and its IMU's noise and bias, recorded through a pseudo-terminal by the same capture code a
//! real robot's USB serial port gets, then fitted; and the logs a fit must refuse.

use epersist_config::train::{EnvName, TrainConfig};
use epersist_sysid::capture::sim_port::{self, SimFaults, SimPort};
use epersist_sysid::capture::{CapturePlan, Captured, capture};
use epersist_sysid::fit::{self, Param};
use epersist_sysid::log::CaptureLog;
use epersist_sysid::model::{Model, Predictor};
use epersist_sysid::{self as sysid};

/// The synthetic robot: CoM heights +30 %, stall torque −25 %, dead zone 0.3 (the defaults: 0.2),
/// one tick of latency more than the defaults' 0.
fn perturbed() -> epersist_robot::RobotEnvConfig {
    let mut cfg = TrainConfig::defaults_for(EnvName::Twsbr).sim;
    cfg.randomize.enabled = false;
    cfg.robot.body_com_height *= 1.3;
    cfg.robot.pendulum_height *= 1.3;
    cfg.robot.motor_stall_torque *= 0.75;
    cfg.robot.motor_dead_zone = 0.3;
    cfg.latency_ticks += 1;
    assert!(cfg.imu.noise, "the synthetic robot's IMU has noise");
    cfg
}

/// The simulated robot's speed-up over real time (its clock stops while the host is quiet, so a
/// loaded machine does not end the excitation).
const SPEED: f64 = 10.0;

/// `seconds` of `cfg`'s simulated robot (IMU unit `seed`) excited at ±`amplitude`, captured
/// through the pty.
fn record(
    cfg: &epersist_robot::RobotEnvConfig,
    seconds: f64,
    amplitude: f32,
    seed: u64,
) -> Captured {
    record_with(cfg, seconds, amplitude, seed, SimFaults::default()).unwrap()
}

/// [`record`] from a simulated robot showing `faults`: the capture's result.
fn record_with(
    cfg: &epersist_robot::RobotEnvConfig,
    seconds: f64,
    amplitude: f32,
    seed: u64,
    faults: SimFaults,
) -> anyhow::Result<Captured> {
    let sim = SimPort::spawn_with_faults(cfg, seed, SPEED, faults).unwrap();
    let mut port = sim_port::open(sim.path(), 115_200).unwrap();
    let plan = CapturePlan {
        seconds,
        amplitude,
        seed: seed as u32,
        tick_hz: 200,
        arm_timeout_s: 30.0,
        link_timeout_ticks: 200,
    };
    let c = capture(port.as_mut(), &plan, |_| {});
    drop(port);
    sim.finish().unwrap();
    c
}

fn predictor(log: &CaptureLog) -> Predictor {
    let cfg = TrainConfig::defaults_for(EnvName::Twsbr).sim;
    let contract =
        epersist_robot::loop_config(&cfg, epersist_firmware::defaults::SHIPPED_GAINS).unwrap();
    Predictor::new(log, &contract, cfg.robot.battery_voltage)
}

#[test]
fn a_capture_through_a_pty_then_a_fit_recovers_the_perturbed_robot() {
    assert_the_fit_recovers(&perturbed(), 3);
}

#[test]
fn a_fit_recovers_a_dead_zone_below_the_firmwares_compensation() {
    // Dead zone −30 % (0.14) under the firmware's 0.2: every non-zero command turns the wheels,
    // and the wheels' speed-dependent torque, not a dead band, carries the no-load speed.
    let mut truth = perturbed();
    truth.robot.motor_dead_zone = 0.14;
    assert_the_fit_recovers(&truth, 6);
}

/// 60 s of `truth` (IMU unit `seed`) through the pty, fitted from the defaults: every parameter
/// identified, within 10 % of the truth (latency exact), σ under 10 %, the held-out error cut
/// five-fold.
fn assert_the_fit_recovers(truth: &epersist_robot::RobotEnvConfig, seed: u64) {
    let c = record(truth, 60.0, 0.15, seed);
    assert_eq!(c.garbled, 0);
    assert_eq!(
        c.log.lost_frames(),
        0,
        "the simulated board waits for the host"
    );
    assert!((c.log.seconds() - 60.0).abs() < 0.01, "{}", c.log.seconds());
    assert!(c.fell_at.is_none());
    assert!(c.log.rows.iter().all(|r| r.frame.excitation.abs() == 0.15));
    // The CSV the command writes reads back to the same log.
    let log = CaptureLog::from_csv(&c.log.to_csv(), "synthetic.csv").unwrap();
    assert!(log == c.log, "the CSV does not read back to the log");
    let log = sysid::usable(&log, "synthetic.csv").unwrap();

    let defaults = TrainConfig::defaults_for(EnvName::Twsbr).sim;
    let start = Model {
        params: defaults.robot.clone(),
        latency: defaults.latency_ticks,
        pitch_offset: 0.0,
    };
    let p = predictor(&log);
    let f = fit::fit(&p, &start, &Param::ALL, 0..=4).unwrap();
    assert_eq!(
        f.model.latency, truth.latency_ticks,
        "{:?}",
        f.latency_costs
    );
    let truth_model = Model {
        params: truth.robot.clone(),
        latency: truth.latency_ticks,
        pitch_offset: 0.0,
    };
    for e in &f.estimates {
        println!(
            "{:<20} start {:.4} fitted {:.4} ± {:.4} truth {:.4}",
            e.param.key(),
            e.start,
            e.value,
            e.sigma,
            e.param.value(&truth_model)
        );
        assert!(e.identified, "{e:?}");
        if e.param == Param::PitchOffset {
            // The IMU unit's accelerometer bias: not a simulator parameter, so no truth to
            // compare; it must be determined.
            assert!(e.sigma < fit::MAX_OFFSET_SIGMA_DEG);
            continue;
        }
        let t = e.param.value(&truth_model);
        assert!(
            (e.value - t).abs() < 0.10 * t,
            "{}: fitted {} vs truth {t}",
            e.param.key(),
            e.value
        );
        assert!(e.sigma < 0.10 * e.value, "{}: σ {}", e.param.key(), e.sigma);
    }
    assert!(
        f.held_out_after < 0.2 * f.held_out_before,
        "held-out error {} → {}",
        f.held_out_before,
        f.held_out_after
    );
}

#[test]
fn a_log_without_excitation_or_of_a_fallen_robot_is_refused_with_the_reason() {
    let c = record(&perturbed(), 12.0, 0.15, 4);
    let mut quiet = c.log.clone();
    for r in &mut quiet.rows {
        r.frame.excitation = 0.0;
    }
    let e = format!("{:#}", sysid::usable(&quiet, "quiet.csv").unwrap_err());
    assert!(e.contains("excitation was on for 0 %"), "{e}");
    assert!(e.contains("cannot be identified"), "{e}");
    let mut fell = c.log.clone();
    fell.rows[800].frame.pitch_deg = 47.0;
    let e = format!("{:#}", sysid::usable(&fell, "fell.csv").unwrap_err());
    assert!(
        e.contains("fell.csv:803: the robot fell (pitch 47.0°) after 4.0 s"),
        "{e}"
    );
    let short = CaptureLog {
        rows: c.log.rows[..1000].to_vec(),
        ..c.log.clone()
    };
    let e = format!("{:#}", sysid::usable(&short, "short.csv").unwrap_err());
    assert!(e.contains("5.0 s of log; a fit needs at least 10 s"), "{e}");
}

#[test]
fn a_parameter_the_log_does_not_carry_is_named_not_fitted() {
    // Asked to fit the no-load speed and the dead zone on a log whose excitation is too small to
    // move the duty (±0.001), the fit must say it cannot, not print a number.
    let mut cfg = perturbed();
    cfg.robot.motor_dead_zone = 0.2;
    let c = record(&cfg, 20.0, 0.001, 5);
    let log = sysid::usable(&c.log, "tiny.csv").unwrap();
    let defaults = TrainConfig::defaults_for(EnvName::Twsbr).sim;
    let start = Model {
        params: defaults.robot.clone(),
        latency: 1,
        pitch_offset: 0.0,
    };
    let f = fit::fit(
        &predictor(&log),
        &start,
        &[Param::NoLoadSpeed, Param::DeadZone],
        1..=1,
    )
    .unwrap();
    assert!(
        f.estimates.iter().any(|e| !e.identified),
        "{:?}",
        f.estimates
    );
    // What is not identified keeps its start value in the fitted model.
    for e in f.estimates.iter().filter(|e| !e.identified) {
        assert_eq!(e.param.value(&f.model), e.start);
    }
}

#[test]
fn a_capture_whose_excitation_ended_early_or_whose_robot_restarted_is_refused() {
    let cfg = perturbed();
    // The link drops the host's bytes after 5 s: the robot's dead-man timeout ends the
    // excitation a second later, and the log is refused rather than kept with a gap in it.
    let deaf = SimFaults {
        deaf_after_ticks: Some(1_000),
        ..SimFaults::default()
    };
    let e = format!("{:#}", record_with(&cfg, 20.0, 0.15, 1, deaf).unwrap_err());
    assert!(e.contains("ended the excitation"), "{e}");
    // The robot restarts with the link up: it answers the keep-alive but sends no frames, and
    // the capture says so instead of waiting for ever.
    let restart = SimFaults {
        restart_after_ticks: Some(1_000),
        ..SimFaults::default()
    };
    let e = format!(
        "{:#}",
        record_with(&cfg, 20.0, 0.15, 1, restart).unwrap_err()
    );
    assert!(
        e.contains("sent no log frame") && e.contains("restarted"),
        "{e}"
    );
}
