//! The simulated robot behaves like the paper's robot should: it falls without control, a
//! full-state feedback law holds it, rapier and the wheeled model agree, and its MPU6050 reads
//! what a real one would after the firmware's conversion and zeroing.

use epersist_env::rng::rng_from_seed;
use epersist_env::{Env, VecEnv};
use epersist_firmware::units::{STANDARD_GRAVITY, deg_to_rad, rad_to_deg, wrap_angle};
use epersist_firmware::{Sensing, SensingConfig, SensingOutput, Steering};
use epersist_robot::imu::{ImuModel, ImuParams};
use epersist_robot::{Plant, RobotEnv, RobotEnvConfig, RobotParams, TwsbrEnv, WheeledEnv};

fn quiet() -> RobotEnvConfig {
    RobotEnvConfig {
        imu: ImuParams {
            noise: false,
            ..ImuParams::default()
        },
        ..RobotEnvConfig::default()
    }
}

/// Seconds until the uncontrolled robot passes the 30° cut-off from `pitch0`, at tick resolution.
fn fall_time<P: Plant>(env: &mut RobotEnv<P>, pitch0: f32) -> f32 {
    let mut obs = vec![0.0; env.observation_space().dim()];
    env.reset_with_pitch(Some(0), pitch0, &mut obs).unwrap();
    for k in 1..=2000 {
        let s = env.step(&[0.0], &mut obs).unwrap();
        if s.terminated {
            return k as f32 * env.config().control_dt * env.config().decision_ticks as f32;
        }
    }
    f32::INFINITY
}

/// A hand-written full-state feedback law on the simulator's truth (pitch, pitch rate, forward
/// speed, position): positive pitch drives the wheels forward under the falling body.
fn feedback(env: &impl TruthEnv) -> f32 {
    let t = env.truth_state();
    15.0 * t.0 + 0.8 * t.1 + 3.0 * t.2 + 1.0 * t.3
}

trait TruthEnv {
    fn truth_state(&self) -> (f32, f32, f32, f32);
}

impl<P: Plant> TruthEnv for RobotEnv<P> {
    fn truth_state(&self) -> (f32, f32, f32, f32) {
        let t = self.truth();
        (t.pitch, t.pitch_rate, t.speed, t.position)
    }
}

/// Pitch trajectory (one value per decision) under the feedback law from `pitch0`.
fn controlled<P: Plant>(env: &mut RobotEnv<P>, pitch0: f32, decisions: usize) -> Vec<f32> {
    let mut obs = vec![0.0; env.observation_space().dim()];
    env.reset_with_pitch(Some(0), pitch0, &mut obs).unwrap();
    let mut out = Vec::new();
    for _ in 0..decisions {
        let u = feedback(env);
        let s = env.step(&[u], &mut obs).unwrap();
        out.push(env.truth().pitch);
        if s.terminated {
            break;
        }
    }
    out
}

fn rms_deg(a: &[f32], b: &[f32]) -> f32 {
    let n = a.len().min(b.len());
    rad_to_deg((a.iter().zip(b).map(|(x, y)| (x - y) * (x - y)).sum::<f32>() / n as f32).sqrt())
}

#[test]
fn uncontrolled_robot_falls_and_both_models_agree_on_the_fall_time() {
    let cfg = RobotEnvConfig {
        decision_ticks: 1,
        ..quiet()
    };
    let rapier = fall_time(&mut TwsbrEnv::new(cfg.clone()).unwrap(), deg_to_rad(5.0));
    let wheeled = fall_time(&mut WheeledEnv::new_wheeled(cfg).unwrap(), deg_to_rad(5.0));
    assert!(
        rapier.is_finite() && wheeled.is_finite(),
        "did not fall: rapier {rapier}, wheeled {wheeled}"
    );
    assert!(
        rapier < 2.0,
        "a 7 cm pendulum falls from 5° in well under 2 s, took {rapier}"
    );
    assert!(
        (rapier - wheeled).abs() <= 0.25 * rapier,
        "fall times differ: rapier {rapier} s, wheeled {wheeled} s"
    );
}

