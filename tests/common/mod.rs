//! What both software-in-the-loop tests set up: the reference policy's environment and the
//! firmware control loop configured for it.
// Each test crate that includes this module uses a different part of it.
#![allow(dead_code)]

use std::path::PathBuf;

use epersist_env::robot::motor::speed_estimator_config;
use epersist_env::{RobotEnvConfig, TwsbrEnv};
use epersist_export::Checkpoint;
use epersist_firmware::{Actuation, Balance, ControlLoop, DriveMode, Mode, PolicyFn, Sensing};
use epersist_trainer::config::TrainConfig;
use epersist_trainer::control::ControlConfig;

/// The committed reference checkpoint.
pub fn reference() -> Checkpoint {
    let p = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("firmware/policy/reference.safetensors");
    Checkpoint::load(&p).unwrap()
}

/// The simulation the reference policy was trained in (randomised robots, IMU noise).
pub fn sim() -> RobotEnvConfig {
    let cfg: TrainConfig = serde_json::from_value(reference().meta.config).unwrap();
    cfg.sim
}

/// The 20 starts of both tests: seed `9000 + i`, tilt spread evenly over ±10°.
pub fn start(i: u64) -> (u64, f32) {
    (9_000 + i, (-10.0 + 20.0 * i as f32 / 19.0).to_radians())
}

/// The firmware's control loop for `env` with the shipped PID gains and `policy`, in `mode`.
pub fn control_loop<P: PolicyFn>(env: &TwsbrEnv, policy: P, mode: Mode) -> ControlLoop<P> {
    let cfg = env.config();
    let balance = Balance::new(
        ControlConfig::default().pid.gains(),
        speed_estimator_config(&cfg.robot),
        cfg.control_dt * cfg.decision_ticks as f32,
    )
    .unwrap();
    let mut ctl = ControlLoop::new(
        Sensing::new(*env.sensing().config()).unwrap(),
        Actuation::new(cfg.dead_zone_compensation, DriveMode::from(cfg.drive_mode)).unwrap(),
        balance,
        policy,
        cfg.decision_ticks,
        cfg.action_history,
    )
    .unwrap();
    ctl.set_mode(mode);
    ctl
}
