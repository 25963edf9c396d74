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
        assert!(
            e.sigma_stat < 0.10 * e.value,
            "{}: statistical σ {}",
            e.param.key(),
            e.sigma_stat
        );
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
    // A frozen IMU: the same sample in every row.
    let mut frozen = c.log.clone();
    let still = frozen.rows[0].frame.raw;
    for r in &mut frozen.rows {
        r.frame.raw = still;
    }
    let e = format!("{:#}", sysid::usable(&frozen, "frozen.csv").unwrap_err());
    assert!(e.contains("same sample in every row"), "{e}");
    // One rate no gyro can measure, and a float's largest: named by line, not "0 segments".
    for spike in [1e6, 3e38] {
        let mut spiked = c.log.clone();
        spiked.rows[500].frame.rate_dps = spike;
        let e = format!("{:#}", sysid::usable(&spiked, "spike.csv").unwrap_err());
        assert!(
            e.contains("spike.csv:503: rate_dps") && e.contains("corrupt"),
            "{e}"
        );
    }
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

#[test]
fn a_sim_speed_outside_its_range_is_refused_and_the_slowest_robot_stops_at_once() {
    let cfg = perturbed();
    for speed in [1e-300, 1e-20, 0.0, -1.0, f64::NAN, f64::INFINITY, 20.5] {
        let e = match SimPort::spawn(&cfg, 0, speed) {
            Ok(_) => panic!("--sim-speed {speed} was accepted"),
            Err(e) => e.to_string(),
        };
        assert!(e.contains("--sim-speed"), "{speed}: {e}");
    }
    // The slowest: a tick every half second of wall time; a host that talks to it and leaves
    // does not have to wait for its next tick.
    let sim = SimPort::spawn(&cfg, 0, sim_port::MIN_SPEED).unwrap();
    let mut port = std::fs::OpenOptions::new()
        .read(true)
        .write(true)
        .open(sim.path())
        .unwrap();
    std::io::Write::write_all(&mut port, b"PING\n").unwrap();
    std::thread::sleep(std::time::Duration::from_millis(100));
    let t = std::time::Instant::now();
    sim.finish().unwrap();
    assert!(
        t.elapsed() < std::time::Duration::from_millis(300),
        "stopping took {:?}",
        t.elapsed()
    );
}

#[test]
fn the_longest_capture_capture_allows_is_read_back_by_sysid() {
    use epersist_firmware::RawSample;
    use epersist_firmware::protocol::LogFrame;
    use epersist_sysid::log::{CaptureLog, LogRow, MAX_LOG, MAX_ROW};
    let seconds = f64::from(epersist_firmware::protocol::limits::EXCITE_SECONDS);
    let tick_hz = 200;
    // Every field at its widest form a parsed log can hold (duties within ±1, times ≥ 0).
    let wide = |tick: u32| LogRow {
        host_s: 1.234_567_890_123_456_7e-300,
        frame: LogFrame {
            tick,
            raw: RawSample {
                accel: [i16::MIN; 3],
                gyro: [i16::MIN; 3],
            },
            pitch_deg: -1.175_494_4e-38,
            rate_dps: -3.402_823_4e38,
            duty_left: -1.175_494_4e-38,
            duty_right: -1.175_494_4e-38,
            excitation: -1.175_494_4e-38,
            battery_v: Some(-3.402_823_4e38),
        },
    };
    let one = CaptureLog {
        tick_hz,
        rows: vec![wide(u32::MAX)],
    }
    .to_csv();
    let row = one.lines().last().unwrap().len() as u64 + 1;
    assert!(row <= MAX_ROW, "a row of {row} bytes");
    let rows = (seconds * f64::from(tick_hz)) as u32;
    let log = CaptureLog {
        tick_hz,
        rows: (0..rows).map(wide).collect(),
    };
    let text = log.to_csv();
    println!(
        "{seconds} s at {tick_hz} Hz: {} bytes (bound {}, read limit {MAX_LOG})",
        text.len(),
        CaptureLog::max_bytes(seconds, tick_hz)
    );
    assert!(text.len() as u64 <= CaptureLog::max_bytes(seconds, tick_hz));
    assert!(CaptureLog::max_bytes(seconds, tick_hz) <= MAX_LOG);
    let path = std::env::temp_dir().join(format!("epersist-longest-{}.csv", std::process::id()));
    std::fs::write(&path, &text).unwrap();
    let back = CaptureLog::load(&path).unwrap();
    let _ = std::fs::remove_file(&path);
    assert_eq!(back, log);
}