#[test]
fn full_state_feedback_holds_the_rapier_robot_for_10_s() {
    let mut env = TwsbrEnv::new(quiet()).unwrap();
    let traj = controlled(&mut env, deg_to_rad(5.0), 1000);
    assert_eq!(traj.len(), 1000, "fell after {} decisions", traj.len());
    let last = rad_to_deg(traj.last().unwrap().abs());
    assert!(last < 1.0, "still {last}° off upright after 10 s");
}

#[test]
fn rapier_and_the_wheeled_model_agree_in_the_linear_range() {
    let cfg = quiet();
    let r = controlled(
        &mut TwsbrEnv::new(cfg.clone()).unwrap(),
        deg_to_rad(3.0),
        300,
    );
    let w = controlled(
        &mut WheeledEnv::new_wheeled(cfg).unwrap(),
        deg_to_rad(3.0),
        300,
    );
    assert_eq!((r.len(), w.len()), (300, 300));
    let rms = rms_deg(&r, &w);
    assert!(
        rms < 0.25,
        "rapier and wheeled pitch differ by {rms}° RMS over 3 s"
    );
}

#[test]
fn default_physics_settings_are_within_half_a_degree_of_a_fine_reference() {
    let mut fine = quiet();
    fine.physics = epersist_robot::rapier_plant::PhysicsSettings::REFERENCE;
    let reference = controlled(&mut TwsbrEnv::new(fine).unwrap(), deg_to_rad(10.0), 500);
    let ours = controlled(&mut TwsbrEnv::new(quiet()).unwrap(), deg_to_rad(10.0), 500);
    assert_eq!((reference.len(), ours.len()), (500, 500));
    let rms = rms_deg(&reference, &ours);
    assert!(
        rms < 0.5,
        "default settings are {rms}° RMS from the 1 ms reference over 5 s"
    );
}

/// Raw samples of a still chip tilted by `pitch`, through the IMU model (noise, gyro residual
/// and drift, accel residual per `imu`), into the firmware's sensing; returns the last attitude,
/// the mean converted accel, and the unit's accel residual.
fn still_chip(
    pitch: f32,
    seed: u64,
    imu: ImuParams,
) -> (epersist_firmware::Attitude, [f32; 3], [f32; 3]) {
    let mut sensing = Sensing::new(SensingConfig::default()).unwrap();
    let mut imu = ImuModel::new(imu, sensing.config());
    let mut rng = rng_from_seed(seed);
    imu.draw_unit(&mut rng);
    let (s, c) = pitch.sin_cos();
    let f = [0.0, STANDARD_GRAVITY * s, STANDARD_GRAVITY * c];
    let mut last = None;
    let mut mean = [0.0f32; 3];
    let n = 600;
    for _ in 0..(n + 200) {
        let raw = imu.sample(f, [0.0; 3], &mut rng);
        let si = sensing.scale().to_si(&raw);
        if let SensingOutput::Attitude(a) = sensing.update(&raw) {
            last = Some(a);
            for (m, a) in mean.iter_mut().zip(si.accel) {
                *m += a / n as f32;
            }
        }
    }
    (last.expect("zeroing finished"), mean, imu.accel_bias())
}

#[test]
fn simulated_imu_at_rest_reads_one_g_and_no_rate_after_zeroing() {
    for seed in 0..5 {
        let (a, accel, _) = still_chip(0.0, seed, ImuParams::default());
        let g = accel[2] / STANDARD_GRAVITY;
        assert!(
            (g - 1.0).abs() < 0.05,
            "seed {seed}: vertical axis reads {g} g"
        );
        assert!(
            rad_to_deg(a.pitch_rate).abs() < 0.2,
            "seed {seed}: rate {}°/s after zeroing",
            rad_to_deg(a.pitch_rate)
        );
    }
}

