//! Settings of the robot environments: timing, observation, reward, randomisation.

use epersist_firmware::DriveMode;
use epersist_firmware::mpu6050::Dlpf;
use serde::{Deserialize, Serialize};

use super::imu::ImuParams;
use super::params::RobotParams;
use super::rapier_plant::PhysicsSettings;

/// Reward weights. Per decision `r = clamp(1 − w_p·(θ/θ_max)² − w_v·min((v/v_s)², 1) − w_u·u² −
/// w_Δu·(u − u_prev)², 0, 1)`, with θ the true pitch, v the true forward speed (drift) and u the
/// action; so a step earns at most 1 and an episode at most its number of decisions.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RewardConfig {
    /// Weight of the squared, normalised pitch (w_p).
    pub pitch: f32,
    /// Weight of the squared, normalised forward speed (w_v).
    pub speed: f32,
    /// Speed scale v_s, m/s.
    pub speed_scale: f32,
    /// Weight of the squared action (w_u).
    pub effort: f32,
    /// Weight of the squared action change, the smoothness term (w_Δu).
    pub smoothness: f32,
}

impl Default for RewardConfig {
    fn default() -> Self {
        Self {
            pitch: 1.0,
            speed: 0.1,
            speed_scale: 0.5,
            effort: 0.05,
            smoothness: 0.2,
        }
    }
}

/// Per-episode domain randomisation, drawn from the environment's seeded generator.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Randomization {
    /// On/off (off in tests, on in training configs).
    pub enabled: bool,
    /// Relative spread of body, pendulum and wheel masses (uniform ±).
    pub mass: f32,
    /// Relative spread of the CoM and pendulum heights.
    pub com_height: f32,
    /// Relative spread of the ground friction.
    pub friction: f32,
    /// Relative spread of motor stall torque, no-load speed and battery voltage.
    pub motor: f32,
    /// Absolute spread of the motors' dead zone around its nominal value (duty).
    pub dead_zone: f32,
    /// Relative spread of the IMU noise densities.
    pub imu_noise: f32,
    /// Largest extra latency in control ticks (uniform 0..=n).
    pub latency_ticks: u32,
}

impl Default for Randomization {
    fn default() -> Self {
        Self {
            enabled: false,
            mass: 0.1,
            com_height: 0.1,
            friction: 0.2,
            motor: 0.1,
            dead_zone: 0.05,
            imu_noise: 0.5,
            latency_ticks: 1,
        }
    }
}

/// Everything a robot environment is configured by.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RobotEnvConfig {
    /// The robot.
    pub robot: RobotParams,
    /// The IMU's imperfections.
    pub imu: ImuParams,
    /// rapier3d settings (the wheeled model uses only `substeps`).
    pub physics: PhysicsSettings,
    /// Control period, s (5 ms, 200 Hz, a usual MPU6050 + ESP32 loop).
    pub control_dt: f32,
    /// Control ticks per policy decision (2: the policy acts at 100 Hz, so with γ = 0.99 it sees
    /// a horizon of 1/(1 − γ) = 100 decisions = 1 s; γ 0.99 at 200 Hz would be only 0.5 s).
    pub decision_ticks: u32,
    /// Control ticks between computing a command and the motors receiving it.
    pub latency_ticks: u32,
    /// Episode length, s (10 s).
    pub episode_seconds: f32,
    /// Terminate past this true pitch, degrees (30°).
    pub max_pitch_deg: f32,
    /// Start pitch drawn uniformly in ± this, degrees (10°).
    pub start_pitch_deg: f32,
    /// Past actions in the observation.
    pub action_history: usize,
    /// Add wheel speed and position (a robot with wheel encoders; the paper's has none).
    pub encoders: bool,
    /// L298N drive mode, shared with the firmware: `"brake"` (PWM on IN1–IN4) or `"coast"`
    /// (PWM on ENA/ENB); it is wiring, so the board's build checks it.
    pub drive_mode: DriveMode,
    /// The firmware's dead-zone compensation duty.
    pub dead_zone_compensation: f32,
    /// Complementary filter α.
    pub filter_alpha: f32,
    /// Gyro zeroing samples at each episode's start (the robot held still).
    pub zeroing_samples: u16,
    /// The MPU6050's digital low-pass filter (`DLPF_CFG`), as the firmware programs it and the
    /// IMU model filters: `"hz42"` (44 Hz accel, 42 Hz gyro, ≈ 5 ms delay) by default.
    pub dlpf: Dlpf,
    /// Reward weights.
    pub reward: RewardConfig,
    /// Domain randomisation.
    pub randomize: Randomization,
}

