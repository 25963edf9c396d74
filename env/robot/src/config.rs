//! Settings of the robot environments: timing, observation, reward, randomisation.

use epersist_firmware::mpu6050::Dlpf;
use epersist_firmware::{DriveMode, Feature};
use serde::{Deserialize, Serialize};

use crate::imu::ImuParams;
use crate::params::RobotParams;
use crate::rapier_plant::PhysicsSettings;

/// Reward weights and scales. Per decision
/// `r = clamp(1 − Σ_i w_i·(1 − exp(−(e_i/s_i)²)) − w_x·(1 − exp(−|e_x|/s_x)) − w_u·u² −
/// w_Δu·g(θ)·(u − u_prev)², 0, 1)` over the errors `e_i`: the true pitch, the true pitch rate and the
/// true forward speed minus the speed command; `e_x` is the true position along the heading
/// minus the setpoint that integrates the command. Each squared kernel costs `w·(e/s)²` near
/// zero, so a 1° lean still costs `w_p·(1/s_p)²` (0.019 per step at the defaults: above the
/// advantage noise), and saturates at `w` far out, so recovering from 10° is not a cliff. The
/// position kernel is linear near zero (a squared one left 0.3 m of drift unpunished) and
/// saturates over metres. `g(θ)` is 1, or with a smoothness scale `s_Δu` the pitch kernel's
/// complement `exp(−(θ/s_Δu)²)`: changes of output then cost near upright and not when the
/// robot is knocked over, so a smooth policy may still answer a push at once. A step earns at
/// most 1, an episode at most its number of decisions.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RewardConfig {
    /// Weight of the pitch kernel (w_p).
    pub pitch: f32,
    /// Pitch scale s_p, degrees.
    pub pitch_scale_deg: f32,
    /// Weight of the pitch-rate kernel.
    pub rate: f32,
    /// Pitch-rate scale, rad/s.
    pub rate_scale: f32,
    /// Weight of the speed-tracking kernel (true speed − command).
    pub speed: f32,
    /// Speed-tracking scale, m/s.
    pub speed_scale: f32,
    /// Weight of the position kernel (true position − integrated command).
    pub position: f32,
    /// Position scale, m.
    pub position_scale: f32,
    /// Weight of the squared action (w_u).
    pub effort: f32,
    /// Weight of the squared action change, the smoothness term (w_Δu).
    pub smoothness: f32,
    /// Pitch scale of the smoothness term, degrees (s_Δu): its weight falls as
    /// `exp(−(θ/s_Δu)²)` away from upright (0: the same weight at every pitch, and then left out
    /// of configurations).
    #[serde(skip_serializing_if = "is_zero")]
    pub smoothness_scale_deg: f32,
    /// Cost of a reversal: the output changing sign from one decision to the next, which the
    /// dead-zone compensation turns into a duty jump of at least twice the compensated dead
    /// zone (0: none, and then left out of configurations).
    #[serde(skip_serializing_if = "is_zero")]
    pub reversal: f32,
}

impl Default for RewardConfig {
    fn default() -> Self {
        Self {
            pitch: 0.3,
            pitch_scale_deg: 4.0,
            rate: 0.1,
            rate_scale: 1.0,
            speed: 0.2,
            speed_scale: 0.1,
            position: 0.6,
            position_scale: 0.25,
            effort: 0.05,
            smoothness: 0.2,
            smoothness_scale_deg: 0.0,
            reversal: 0.0,
        }
    }
}

impl RewardConfig {
    /// The reward of one decision with pitch `pitch` (rad), rate (rad/s), speed and position
    /// tracking errors (m/s, m), output `u` and the change from the previous output `du`.
    pub fn reward(
        &self,
        pitch: f32,
        rate: f32,
        speed_error: f32,
        position_error: f32,
        u: f32,
        du: f32,
    ) -> f32 {
        let kernel = |w: f32, e: f32, s: f32| w * (1.0 - (-(e / s) * (e / s)).exp());
        let smoothness = if self.smoothness_scale_deg > 0.0 {
            let e = pitch.to_degrees() / self.smoothness_scale_deg;
            self.smoothness * (-e * e).exp()
        } else {
            self.smoothness
        };
        let cost = kernel(self.pitch, pitch.to_degrees(), self.pitch_scale_deg)
            + kernel(self.rate, rate, self.rate_scale)
            + kernel(self.speed, speed_error, self.speed_scale)
            + self.position * (1.0 - (-(position_error / self.position_scale).abs()).exp())
            + self.effort * u * u
            + smoothness * du * du
            + self.reversal * f32::from(u8::from(u * (u - du) < 0.0));
        (1.0 - cost).clamp(0.0, 1.0)
    }
}