#[test]
fn held_tilt_is_estimated_within_one_degree() {
    let tilt = deg_to_rad(8.0);
    for seed in 0..5 {
        // A unit whose accelerometer the offset registers cancel exactly: noise, gyro residual
        // and gyro drift remain, and the filter must still land within 1°.
        let calibrated = ImuParams {
            accel_residual_std: 0.0,
            ..ImuParams::default()
        };
        let (a, _, _) = still_chip(tilt, seed, calibrated);
        let err = rad_to_deg(a.pitch - tilt);
        assert!(err.abs() < 1.0, "seed {seed}: filter pitch off by {err}°");
        // With the default accelerometer residual, the only extra error is the tilt that the
        // residual itself fakes (the filter cannot know it), to within noise.
        let (a, _, b) = still_chip(tilt, seed, ImuParams::default());
        let g = STANDARD_GRAVITY;
        let faked = (g * tilt.sin() + b[1]).atan2(g * tilt.cos() + b[2]) - tilt;
        let err = rad_to_deg(a.pitch - tilt - faked);
        assert!(
            err.abs() < 0.3,
            "seed {seed}: {err}° beyond the residual's own {}°",
            rad_to_deg(faked)
        );
    }
}

#[test]
fn randomisation_is_reproducible_per_seed() {
    let mut cfg = RobotEnvConfig::default();
    cfg.randomize.enabled = true;
    let run = |seed: u64| {
        let mut env = TwsbrEnv::new(cfg.clone()).unwrap();
        let mut obs = vec![0.0; env.observation_space().dim()];
        env.reset(Some(seed), &mut obs).unwrap();
        let mut trace = obs.clone();
        for _ in 0..20 {
            env.step(&[0.05], &mut obs).unwrap();
            trace.extend_from_slice(&obs);
        }
        (env.episode_params().clone(), trace)
    };
    let (p1, t1) = run(11);
    let (p2, t2) = run(11);
    let (p3, _) = run(12);
    assert_eq!(p1, p2);
    assert_eq!(t1, t2);
    assert_ne!(p1, p3);
    assert_ne!(p1, RobotParams::default());
}

#[test]
fn robot_vec_env_is_identical_for_one_and_two_threads() {
    let run = |threads: usize| {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap();
        pool.install(|| {
            let mut cfg = RobotEnvConfig::default();
            cfg.randomize.enabled = true;
            let mut v = VecEnv::from_fn(4, |_| TwsbrEnv::new(cfg.clone()).unwrap())
                .unwrap()
                .with_chunk(1);
            v.reset(5).unwrap();
            let mut out = Vec::new();
            for k in 0..200 {
                let a: Vec<f32> = (0..4)
                    .map(|i| ((k * 7 + i * 3) % 11) as f32 / 5.0 - 1.0)
                    .collect();
                v.step(&a).unwrap();
                out.extend_from_slice(v.obs());
            }
            out
        })
    };
    assert_eq!(run(1), run(2));
}

#[test]
fn bad_configuration_names_the_key() {
    let mut cfg = RobotEnvConfig::default();
    cfg.robot.wheel_diameter = -0.05;
    let e = TwsbrEnv::new(cfg).err().unwrap().to_string();
    assert!(e.contains("sim.robot.wheel_diameter"), "{e}");
    let cfg = RobotEnvConfig {
        control_dt: 0.0,
        ..RobotEnvConfig::default()
    };
    assert!(
        TwsbrEnv::new(cfg)
            .err()
            .unwrap()
            .to_string()
            .contains("sim.control_dt")
    );
}

#[test]
fn nan_actions_are_refused() {
    let mut env = TwsbrEnv::new(quiet()).unwrap();
    let mut obs = vec![0.0; env.observation_space().dim()];
    env.reset(Some(0), &mut obs).unwrap();
    assert!(env.step(&[f32::NAN], &mut obs).is_err());
}

