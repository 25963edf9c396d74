//! Software in the loop: the firmware's control tick, built for the host with the exported
//! fixed-point policy, drives the rapier robot through the simulated MPU6050's raw counts and
//! the PWM duty → motor model. 20 fixed seeds, 30 s each, starts spread over ±10°, the robot,
//! motors and sensor randomised as in training; with and without a speed profile given to the
//! loop as `SPEED` gives it.

mod common;

use common::{CrossTrack, control_loop, reference, sim, start};
use epersist_checkpoint::Policy;
use epersist_env::Env;
use epersist_evaluation::envs::Scenario;
use epersist_evaluation::paths::square;
use epersist_firmware::{Mode, PolicyFn, Tick};
use epersist_robot::TwsbrEnv;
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

/// The speed command at `t`: `eval --scenario track`'s profile (0 → +0.1 → −0.1 → +0.15 → 0
/// m/s, 4 s each, then 0 to the end) with `profile`, else 0 throughout.
fn command(profile: bool, t: f32) -> f32 {
    if profile {
        Scenario::Track.speed_command(t)
    } else {
        0.0
    }
}

/// How one 30 s episode went.
#[derive(Debug, Clone, Copy)]
struct Run {
    /// Seconds it stayed up.
    up: f32,
    /// RMS of true speed − command from 1 s after each change of command, m/s.
    speed_error: f32,
}

/// Runs one 30 s episode, with or without the speed profile.
fn episode<P: PolicyFn + Clone>(policy: &P, mode: Mode, seed: u64, profile: bool) -> Run {
    let cfg = sim();
    let mut env = TwsbrEnv::new(cfg.clone()).unwrap();
    let mut obs = vec![0.0; env.loop_config().observation.len()];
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
    let (mut sum, mut n, mut last, mut changed) = (0.0f32, 0u32, 0.0f32, 0.0f32);
    for k in 0..ticks {
        let Tick::Drive { left, right, .. } = tick else {
            panic!("calibrated loop reported calibrating")
        };
        raw = env.tick_command(left, right);
        let time = (k + 1) as f32 * cfg.control_dt;
        let t = env.truth();
        if t.pitch.abs() > cfg.max_pitch_deg.to_radians() || t.body_on_ground {
            return Run {
                up: k as f32 * cfg.control_dt,
                speed_error: f32::INFINITY,
            };
        }
        let v = command(profile, time);
        if v != last {
            (last, changed) = (v, time);
        }
        if time - changed >= 1.0 {
            sum += (t.speed - v).powi(2);
            n += 1;
        }
        ctl.balance_mut().set_speed_setpoint(v);
        tick = ctl.tick(&raw, None);
    }
    Run {
        up: SECONDS,
        speed_error: (sum / n.max(1) as f32).sqrt(),
    }
}

/// Episodes upright for the whole 30 s, each run, and the mean speed error of those upright.
fn runs<P: PolicyFn + Clone + Sync>(
    policy: &P,
    mode: Mode,
    profile: bool,
) -> (usize, Vec<Run>, f32) {
    let runs: Vec<Run> = (0..SEEDS)
        .into_par_iter()
        .map(|s| episode(policy, mode, s, profile))
        .collect();
    let up: Vec<&Run> = runs.iter().filter(|r| r.up >= SECONDS).collect();
    let err = up.iter().map(|r| r.speed_error).sum::<f32>() / up.len().max(1) as f32;
    (up.len(), runs, err)
}

fn upright_count<P: PolicyFn + Clone + Sync>(policy: &P, mode: Mode) -> (usize, Vec<f32>) {
    let (n, runs, _) = runs(policy, mode, false);
    (n, runs.iter().map(|r| r.up).collect())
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
fn fixed_point_and_float_policies_follow_the_speed_profile_on_20_seeds() {
    let float = Float(Policy::from_checkpoint(&reference()).unwrap());
    let fixed = epersist_policy::runner().unwrap();
    let (n_float, r_float, e_float) = runs(&float, Mode::Policy, true);
    let (n_fixed, r_fixed, e_fixed) = runs(&fixed, Mode::Policy, true);
    assert_eq!(n_float, SEEDS as usize, "float policy fell: {r_float:?}");
    assert_eq!(n_fixed, SEEDS as usize, "fixed policy fell: {r_fixed:?}");
    // Fixed point tracks as float does (the q15 outputs differ by < 0.1 % of the range).
    assert!(
        (e_fixed - e_float).abs() < 0.005,
        "speed error fixed {e_fixed} vs float {e_float}"
    );
    // It tracks: an error well under the 0.1 m/s steps (standing still would score ≈ 0.07;
    // measured 0.016 with the reversal band; 0.012 without it).
    assert!(e_fixed < 0.03, "speed RMS error {e_fixed} m/s: {r_fixed:?}");
    // For comparison (not asserted): the cascade on the same profile falls (its encoderless
    // speed estimate under-reads at speed; docs/results/2026-12-24-pid-vs-rl.md).
    let (n_pid, _, _) = runs(&fixed, Mode::Pid, true);
    println!(
        "speed RMS error: float {e_float:.4}, fixed {e_fixed:.4} m/s; PID upright {n_pid}/{SEEDS}"
    );
}

#[test]
fn the_embedded_policy_runs_the_loop_it_was_trained_in() {
    let env = TwsbrEnv::new(sim()).unwrap();
    assert_eq!(&epersist_policy::LOOP, env.loop_config());
    assert_eq!(Some(epersist_policy::LOOP), reference().meta.loop_config);
    assert_eq!(epersist_policy::OBS_DIM, reference().meta.env.obs_dim);
}

/// The simulator runs the board's path follower (`TwsbrEnv::start_path`, the firmware's
/// `PathRun`), so a policy stepping the environment drives a path as the chip would: the
/// reference policy completes the 1 m square on the nominal robot near the path (the path
/// issue's bounds: true cross-track RMS ≤ 0.10 m, maximum ≤ 0.25 m).
#[test]
fn the_simulated_robot_drives_a_square_with_the_firmwares_path_follower() {
    let mut cfg = sim();
    cfg.randomize.enabled = false;
    cfg.episode_seconds = 150.0;
    let mut env = TwsbrEnv::new(cfg).unwrap();
    let mut policy = Policy::from_checkpoint(&reference()).unwrap();
    let mut obs = vec![0.0; env.observation_space().dim()];
    env.reset_with_pitch(Some(9_300), 0.0, &mut obs).unwrap();
    let mut act = |obs: &[f32]| {
        let mut a = [0.0];
        policy.act(obs, &mut a);
        a
    };
    // Standing for a second first.
    for _ in 0..100 {
        let a = act(&obs);
        assert!(!env.step(&a, &mut obs).unwrap().terminated);
    }
    let mut error = CrossTrack::new(square(), &env.truth());
    env.start_path(square());
    let mut done = None;
    for k in 0..12_000u32 {
        let a = act(&obs);
        assert!(
            !env.step(&a, &mut obs).unwrap().terminated,
            "fell at decision {k}"
        );
        error.add(&env.truth());
        if env.path_run().state() == epersist_firmware::PathState::Done {
            done = Some(k);
            break;
        }
    }
    let (rms, worst) = (error.rms(), error.worst());
    println!("square in the simulator: done at decision {done:?}, RMS {rms} m, max {worst} m");
    assert!(done.is_some(), "not completed");
    assert!(rms <= 0.10 && worst <= 0.25, "RMS {rms} m, max {worst} m");
}