/// A robot the fit's model cannot represent exactly, number `k` of the coverage test: one of its
/// two CoM heights alone ±30 % (the fit scales both together), masses ±20 % (weighed, so given
/// to the fit as `--measured` does), the stall torque and the dead zone within the training
/// randomisation (±10 %, ±0.05 around 0.2), one tick of latency more.
fn misfit_robot(k: u64) -> epersist_robot::RobotEnvConfig {
    // A fixed sequence of draws in [-1, 1] (SplitMix64), so the test is the same every run.
    let mut state = 0x9e37_79b9_7f4a_7c15u64.wrapping_mul(k + 1);
    let mut draw = || {
        state = state.wrapping_add(0x9e37_79b9_7f4a_7c15);
        let mut z = state;
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        ((z ^ (z >> 31)) as f64 / u64::MAX as f64 * 2.0 - 1.0) as f32
    };
    let mut cfg = TrainConfig::defaults_for(EnvName::Twsbr).sim;
    cfg.randomize.enabled = false;
    let one = 1.0 + 0.3 * if draw() > 0.0 { 1.0 } else { -1.0 };
    if k.is_multiple_of(2) {
        cfg.robot.body_com_height *= one;
    } else {
        cfg.robot.pendulum_height *= one;
    }
    cfg.robot.body_mass *= 1.0 + 0.2 * draw();
    cfg.robot.pendulum_mass *= 1.0 + 0.2 * draw();
    cfg.robot.motor_stall_torque *= 1.0 + 0.1 * draw();
    cfg.robot.motor_dead_zone = 0.2 + 0.05 * draw();
    cfg.latency_ticks += 1;
    cfg
}

#[test]
fn the_stated_interval_covers_the_truth_of_robots_the_model_cannot_represent_exactly() {
    const ROBOTS: u64 = 20;
    let defaults = TrainConfig::defaults_for(EnvName::Twsbr).sim;
    // One robot's identified estimates with their truths: (key, fitted, σ, truth).
    let one = |k: u64| -> Vec<(&'static str, f64, f64, f64)> {
        let truth = misfit_robot(k);
        let c = record(&truth, 40.0, 0.15, 100 + k);
        let log = sysid::usable(&c.log, "coverage.csv").unwrap();
        // The masses a scale gives (`--measured`); the rest from the defaults.
        let mut start_params = defaults.robot.clone();
        start_params.body_mass = truth.robot.body_mass;
        start_params.pendulum_mass = truth.robot.pendulum_mass;
        let start = Model {
            params: start_params,
            latency: defaults.latency_ticks,
            pitch_offset: 0.0,
        };
        let f = fit::fit(&predictor(&log), &start, &Param::ALL, 0..=4).unwrap();
        let truth_model = Model {
            params: truth.robot.clone(),
            latency: truth.latency_ticks,
            pitch_offset: 0.0,
        };
        f.estimates
            .iter()
            .filter(|e| e.identified && e.param != Param::PitchOffset)
            .map(|e| (e.param.key(), e.value, e.sigma, e.param.value(&truth_model)))
            .collect()
    };
    // Four captures at a time: each is paced to the wall clock, not the CPU.
    let mut results = Vec::new();
    for chunk in (0..ROBOTS).collect::<Vec<_>>().chunks(4) {
        std::thread::scope(|s| {
            let handles: Vec<_> = chunk
                .iter()
                .map(|&k| (k, s.spawn(move || one(k))))
                .collect();
            for (k, h) in handles {
                results.push((k, h.join().unwrap()));
            }
        });
    }
    let mut covered: std::collections::BTreeMap<&str, (u32, u32)> = Default::default();
    for (k, estimates) in &results {
        for &(key, value, sigma, t) in estimates {
            let inside = (value - t).abs() <= sigma;
            println!(
                "robot {k:2} {key:<20} fitted {value:.4} ± {sigma:.4} truth {t:.4} ({:+.1} %) {}",
                100.0 * (value - t) / t,
                if inside { "covered" } else { "OUTSIDE" }
            );
            let n = covered.entry(key).or_default();
            n.0 += u32::from(inside);
            n.1 += 1;
        }
    }
    assert_eq!(
        covered.len(),
        4,
        "every physical parameter identified: {covered:?}"
    );
    for (key, (inside, n)) in &covered {
        println!("{key}: the interval covers the truth in {inside} of {n} fits");
        assert!(
            f64::from(*inside) >= 0.9 * f64::from(*n),
            "{key}: covered in {inside} of {n} fits"
        );
    }
}