#[test]
fn the_linearisation_predicts_the_nonlinear_wheeled_model_near_upright() {
    use epersist_firmware::{Actuation, DriveMode};
    use epersist_robot::motor::MotorModel;
    use epersist_robot::wheeled::{WheeledPlant, linearize};
    let p = RobotParams::default();
    let (a, b) = linearize(&p);
    assert!(
        a[1][0] > 0.0,
        "gravity must destabilise pitch: A[1][0] = {}",
        a[1][0]
    );
    assert!(
        b[1] < 0.0 && b[3] > 0.0,
        "driving forward pitches the body back: B = {b:?}"
    );
    let motor = MotorModel::new(&p);
    let act = Actuation::new(p.motor_dead_zone, DriveMode::Brake).unwrap();
    for (theta0, u) in [(deg_to_rad(1.0), 0.0f32), (0.0, 0.3)] {
        let mut plant = WheeledPlant::new(10);
        plant.reset(&p, theta0);
        let d = motor.drive(act.command(u), DriveMode::Brake);
        plant.set_drives(d, d);
        // Linear model [θ, θ̇, p, ṗ], fine Euler steps.
        let mut x = [f64::from(theta0), 0.0, 0.0, 0.0];
        let h = 1e-5;
        for _ in 0..100 {
            plant.step(0.001);
            for _ in 0..100 {
                let dx: Vec<f64> = (0..4)
                    .map(|i| (0..4).map(|j| a[i][j] * x[j]).sum::<f64>() + b[i] * f64::from(u))
                    .collect();
                for i in 0..4 {
                    x[i] += h * dx[i];
                }
            }
        }
        let s = plant.state();
        let (nl, lin) = (f64::from(s.pitch), x[0]);
        assert!(
            (nl - lin).abs() < 0.05 * lin.abs().max(deg_to_rad(0.5) as f64),
            "after 0.1 s: nonlinear {nl}, linear {lin}"
        );
        let (nl_p, lin_p) = (f64::from(s.position), x[2]);
        assert!(
            (nl_p - lin_p).abs() < 0.05 * lin_p.abs().max(1e-3),
            "position: nonlinear {nl_p}, linear {lin_p}"
        );
    }
}

#[test]
fn resetting_in_place_with_new_masses_equals_a_freshly_built_robot() {
    use epersist_robot::rapier_plant::{PhysicsSettings, RapierPlant};
    let heavy = RobotParams {
        body_mass: 0.15,
        pendulum_mass: 0.07,
        body_com_height: 0.045,
        friction: 0.9,
        ..RobotParams::default()
    };
    let run = |plant: &mut RapierPlant| {
        plant.reset(&heavy, deg_to_rad(4.0));
        let mut out = Vec::new();
        for _ in 0..200 {
            plant.step(0.005);
            let s = plant.state();
            out.push((s.pitch, s.position, s.wheel_speed));
        }
        out
    };
    let mut reused = RapierPlant::new(PhysicsSettings::default());
    reused.reset(&RobotParams::default(), 0.0);
    reused.step(0.005);
    let mut fresh = RapierPlant::new(PhysicsSettings::default());
    assert_eq!(run(&mut reused), run(&mut fresh));
}

/// The full-state law on the truth drives the rapier robot at 0.1 m/s while the loop mixes in a
/// turn command: it turns through more than half a circle, and the truth stays along the heading
/// (pitch in the body frame, as the IMU estimates it; speed and travelled distance along where it
/// points — measured in world axes the law would lose the robot as it turns).
#[test]
fn a_turning_rapier_robot_keeps_its_truth_along_the_heading() {
    let mut env = TwsbrEnv::new(quiet()).unwrap();
    let mut obs = vec![0.0; env.observation_space().dim()];
    env.reset_with_pitch(Some(1), 0.0, &mut obs).unwrap();
    env.set_turn(0.15);
    let (mut travelled, mut worst_pitch, mut speeds) = (0.0, 0.0f32, Vec::new());
    let dt = env.config().control_dt * env.config().decision_ticks as f32;
    let v_ref = 0.1;
    let (mut turned, mut prev_yaw) = (0.0f32, 0.0f32);
    for k in 0..800 {
        let t = env.truth();
        let x_ref = v_ref * k as f32 * dt;
        let u =
            15.0 * t.pitch + 0.8 * t.pitch_rate + 3.0 * (t.speed - v_ref) + (t.position - x_ref);
        let s = env.step(&[u], &mut obs).unwrap();
        assert!(!s.terminated, "fell at decision {k}");
        let t = env.truth();
        let d = t.yaw - prev_yaw;
        turned += wrap_angle(d);
        prev_yaw = t.yaw;
        travelled += t.speed * dt;
        if k > 100 {
            worst_pitch = worst_pitch.max((t.pitch - env.attitude().pitch).abs());
            speeds.push(t.speed);
        }
    }
    let t = env.truth();
    assert!(turned.abs() > 3.0, "turned only {turned} rad");
    assert!(
        rad_to_deg(worst_pitch) < 1.5,
        "true pitch and the IMU's differ by {}°",
        rad_to_deg(worst_pitch)
    );
    let mean = speeds.iter().sum::<f32>() / speeds.len() as f32;
    assert!((0.05..0.3).contains(&mean), "mean forward speed {mean} m/s");
    assert!(
        (t.position - travelled).abs() < 0.02 && t.position > 0.4,
        "position {} vs integrated forward speed {travelled}",
        t.position
    );
}

