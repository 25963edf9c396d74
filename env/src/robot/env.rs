//! The robot as an [`Env`]: plant + motors + MPU6050 model + the firmware's own sensing.

use std::collections::VecDeque;

use epersist_firmware::units::{STANDARD_GRAVITY, deg_to_rad};
use epersist_firmware::{
    Actuation, Attitude, DriveMode, MotorCommand, RawSample, Sensing, SensingConfig, SensingOutput,
};
use rand::RngExt;

use super::config::{EnvConfigError, RobotEnvConfig};
use super::imu::ImuModel;
use super::motor::MotorModel;
use super::params::RobotParams;
use super::plant::{Plant, PlantState};
use super::rapier_plant::RapierPlant;
use super::wheeled::WheeledPlant;
use crate::env::{Env, Step, check_obs, check_shapes};
use crate::error::EnvError;
use crate::rng::{EnvRng, rng_from_seed};
use crate::space::{BoxSpace, Space};

/// The rapier3d robot environment.
pub type TwsbrEnv = RobotEnv<RapierPlant>;
/// The wheeled-pendulum (reduced model) environment.
pub type WheeledEnv = RobotEnv<WheeledPlant>;

/// A self-balancing robot environment over any [`Plant`].
///
/// Observation: `[pitch, pitch_rate, a₋₁, …, a₋ₖ]` (+ `[wheel speed·r, position]` with encoders):
/// pitch and rate are what the firmware computes from the simulated MPU6050 counts (complementary
/// filter, zeroed gyro), not simulator truth. Action: one value in [−1, 1], the controller output
/// both motors receive through the firmware's dead-zone mapping. Reward: see
/// [`super::config::RewardConfig`]; at most 1 per decision.
#[derive(Clone)]
pub struct RobotEnv<P: Plant> {
    config: RobotEnvConfig,
    plant: P,
    rng: EnvRng,
    sensing: Sensing,
    actuation: Actuation,
    drive_mode: DriveMode,
    motor: MotorModel,
    imu: ImuModel,
    params: RobotParams,
    latency: usize,
    queue: VecDeque<MotorCommand>,
    history: Vec<f32>,
    attitude: Attitude,
    prev_imu_velocity: [f32; 3],
    truth: PlantState,
    decisions: u32,
    max_decisions: u32,
    needs_reset: bool,
    obs_space: BoxSpace,
    action_space: Space,
}

impl RobotEnv<RapierPlant> {
    /// The rapier3d robot with `config`.
    pub fn new(config: RobotEnvConfig) -> Result<Self, EnvConfigError> {
        let plant = RapierPlant::new(config.physics);
        Self::with_plant(config, plant)
    }
}

impl RobotEnv<WheeledPlant> {
    /// The wheeled-pendulum model with `config` (RK4 sub-steps from `physics.substeps`, at least 4).
    pub fn new_wheeled(config: RobotEnvConfig) -> Result<Self, EnvConfigError> {
        let plant = WheeledPlant::new(config.physics.substeps.max(4));
        Self::with_plant(config, plant)
    }
}

fn cfg_err(key: &str, e: impl std::fmt::Display) -> EnvConfigError {
    EnvConfigError {
        key: key.into(),
        reason: e.to_string(),
    }
}

impl<P: Plant> RobotEnv<P> {
    /// An environment over `plant`, refusing an unusable configuration.
    pub fn with_plant(config: RobotEnvConfig, plant: P) -> Result<Self, EnvConfigError> {
        config.validate()?;
        let sensing_cfg = SensingConfig {
            alpha: config.filter_alpha,
            dt: config.control_dt,
            zeroing_samples: config.zeroing_samples,
            ..SensingConfig::default()
        };
        let sensing = Sensing::new(sensing_cfg).map_err(|e| cfg_err("sim.filter_alpha", e))?;
        let drive_mode = DriveMode::from(config.drive_mode);
        let actuation = Actuation::new(config.dead_zone_compensation, drive_mode)
            .map_err(|e| cfg_err("sim.dead_zone_compensation", e))?;
        let max = deg_to_rad(config.max_pitch_deg);
        let mut low = vec![-max, -20.0];
        let mut high = vec![max, 20.0];
        low.extend(std::iter::repeat_n(-1.0, config.action_history));
        high.extend(std::iter::repeat_n(1.0, config.action_history));
        if config.encoders {
            low.extend([-5.0, -f32::INFINITY]);
            high.extend([5.0, f32::INFINITY]);
        }
        let obs_space =
            BoxSpace::new(low, high).ok_or_else(|| cfg_err("sim", "observation bounds"))?;
        let imu = ImuModel::new(config.imu.clone(), *sensing.scale(), config.control_dt);
        Ok(Self {
            motor: MotorModel::new(&config.robot),
            params: config.robot.clone(),
            latency: config.latency_ticks as usize,
            queue: VecDeque::new(),
            history: vec![0.0; config.action_history],
            attitude: Attitude::default(),
            prev_imu_velocity: [0.0; 3],
            truth: PlantState::default(),
            decisions: 0,
            max_decisions: config.decisions_per_episode(),
            needs_reset: true,
            action_space: Space::Box(BoxSpace::uniform(1, -1.0, 1.0)),
            obs_space,
            imu,
            sensing,
            actuation,
            drive_mode,
            rng: rng_from_seed(0),
            plant,
            config,
        })
    }

