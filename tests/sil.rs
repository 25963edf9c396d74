//! Software in the loop: the firmware's control tick, built for the host with the exported
//! fixed-point policy, drives the rapier robot through the simulated MPU6050's raw counts and
//! the PWM duty → motor model. 20 fixed seeds, 30 s each, starts spread over ±10°, the robot,
//! motors and sensor randomised as in training.

use std::path::PathBuf;

use epersist_env::robot::motor::speed_estimator_config;
use epersist_env::{RobotEnvConfig, TwsbrEnv};
use epersist_export::{Checkpoint, Policy};
use epersist_firmware::{
    Actuation, Balance, ControlLoop, DriveMode, Mode, PolicyFn, Sensing, Tick,
};
use epersist_trainer::config::TrainConfig;
use epersist_trainer::control::ControlConfig;
use rayon::prelude::*;

const SEEDS: u64 = 20;
const SECONDS: f32 = 30.0;

fn reference() -> Checkpoint {
    let p = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("firmware/policy/reference.safetensors");
    Checkpoint::load(&p).unwrap()
}

fn sim() -> RobotEnvConfig {
    let cfg: TrainConfig = serde_json::from_value(reference().meta.config).unwrap();
    cfg.sim
}

/// The float policy as the loop's policy.
#[derive(Clone)]
struct Float(Policy);

impl PolicyFn for Float {
    fn act(&mut self, obs: &[f32]) -> Option<f32> {
        let mut a = [0.0];
        self.0.act(obs, &mut a);
        Some(a[0])
    }
}

/// Runs one 30 s episode; returns the time it stayed up, s.
fn episode<P: PolicyFn + Clone>(policy: &P, mode: Mode, seed: u64) -> f32 {
    let cfg = sim();
    let mut env = TwsbrEnv::new(cfg.clone()).unwrap();
    let mut obs = vec![0.0; 4];
    let pitch = (-10.0 + 20.0 * seed as f32 / (SEEDS - 1) as f32).to_radians();
    env.reset_with_pitch(Some(9_000 + seed), pitch, &mut obs)
        .unwrap();
    let dt = cfg.control_dt * cfg.decision_ticks as f32;
    let balance = Balance::new(
        ControlConfig::default().pid.gains(),
        speed_estimator_config(&cfg.robot),
        dt,
    )
    .unwrap();
    let mut ctl = ControlLoop::new(
        Sensing::new(*env.sensing().config()).unwrap(),
        Actuation::new(cfg.dead_zone_compensation, DriveMode::from(cfg.drive_mode)).unwrap(),
        balance,
        policy.clone(),
        cfg.decision_ticks,
        cfg.action_history,
    )
    .unwrap();
    ctl.set_mode(mode);
    // Held still at the start tilt until the firmware has zeroed its gyro.
    let mut raw = env.held_sample();
    let mut tick = ctl.tick(&raw);
    while tick == Tick::Calibrating {
        raw = env.held_sample();
        tick = ctl.tick(&raw);
    }
    let ticks = (SECONDS / cfg.control_dt).round() as u32;
    for k in 0..ticks {
        let Tick::Drive { command, .. } = tick else {
            panic!("calibrated loop reported calibrating")
        };
        raw = env.tick_command(command);
        let t = env.truth();
        if t.pitch.abs() > cfg.max_pitch_deg.to_radians() || t.body_on_ground {
            return k as f32 * cfg.control_dt;
        }
        tick = ctl.tick(&raw);
    }
    SECONDS
}

fn upright_count<P: PolicyFn + Clone + Sync>(policy: &P, mode: Mode) -> (usize, Vec<f32>) {
    let times: Vec<f32> = (0..SEEDS)
        .into_par_iter()
        .map(|s| episode(policy, mode, s))
        .collect();
    (times.iter().filter(|t| **t >= SECONDS).count(), times)
}

#[test]
fn fixed_point_float_and_pid_firmware_loops_keep_the_robot_up_for_30_s_on_20_seeds() {
    let float = Float(Policy::from_checkpoint(&reference()).unwrap());
    let fixed = epersist_policy::runner().unwrap();
    let (n_float, t_float) = upright_count(&float, Mode::Policy);
    let (n_fixed, t_fixed) = upright_count(&fixed, Mode::Policy);
    let (n_pid, t_pid) = upright_count(&fixed, Mode::Pid);
    assert_eq!(n_fixed, n_float, "fixed {t_fixed:?} vs float {t_float:?}");
    assert_eq!(n_float, SEEDS as usize, "float policy fell: {t_float:?}");
    assert_eq!(n_pid, SEEDS as usize, "PID fell: {t_pid:?}");
}

#[test]
fn the_embedded_policy_is_the_reference_and_runs_at_its_training_rate() {
    let cfg = sim();
    assert_eq!(epersist_policy::DECISION_TICKS, cfg.decision_ticks);
    assert_eq!(epersist_policy::CONTROL_DT, cfg.control_dt);
    assert_eq!(epersist_policy::ACTION_HISTORY, cfg.action_history);
    assert_eq!(epersist_policy::OBS_DIM, reference().meta.env.obs_dim);
}