/// Training episodes follow drawn commands (piecewise constant within the limits, held 2–5 s,
/// the same for a seed; turns only where the robot can turn); evaluation holds them at zero.
#[test]
fn training_episodes_draw_commands_and_evaluation_does_not() {
    let mut cfg = quiet();
    cfg.commands.enabled = true;
    cfg.episode_seconds = 30.0;
    // Held up by the full-state law on the truth, so the whole 30 s episode runs.
    let run = |own: bool| {
        let mut env = WheeledEnv::new_wheeled(cfg.clone()).unwrap();
        env.set_own_draws(own);
        let mut obs = vec![0.0; env.observation_space().dim()];
        env.reset_with_pitch(Some(3), 0.0, &mut obs).unwrap();
        let mut commands = Vec::new();
        for _ in 0..3000 {
            let Steering::YawRate(turn) = env.control().steering() else {
                panic!("the drawn turns are yaw rates");
            };
            commands.push((env.control().balance().speed_setpoint(), turn));
            let u = feedback(&env);
            if env.step(&[u], &mut obs).unwrap().done() {
                break;
            }
        }
        commands
    };
    let drawn = run(true);
    assert_eq!(drawn.len(), 3000, "the episode ended early");
    assert_eq!(drawn, run(true), "the same seed draws the same commands");
    assert!(run(false).iter().all(|c| *c == (0.0, 0.0)));
    // The planar model cannot turn: it draws speeds only.
    assert!(drawn.iter().any(|c| c.0 != 0.0) && drawn.iter().all(|c| c.1 == 0.0));
    // The rapier robot draws yaw rates too, within the limit.
    let mut env = TwsbrEnv::new(cfg.clone()).unwrap();
    let mut obs = vec![0.0; env.observation_space().dim()];
    env.reset_with_pitch(Some(3), 0.0, &mut obs).unwrap();
    let mut turns = Vec::new();
    for _ in 0..1500 {
        let Steering::YawRate(turn) = env.control().steering() else {
            panic!("the drawn turns are yaw rates");
        };
        turns.push(turn);
        let u = feedback(&env);
        if env.step(&[u], &mut obs).unwrap().done() {
            break;
        }
    }
    assert!(turns.iter().any(|t| *t != 0.0), "no turn drawn");
    assert!(turns.iter().all(|t| t.abs() <= cfg.commands.max_turn));
    let max = cfg.commands.max_speed;
    assert!(
        drawn
            .iter()
            .all(|(v, t)| v.abs() <= max && t.abs() <= cfg.commands.max_turn)
    );
    // Holds between changes of the speed command: at least 2 s = 200 decisions; a draw may
    // repeat the value (zero twice), so a gap can span several 2–5 s holds, but most do not.
    let mut changes = vec![0];
    changes.extend((1..drawn.len()).filter(|&i| drawn[i].0 != drawn[i - 1].0));
    assert!(changes.len() >= 4, "speed changed at {changes:?} only");
    let gaps: Vec<usize> = changes.windows(2).map(|w| w[1] - w[0]).collect();
    assert!(gaps.iter().all(|g| *g >= 200), "holds {gaps:?}");
    assert!(
        gaps.iter().filter(|g| **g <= 500).count() * 2 > gaps.len(),
        "holds {gaps:?}"
    );
}