    /// The configuration.
    pub fn config(&self) -> &RobotEnvConfig {
        &self.config
    }

    /// The robot parameters of the current episode (randomised when randomisation is on).
    pub fn episode_params(&self) -> &RobotParams {
        &self.params
    }

    /// The simulator's true state after the last step (for rewards, tests and drift reports).
    pub fn truth(&self) -> PlantState {
        self.truth
    }

    /// What the firmware's sensing computed last.
    pub fn attitude(&self) -> Attitude {
        self.attitude
    }

    /// Pushes the robot: a horizontal impulse in N·s at the chassis' centre of mass, positive
    /// forward, before the next step. Refuses a non-finite impulse.
    pub fn push(&mut self, impulse: f32) -> Result<(), EnvError> {
        if !impulse.is_finite() {
            return Err(EnvError::InvalidAction {
                index: 0,
                value: impulse,
                reason: "a push impulse must be a finite number",
            });
        }
        self.plant.push(impulse);
        self.truth = self.plant.state();
        Ok(())
    }

    /// The firmware's sensing pipeline (for tests that inspect zeroing).
    pub fn sensing(&self) -> &Sensing {
        &self.sensing
    }

    /// Draws this episode's robot, motor, sensor and latency (identity without randomisation).
    fn draw_episode(&mut self) {
        let z = self.config.randomize.clone();
        let mut p = self.config.robot.clone();
        let mut imu_params = self.config.imu.clone();
        self.latency = self.config.latency_ticks as usize;
        if z.enabled {
            let rng = &mut self.rng;
            let mut spread = |s: f32| {
                if s > 0.0 {
                    1.0 + rng.random_range(-s..=s)
                } else {
                    1.0
                }
            };
            p.body_mass *= spread(z.mass);
            p.pendulum_mass *= spread(z.mass);
            p.wheel_mass *= spread(z.mass);
            p.body_com_height *= spread(z.com_height);
            p.pendulum_height *= spread(z.com_height);
            p.friction *= spread(z.friction);
            p.motor_stall_torque *= spread(z.motor);
            p.motor_no_load_speed *= spread(z.motor);
            p.battery_voltage *= spread(z.motor);
            imu_params.gyro_noise_density *= spread(z.imu_noise);
            imu_params.accel_noise_density *= spread(z.imu_noise);
            if z.dead_zone > 0.0 {
                p.motor_dead_zone = (p.motor_dead_zone
                    + self.rng.random_range(-z.dead_zone..=z.dead_zone))
                .clamp(0.0, 0.9);
            }
            self.latency += self.rng.random_range(0..=z.latency_ticks) as usize;
        }
        self.motor = MotorModel::new(&p);
        self.imu = ImuModel::new(imu_params, *self.sensing.scale(), self.config.control_dt);
        self.params = p;
    }

    /// Starts an episode at a given pitch (radians) instead of a random one; `seed` as in `reset`.
    pub fn reset_with_pitch(
        &mut self,
        seed: Option<u64>,
        pitch: f32,
        obs: &mut [f32],
    ) -> Result<(), EnvError> {
        check_obs(&self.obs_space, obs)?;
        if let Some(s) = seed {
            self.rng = rng_from_seed(s);
        }
        self.draw_episode();
        self.imu.draw_unit(&mut self.rng);
        self.plant.reset(&self.params, pitch);
        self.truth = self.plant.state();
        // Start-up: the robot is held still at its start pitch while the firmware zeroes the gyro.
        self.sensing.recalibrate();
        let rest = self.rest_specific_force();
        while !self.sensing.is_calibrated() {
            let raw = self.imu.sample(rest, [0.0; 3], &mut self.rng);
            self.sensing.update(&raw);
        }
        self.prev_imu_velocity = self.truth.imu_velocity;
        let raw = self.imu.sample(rest, [0.0; 3], &mut self.rng);
        if let SensingOutput::Attitude(a) = self.sensing.update(&raw) {
            self.attitude = a;
        }
        self.queue.clear();
        let off = self.actuation.command(0.0);
        self.queue.extend(std::iter::repeat_n(off, self.latency));
        self.history.fill(0.0);
        self.decisions = 0;
        self.needs_reset = false;
        self.write_obs(obs);
        Ok(())
    }

    /// The specific force a still robot's IMU reads, in its axes.
    fn rest_specific_force(&self) -> [f32; 3] {
        let up = [0.0, 0.0, STANDARD_GRAVITY];
        self.truth
            .world_to_body
            .map(|row| row.iter().zip(up).map(|(r, u)| r * u).sum())
    }