/// The commands an episode follows while training: a piecewise-constant forward speed (steps
/// within ±`max_speed`, each held a uniform `hold_min_s..hold_max_s`, zero with
/// `zero_probability`) and a turn command drawn the same way within ±`max_turn` (the yaw rate
/// the firmware loop holds outside the policy, `TURN` on the link). Evaluation
/// episodes take their commands from the scenario only.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct CommandConfig {
    /// On/off (off in tests, on in the training defaults).
    pub enabled: bool,
    /// Largest speed command, m/s (the link's `SPEED` limit).
    pub max_speed: f32,
    /// Largest turn command, rad/s (a differential duty with `differential_turn`).
    pub max_turn: f32,
    /// Draws raw differential outputs instead of yaw rates, as every training did before the
    /// loop held yaw (the committed reference policy was trained so, with `max_turn = 0.1`);
    /// off by default and then left out of configurations.
    #[serde(skip_serializing_if = "is_false")]
    pub differential_turn: bool,
    /// Shortest hold of a command, s.
    pub hold_min_s: f32,
    /// Longest hold of a command, s.
    pub hold_max_s: f32,
    /// Probability that a drawn command is zero (standing still is the common case).
    pub zero_probability: f32,
}

impl Default for CommandConfig {
    fn default() -> Self {
        Self {
            enabled: false,
            max_speed: epersist_firmware::protocol::limits::SPEED,
            // About what a differential of 0.1 turned the standing robot at (0.42 rad/s).
            max_turn: 0.4,
            differential_turn: false,
            hold_min_s: 2.0,
            hold_max_s: 5.0,
            zero_probability: 0.3,
        }
    }
}

/// Whether a switch is off (left out of configurations, see
/// [`CommandConfig::differential_turn`]).
fn is_false(v: &bool) -> bool {
    !*v
}

/// Whether a setting is at 0 (left out of configurations, see [`Randomization::motor_mismatch`]).
fn is_zero(v: &f32) -> bool {
    *v == 0.0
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
    /// Relative spread of each wheel's motor apart from the pair's draw (stall torque and
    /// no-load speed, the left and the right drawn separately, uniform ±): no two motors match,
    /// so a robot without a heading loop veers. 0 (the struct's default; the training defaults
    /// draw ±5 %) draws nothing, and configurations then leave it out, so runs and files from
    /// before it existed are read and reproduced as they were.
    #[serde(skip_serializing_if = "is_zero")]
    pub motor_mismatch: f32,
    /// Absolute spread of the motors' dead zone around its nominal value (duty).
    pub dead_zone: f32,
    /// Relative spread of the IMU noise densities.
    pub imu_noise: f32,
    /// Largest extra latency in control ticks (uniform 0..=n).
    pub latency_ticks: u32,
    /// Pushes per second during an episode (at random decisions, a Poisson process): the
    /// disturbances a standing robot meets, so a policy learns to recover from them.
    pub push_rate_hz: f32,
    /// Largest push, N·s (uniform in ±this, at the chassis' centre of mass).
    pub push_impulse: f32,
}

impl Default for Randomization {
    fn default() -> Self {
        Self {
            enabled: false,
            mass: 0.1,
            com_height: 0.1,
            friction: 0.2,
            motor: 0.1,
            motor_mismatch: 0.0,
            dead_zone: 0.05,
            imu_noise: 0.5,
            latency_ticks: 1,
            push_rate_hz: 0.15,
            push_impulse: 0.2,
        }
    }
}

/// Pitch beyond which an episode ends as a fall by default, degrees (also what a capture log
/// counts as fallen).
pub const DEFAULT_MAX_PITCH_DEG: f32 = 30.0;

/// What the classical controllers see, plus the command: the default observation.
pub const FULL_OBSERVATION: [Feature; 5] = [
    Feature::Pitch,
    Feature::PitchRate,
    Feature::EstimatedSpeed,
    Feature::PositionError,
    Feature::SpeedCommand,
];

/// The observation policies were trained on before speed and position were observed (what a
/// configuration without `observation` meant then).
pub const PITCH_OBSERVATION: [Feature; 2] = [Feature::Pitch, Feature::PitchRate];

