//! Software in the loop: the firmware's control tick, built for the host with the exported
//! fixed-point policy, drives the rapier robot through the simulated MPU6050's raw counts and
//! the PWM duty → motor model. 20 fixed seeds, 30 s each, starts spread over ±10°, the robot,
//! motors and sensor randomised as in training.

mod common;

use common::{control_loop, reference, sim, start};
use epersist_checkpoint::Policy;
use epersist_env::TwsbrEnv;
use epersist_firmware::{Mode, PolicyFn, Tick};
use rayon::prelude::*;

const SEEDS: u64 = 20;
const SECONDS: f32 = 30.0;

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
    let (env_seed, pitch) = start(seed);
    env.reset_with_pitch(Some(env_seed), pitch, &mut obs)
        .unwrap();
    let mut ctl = control_loop(&env, policy.clone(), mode);
    // Held still at the start tilt until the firmware has zeroed its gyro.
    let mut raw = env.held_sample();
    let mut tick = ctl.tick(&raw, None);
    while tick == Tick::Calibrating {
        raw = env.held_sample();
        tick = ctl.tick(&raw, None);
    }
    let ticks = (SECONDS / cfg.control_dt).round() as u32;
    for k in 0..ticks {
        let Tick::Drive { left, right, .. } = tick else {
            panic!("calibrated loop reported calibrating")
        };
        raw = env.tick_command(left, right);
        let t = env.truth();
        if t.pitch.abs() > cfg.max_pitch_deg.to_radians() || t.body_on_ground {
            return k as f32 * cfg.control_dt;
        }
        tick = ctl.tick(&raw, None);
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
fn the_embedded_policy_runs_the_loop_it_was_trained_in() {
    let env = TwsbrEnv::new(sim()).unwrap();
    assert_eq!(&epersist_policy::LOOP, env.loop_config());
    assert_eq!(Some(epersist_policy::LOOP), reference().meta.loop_config);
    assert_eq!(epersist_policy::OBS_DIM, reference().meta.env.obs_dim);
}