    fn write_obs(&self, obs: &mut [f32]) {
        obs[0] = self.attitude.pitch;
        obs[1] = self.attitude.pitch_rate;
        let k = self.history.len();
        obs[2..2 + k].copy_from_slice(&self.history);
        if self.config.encoders {
            obs[2 + k] = self.truth.wheel_speed * self.params.wheel_radius();
            obs[3 + k] = self.truth.position;
        }
    }

    /// One control tick: controller output → the firmware's actuation mapping → [`Self::tick_command`].
    fn tick(&mut self, u: f32) {
        let cmd = self.actuation.command(u);
        self.tick_command(cmd);
    }

    /// A raw sample of the robot held still where it stands (what the chip reads while it is
    /// held for gyro zeroing), without advancing time.
    pub fn held_sample(&mut self) -> RawSample {
        let rest = self.rest_specific_force();
        self.imu.sample(rest, [0.0; 3], &mut self.rng)
    }

    /// One control tick driven by a motor command as the chip's PWM and direction pins would
    /// set it (after the configured latency): motors → physics → MPU6050 model. Returns the raw
    /// counts the chip's data registers hold afterwards; for software-in-the-loop runs, which
    /// read termination from [`Self::truth`] themselves.
    pub fn tick_command(&mut self, cmd: MotorCommand) -> RawSample {
        self.queue.push_back(cmd);
        let cmd = self.queue.pop_front().unwrap_or(cmd);
        let drive = self.motor.drive(cmd, self.drive_mode);
        self.plant.set_drives(drive, drive);
        let dt = self.config.control_dt;
        self.plant.step(dt);
        self.truth = self.plant.state();
        let v = self.truth.imu_velocity;
        // Specific force = acceleration of the mounting point − gravity, in the chip's axes; the
        // finite difference over the tick includes the lever-arm terms α×r and ω×(ω×r).
        let f_world: [f32; 3] = std::array::from_fn(|i| {
            (v[i] - self.prev_imu_velocity[i]) / dt + if i == 2 { STANDARD_GRAVITY } else { 0.0 }
        });
        self.prev_imu_velocity = v;
        let f_body = self
            .truth
            .world_to_body
            .map(|row| row.iter().zip(f_world).map(|(r, f)| r * f).sum());
        let raw = self
            .imu
            .sample(f_body, self.truth.omega_body, &mut self.rng);
        if let SensingOutput::Attitude(a) = self.sensing.update(&raw) {
            self.attitude = a;
        }
        raw
    }
}

impl<P: Plant> Env for RobotEnv<P> {
    fn observation_space(&self) -> &BoxSpace {
        &self.obs_space
    }

    fn action_space(&self) -> &Space {
        &self.action_space
    }

    fn reset(&mut self, seed: Option<u64>, obs: &mut [f32]) -> Result<(), EnvError> {
        if let Some(s) = seed {
            self.rng = rng_from_seed(s);
        }
        let max = deg_to_rad(self.config.start_pitch_deg);
        let pitch = if max > 0.0 {
            self.rng.random_range(-max..=max)
        } else {
            0.0
        };
        self.reset_with_pitch(None, pitch, obs)
    }

    fn step(&mut self, action: &[f32], obs: &mut [f32]) -> Result<Step, EnvError> {
        check_shapes(&self.action_space, &self.obs_space, action, obs)?;
        if self.needs_reset {
            return Err(EnvError::NeedsReset);
        }
        let a = action[0];
        if !a.is_finite() {
            return Err(EnvError::InvalidAction {
                index: 0,
                value: a,
                reason: "must be a finite number",
            });
        }
        let u = a.clamp(-1.0, 1.0);
        for _ in 0..self.config.decision_ticks {
            self.tick(u);
        }
        let prev = self.history.first().copied().unwrap_or(0.0);
        if !self.history.is_empty() {
            self.history.rotate_right(1);
            self.history[0] = u;
        }
        self.decisions += 1;
        let t = self.truth;
        let max = deg_to_rad(self.config.max_pitch_deg);
        let terminated = t.pitch.abs() > max || t.body_on_ground || !t.pitch.is_finite();
        let truncated = !terminated && self.decisions >= self.max_decisions;
        let w = &self.config.reward;
        let reward = if terminated {
            0.0
        } else {
            let p = t.pitch / max;
            let v = (t.speed / w.speed_scale).powi(2).min(1.0);
            let du = u - prev;
            (1.0 - w.pitch * p * p - w.speed * v - w.effort * u * u - w.smoothness * du * du)
                .clamp(0.0, 1.0)
        };
        self.needs_reset = terminated || truncated;
        self.write_obs(obs);
        Ok(Step {
            reward,
            terminated,
            truncated,
        })
    }

    fn max_episode_return(&self) -> Option<f32> {
        Some(self.max_decisions as f32)
    }

    fn position(&self) -> Option<f32> {
        Some(self.truth.position)
    }

    fn step_cost_hint_ns(&self) -> u32 {
        5_000 * self.config.decision_ticks
    }
}