#[test]
fn the_reward_counts_small_errors_near_upright_and_saturates_far_out() {
    let r = epersist_robot::RewardConfig::default();
    assert_eq!(r.reward(0.0, 0.0, 0.0, 0.0, 0.0, 0.0), 1.0);
    let one_degree = 1.0 - r.reward(deg_to_rad(1.0), 0.0, 0.0, 0.0, 0.0, 0.0);
    assert!(one_degree > 0.01, "1° costs {one_degree}");
    let far = 1.0 - r.reward(deg_to_rad(25.0), 0.0, 0.0, 0.0, 0.0, 0.0);
    assert!(
        (far - r.pitch).abs() < 1e-3,
        "25° costs {far}, the weight is {}",
        r.pitch
    );
    let tracking = 1.0 - r.reward(0.0, 0.0, 0.05, 0.0, 0.0, 0.0);
    let position = 1.0 - r.reward(0.0, 0.0, 0.0, 0.05, 0.0, 0.0);
    assert!(tracking > 0.005 && position > 0.04, "{tracking} {position}");
    assert_eq!(r.reward(0.5, 10.0, 1.0, 5.0, 1.0, 2.0), 0.0, "clamped at 0");
    // A reversal (the output changing sign) costs its weight, and nothing by default; the same
    // change without a sign change costs only the effort and smoothness terms.
    let w = epersist_robot::RewardConfig {
        reversal: 0.1,
        ..epersist_robot::RewardConfig::default()
    };
    let (reversed, same_side) = (
        w.reward(0.0, 0.0, 0.0, 0.0, 0.01, 0.02),
        w.reward(0.0, 0.0, 0.0, 0.0, 0.03, 0.02),
    );
    let smooth_only = 1.0 - r.reward(0.0, 0.0, 0.0, 0.0, 0.01, 0.02);
    assert!(smooth_only > 0.0 && smooth_only < 1e-3, "{smooth_only}");
    assert!(
        ((1.0 - reversed) - smooth_only - 0.1).abs() < 1e-6,
        "{reversed}"
    );
    let same_side_cost = 0.05 * 0.03 * 0.03 + 0.2 * 0.02 * 0.02;
    assert!(
        ((1.0 - same_side) - same_side_cost).abs() < 1e-6,
        "{same_side}"
    );
}

#[test]
fn a_smoothness_scale_charges_output_changes_near_upright_and_not_when_knocked_over() {
    let d = epersist_robot::RewardConfig::default();
    let scaled = epersist_robot::RewardConfig {
        pitch: 0.0,
        smoothness: 1.0,
        smoothness_scale_deg: 2.0,
        ..d.clone()
    };
    let flat = epersist_robot::RewardConfig {
        smoothness_scale_deg: 0.0,
        ..scaled.clone()
    };
    let du_cost = |r: &epersist_robot::RewardConfig, deg: f32| {
        r.reward(deg_to_rad(deg), 0.0, 0.0, 0.0, 0.0, 0.0)
            - r.reward(deg_to_rad(deg), 0.0, 0.0, 0.0, 0.0, 0.3)
    };
    // Upright the change costs its full weight; 6° over (three scales) almost nothing, where the
    // flat term still charges it all.
    assert!((du_cost(&scaled, 0.0) - 0.09).abs() < 1e-6);
    assert!(du_cost(&scaled, 6.0) < 0.001 * 0.09);
    assert!((du_cost(&flat, 6.0) - 0.09).abs() < 1e-6);
    assert!(du_cost(&scaled, 1.0) > du_cost(&scaled, 2.0));
    // Left at 0 it is not written, so configurations from before it read and write the same.
    let toml = toml::to_string(&d).unwrap();
    assert!(!toml.contains("smoothness_scale_deg"), "{toml}");
    assert!(
        toml::to_string(&scaled)
            .unwrap()
            .contains("smoothness_scale_deg = 2.0")
    );
}
