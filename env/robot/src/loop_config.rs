//! The simulator's side of the loop contract: the [`LoopConfig`] a training configuration
//! means, derived in this one function. The environment builds its firmware loop from it, and
//! the trainer stores it in every robot checkpoint, so the exporter hands the chip exactly the
//! loop the policy was trained in.

use epersist_firmware::safety::SafetyConfig;
use epersist_firmware::{Actuation, BalanceGains, Feature, LoopConfig, Observation, SensingConfig};

use epersist_firmware::{DriveMode, MotorCommand, SpeedEstimatorConfig};

use crate::config::{EnvConfigError, RobotEnvConfig};
use crate::motor::MotorModel;
use crate::params::RobotParams;
use crate::wheeled::WheeledConstants;

/// The loop `cfg` trains in, with the PID cascade's `gains`: sensing from `control_dt`,
/// `filter_alpha`, `zeroing_samples` and `dlpf`; the observation's `observation` features then
/// `action_history` past actions; actuation from `dead_zone_compensation` and `drive_mode`; the
/// speed estimator of the nominal robot `cfg.robot` (the robot a user believes they have, not an
/// episode's randomised one; [`estimator_config`]); battery compensation at its
/// `battery_voltage`; the safety limits at the tick rate. Refuses a configuration the loop
/// cannot run, naming the `sim.` key.
pub fn loop_config(
    cfg: &RobotEnvConfig,
    gains: BalanceGains,
) -> Result<LoopConfig, EnvConfigError> {
    let err = |key: &str, e: epersist_firmware::ConfigError| EnvConfigError {
        key: format!("sim.{key}"),
        reason: e.to_string(),
    };
    if cfg.action_history > epersist_firmware::loop_config::MAX_HISTORY {
        return Err(EnvConfigError {
            key: "sim.action_history".into(),
            reason: format!(
                "the firmware loop keeps at most {} past actions",
                epersist_firmware::loop_config::MAX_HISTORY
            ),
        });
    }
    let config = LoopConfig {
        sensing: SensingConfig {
            alpha: cfg.filter_alpha,
            dt: cfg.control_dt,
            zeroing_samples: cfg.zeroing_samples,
            dlpf: cfg.dlpf,
            ..SensingConfig::default()
        },
        decision_ticks: cfg.decision_ticks,
        observation: observation(cfg)?,
        actuation: Actuation::new(cfg.dead_zone_compensation, cfg.drive_mode)
            .map_err(|e| err("dead_zone_compensation", e))?
            .with_reversal_band(cfg.reversal_band)
            .map_err(|e| err("reversal_band", e))?,
        estimator: estimator_config(cfg),
        gains,
        nominal_battery_v: cfg.robot.battery_voltage,
        safety: SafetyConfig::at_tick(cfg.control_dt),
    };
    config.validate().map_err(|e| {
        let key = match e.field.split('.').next() {
            Some("sensing") => "filter_alpha",
            Some("estimator") => "robot",
            Some("balance") | Some("pid") => "gains",
            _ => "control_dt",
        };
        err(key, e)
    })?;
    Ok(config)
}

/// The observation `cfg` asks for: its `observation` features, then `action_history` past
/// actions.
fn observation(cfg: &RobotEnvConfig) -> Result<Observation, EnvConfigError> {
    let mut features = cfg.observation.clone();
    features.extend((0..cfg.action_history).map(|k| Feature::PastAction(k as u8)));
    Observation::new(&features).map_err(|e| EnvConfigError {
        key: "sim.observation".into(),
        reason: e.to_string(),
    })
}

/// The speed estimator the loop of `cfg` runs: the motor model's of its nominal robot, the
/// time constant scaled by `estimator_time_constant_scale`.
pub fn estimator_config(cfg: &RobotEnvConfig) -> SpeedEstimatorConfig {
    let mut e = speed_estimator_config(&cfg.robot);
    e.time_constant *= cfg.estimator_time_constant_scale;
    e
}

/// The firmware's encoderless speed estimate for robot `p`: the brake-mode no-load speed at full
/// command (after gear friction) and the loaded time constant `((M+m)·r² + I_w) / Σk` of the
/// wheels following the command with the whole robot on them.
pub fn speed_estimator_config(p: &RobotParams) -> SpeedEstimatorConfig {
    let m = MotorModel::new(p);
    let k = WheeledConstants::new(p);
    let full = m.drive(
        MotorCommand {
            duty: 1.0,
            direction: epersist_firmware::Direction::Forward,
        },
        DriveMode::Brake,
    );
    let r = k.radius;
    let inertia = (k.wheel_mass + k.body_mass) * r * r + k.wheel_inertia;
    SpeedEstimatorConfig {
        full_speed: full.target,
        wheel_radius: r,
        time_constant: inertia / (2.0 * full.factor),
    }
}