impl Default for RobotEnvConfig {
    fn default() -> Self {
        Self {
            robot: RobotParams::default(),
            imu: ImuParams::default(),
            physics: PhysicsSettings::default(),
            control_dt: 0.005,
            decision_ticks: 2,
            latency_ticks: 0,
            episode_seconds: 10.0,
            max_pitch_deg: 30.0,
            start_pitch_deg: 10.0,
            action_history: 2,
            encoders: false,
            drive_mode: DriveMode::Brake,
            dead_zone_compensation: epersist_firmware::Actuation::DEFAULT_DEAD_ZONE,
            filter_alpha: epersist_firmware::ComplementaryFilter::DEFAULT_ALPHA,
            zeroing_samples: epersist_firmware::GyroZeroing::DEFAULT_SAMPLES,
            dlpf: epersist_firmware::SensingConfig::default().dlpf,
            reward: RewardConfig::default(),
            randomize: Randomization::default(),
        }
    }
}

/// A setting that cannot work, named by its key.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("invalid `{key}`: {reason}")]
pub struct EnvConfigError {
    /// The key, e.g. `sim.control_dt` or `sim.robot.body_mass`.
    pub key: String,
    /// What is wrong.
    pub reason: String,
}

impl RobotEnvConfig {
    /// Decisions per episode (the episode's largest possible return).
    pub fn decisions_per_episode(&self) -> u32 {
        (self.episode_seconds / (self.control_dt * self.decision_ticks as f32)).round() as u32
    }

    /// Checks every value; the error names the key.
    pub fn validate(&self) -> Result<(), EnvConfigError> {
        let bad = |key: &str, reason: &str| {
            Err(EnvConfigError {
                key: format!("sim.{key}"),
                reason: reason.into(),
            })
        };
        self.robot.validate().map_err(|e| EnvConfigError {
            key: format!("sim.robot.{}", e.field),
            reason: e.to_string(),
        })?;
        let pos = |v: f32| v.is_finite() && v > 0.0;
        if !(pos(self.control_dt) && self.control_dt <= 0.1) {
            return bad("control_dt", "must be in (0, 0.1] seconds");
        }
        if self.decision_ticks == 0 || self.decision_ticks > 100 {
            return bad("decision_ticks", "must be in 1..=100");
        }
        if self.latency_ticks > 100 {
            return bad("latency_ticks", "must be at most 100");
        }
        if !pos(self.episode_seconds) || self.decisions_per_episode() == 0 {
            return bad("episode_seconds", "must allow at least one decision");
        }
        if !(pos(self.max_pitch_deg) && self.max_pitch_deg < 90.0) {
            return bad("max_pitch_deg", "must be in (0, 90)");
        }
        if !(self.start_pitch_deg.is_finite()
            && self.start_pitch_deg >= 0.0
            && self.start_pitch_deg < self.max_pitch_deg)
        {
            return bad("start_pitch_deg", "must be in [0, max_pitch_deg)");
        }
        if self.action_history > 16 {
            return bad("action_history", "must be at most 16");
        }
        if !(self.dead_zone_compensation.is_finite()
            && (0.0..0.95).contains(&self.dead_zone_compensation))
        {
            return bad("dead_zone_compensation", "must be a duty in [0, 0.95)");
        }
        if !(self.filter_alpha.is_finite() && (0.0..=1.0).contains(&self.filter_alpha)) {
            return bad("filter_alpha", "must be in [0, 1]");
        }
        if self.zeroing_samples == 0 {
            return bad("zeroing_samples", "must be at least 1");
        }
        if self.physics.substeps == 0 || self.physics.substeps > 100 {
            return bad("physics.substeps", "must be in 1..=100");
        }
        if self.physics.solver_iterations == 0 || self.physics.solver_iterations > 100 {
            return bad("physics.solver_iterations", "must be in 1..=100");
        }
        let r = &self.reward;
        if [r.pitch, r.speed, r.effort, r.smoothness]
            .iter()
            .any(|w| !(w.is_finite() && *w >= 0.0))
            || !pos(r.speed_scale)
        {
            return bad(
                "reward",
                "weights must be non-negative and speed_scale positive",
            );
        }
        let z = &self.randomize;
        if [z.mass, z.com_height, z.friction, z.motor, z.imu_noise]
            .iter()
            .any(|v| !(v.is_finite() && (0.0..0.9).contains(v)))
        {
            return bad("randomize", "relative spreads must be in [0, 0.9)");
        }
        if !(z.dead_zone.is_finite() && (0.0..0.5).contains(&z.dead_zone)) {
            return bad("randomize.dead_zone", "must be in [0, 0.5)");
        }
        Ok(())
    }
}