/// The largest termination pitch an episode may have, degrees (the validation table's bound).
pub use epersist_ranges::MAX_PITCH_LIMIT_DEG;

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
    /// The observation's features before the past actions (which `action_history` adds), as
    /// the firmware loop computes them: `pitch`, `pitch_rate`, `estimated_speed`,
    /// `position_error`, `speed_command`.
    pub observation: Vec<Feature>,
    /// Past actions in the observation.
    pub action_history: usize,
    /// Add wheel speed and position (a robot with wheel encoders; the paper's has none).
    pub encoders: bool,
    /// L298N drive mode, shared with the firmware: `"brake"` (PWM on IN1–IN4) or `"coast"`
    /// (PWM on ENA/ENB); it is wiring, so the board's build checks it.
    pub drive_mode: DriveMode,
    /// The firmware's dead-zone compensation duty.
    pub dead_zone_compensation: f32,
    /// The loop's reversal band, controller output (`Actuation::settle`): a decision that would
    /// start or reverse the motors with |u| below it rests them at 0 instead. 0 (the default):
    /// none, and then left out of configurations.
    #[serde(skip_serializing_if = "is_zero")]
    pub reversal_band: f32,
    /// The speed estimator's time constant as a multiple of the motor model's (1: the model's).
    /// Below 1 the estimate leads the wheels, a phase lead for the controllers that act on it:
    /// the shipped PID gains rely on the lead the defaults' estimator has on weaker motors
    /// (the guide's "Fitting the simulator" (docs/src/sysid.md)). A loop design value, not a robot fact.
    #[serde(skip_serializing_if = "is_model_time_constant")]
    pub estimator_time_constant_scale: f32,
    /// Complementary filter α.
    pub filter_alpha: f32,
    /// Gyro zeroing samples at each episode's start (the robot held still).
    pub zeroing_samples: u16,
    /// The MPU6050's digital low-pass filter (`DLPF_CFG`), as the firmware programs it and the
    /// IMU model filters: `"hz42"` (44 Hz accel, 42 Hz gyro, ≈ 5 ms delay) by default.
    pub dlpf: Dlpf,
    /// Reward weights.
    pub reward: RewardConfig,
    /// Speed and turn commands during training.
    pub commands: CommandConfig,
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
            max_pitch_deg: DEFAULT_MAX_PITCH_DEG,
            start_pitch_deg: 10.0,
            observation: FULL_OBSERVATION.to_vec(),
            action_history: 2,
            encoders: false,
            drive_mode: DriveMode::Brake,
            dead_zone_compensation: epersist_firmware::Actuation::DEFAULT_DEAD_ZONE,
            reversal_band: 0.0,
            estimator_time_constant_scale: 1.0,
            filter_alpha: epersist_firmware::ComplementaryFilter::DEFAULT_ALPHA,
            zeroing_samples: epersist_firmware::GyroZeroing::DEFAULT_SAMPLES,
            dlpf: epersist_firmware::SensingConfig::default().dlpf,
            reward: RewardConfig::default(),
            commands: CommandConfig::default(),
            randomize: Randomization::default(),
        }
    }
}

/// The default scale is left out of what a configuration writes, so checkpoints and files
/// written before it existed and after stay byte for byte the same.
fn is_model_time_constant(scale: &f32) -> bool {
    *scale == 1.0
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
    /// Seconds per decision (`control_dt` × `decision_ticks`).
    pub fn decision_seconds(&self) -> f32 {
        self.control_dt * self.decision_ticks as f32
    }

    /// Decisions per episode (the episode's largest possible return).
    pub fn decisions_per_episode(&self) -> u32 {
        self.decisions_in(self.episode_seconds)
    }

    /// Decisions in `seconds`, to the nearest one.
    pub fn decisions_in(&self, seconds: f32) -> u32 {
        (seconds / self.decision_seconds()).round() as u32
    }

    /// Checks every value; the error names the key. Each number's range is the validation
    /// table's ([`epersist_ranges::TABLE`], under `sim.`); what is checked here is what a
    /// range cannot say: rules between values and the observation's features.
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
        let doc = serde_json::to_value(self).map_err(|e| EnvConfigError {
            key: "sim".into(),
            reason: e.to_string(),
        })?;
        epersist_ranges::check_at("sim", &doc).map_err(|e| EnvConfigError {
            reason: e.to_string(),
            key: e.key,
        })?;
        if self.decisions_per_episode() == 0 {
            return bad("episode_seconds", "must allow at least one decision");
        }
        if self.start_pitch_deg >= self.max_pitch_deg {
            return bad("start_pitch_deg", "must be below max_pitch_deg");
        }
        if self.observation.is_empty() || self.observation.len() + self.action_history > 16 {
            return bad(
                "observation",
                "must list 1 or more features, at most 16 with the past actions",
            );
        }
        for (i, f) in self.observation.iter().enumerate() {
            if matches!(f, Feature::PastAction(_)) {
                return bad("observation", "past actions come from `action_history`");
            }
            if self.observation[..i].contains(f) {
                return bad("observation", "each feature at most once");
            }
        }
        if self.commands.hold_max_s < self.commands.hold_min_s {
            return bad("commands.hold_max_s", "must be at least hold_min_s");
        }
        if self.commands.differential_turn
            && self.commands.max_turn > epersist_firmware::yaw_rate::MAX_DIFFERENTIAL
        {
            return bad(
                "commands.max_turn",
                "with differential_turn it is a duty, at most the loop's largest differential, 0.3 (the default, 0.4, is a yaw rate): set it too, e.g. sim.commands.max_turn=0.1 as the reference was trained",
            );
        }
        Ok(())
    }
}
