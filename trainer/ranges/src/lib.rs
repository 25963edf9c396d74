//! The one validation table: every numeric setting a user can give — the training configuration
//! (`train`, and every checkpoint's configuration when `eval`, `export`, `analyze` or `--resume`
//! load it) and the control file (`eval`, `analyze`, `tune-pid`) — with its physical range and
//! unit. Values are checked on the serialised document, so a non-finite number (which JSON holds
//! as `null`) is refused like any other value outside its range, and the error names the key.
//!
//! Every `validate` checks against it — the training configuration's, the learner's
//! (`A2cConfig`), the robot environment's (`RobotEnvConfig`, with [`check_at`] on its section)
//! and the robot's parameters (`RobotParams`) — so each bound is written once; those keep only
//! the rules between values (a start pitch below the termination pitch, a driver drop below the
//! battery's voltage). This crate sits below all of them: it depends on the firmware's limits
//! alone.
//!
//! Ranges are physical or practical limits, far beyond anything reasonable but tight enough that
//! a value inside them cannot hang or overflow a run (e.g. a 1e30 kg body, a gyro so noisy that
//! start-up zeroing never finishes). Table 1 values and datasheet figures are cited in
//! `RobotParams` and `ImuParams`, where the defaults are.

use serde_json::Value;

/// The largest termination pitch an episode may have, degrees: beyond 90° the body is past
/// horizontal and the IMU's tilt estimate wraps.
pub const MAX_PITCH_LIMIT_DEG: f32 = 89.0;

/// One rule: a dotted key (`*` matches any one segment), the closed range `[lo, hi]` (with
/// `open_lo`: `(lo, hi]`), and the unit for messages.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Range {
    /// The dotted key, e.g. `sim.robot.body_mass`; array elements share their array's key.
    pub key: &'static str,
    /// Smallest value.
    pub lo: f64,
    /// Largest value.
    pub hi: f64,
    /// `lo` itself is refused.
    pub open_lo: bool,
    /// Unit, for messages (`""` for none).
    pub unit: &'static str,
}

const fn closed(key: &'static str, lo: f64, hi: f64, unit: &'static str) -> Range {
    Range {
        key,
        lo,
        hi,
        open_lo: false,
        unit,
    }
}

const fn positive(key: &'static str, hi: f64, unit: &'static str) -> Range {
    Range {
        key,
        lo: 0.0,
        hi,
        open_lo: true,
        unit,
    }
}

/// Every numeric key of the training configuration and of a control file.
pub const TABLE: &[Range] = &[
    // The run.
    closed("seed", 0.0, u64::MAX as f64, ""),
    closed("steps", 1.0, 1e10, "environment steps"),
    closed("envs", 1.0, 4096.0, "environments"),
    closed("target_return", -1e9, 1e9, ""),
    closed("eval.interval_steps", 1.0, 1e10, "environment steps"),
    closed("eval.episodes", 1.0, 10_000.0, "episodes"),
    closed("eval.track_episodes", 0.0, 10_000.0, "episodes"),
    closed("eval.start_fraction", 0.0, 1.0, ""),
    // The learner.
    closed("agent.n_steps", 1.0, 4096.0, "steps"),
    closed("agent.gamma", 0.0, 1.0, ""),
    closed("agent.gae_lambda", 0.0, 1.0, ""),
    closed("agent.ent_coef", 0.0, 1.0, ""),
    closed("agent.vf_coef", 0.0, 100.0, ""),
    positive("agent.max_grad_norm", 1e3, ""),
    positive("agent.learning_rate", 1.0, ""),
    positive("agent.obs_clip", 1e3, "standard deviations"),
    positive("agent.reward_clip", 1e3, "standard deviations"),
    closed("agent.hidden", 1.0, 1024.0, "units per layer"),
    closed("agent.critic_hidden", 1.0, 1024.0, "units per layer"),
    closed("agent.log_std_init", -5.0, 5.0, ""),
    closed("agent.sde_sample_freq", -1.0, 1e6, "steps"),
    closed("agent.batch_size", 1.0, 1_048_576.0, "rows"),
    closed("agent.n_epochs", 1.0, 1000.0, "epochs"),
    positive("agent.clip_range", 10.0, ""),
    positive("agent.clip_range_vf", 1e6, ""),
    positive("agent.target_kl", 100.0, ""),
    closed("agent.smooth_temporal", 0.0, 100.0, ""),
    closed("agent.smooth_spatial", 0.0, 100.0, ""),
    closed("agent.smooth_sigma", 0.0, 10.0, "standard deviations"),
    closed("agent.optimizer.alpha", 0.0, 0.999_999, ""),
    closed("agent.optimizer.beta1", 0.0, 0.999_999, ""),
    closed("agent.optimizer.beta2", 0.0, 0.999_999, ""),
    positive("agent.optimizer.eps", 1.0, ""),
    // The simulation and the loop it runs.
    positive("sim.control_dt", 0.1, "s"),
    closed("sim.decision_ticks", 1.0, 100.0, "ticks"),
    closed("sim.latency_ticks", 0.0, 100.0, "ticks"),
    positive("sim.episode_seconds", 3600.0, "s"),
    positive("sim.max_pitch_deg", MAX_PITCH_LIMIT_DEG as f64, "degrees"),
    closed("sim.start_pitch_deg", 0.0, 89.0, "degrees"),
    closed("sim.action_history", 0.0, 8.0, "actions"),
    closed(
        "sim.dead_zone_compensation",
        0.0,
        epersist_firmware::Actuation::MAX_DEAD_ZONE,
        "duty",
    ),
    closed(
        "sim.reversal_band",
        0.0,
        epersist_firmware::Actuation::MAX_REVERSAL_BAND,
        "controller output",
    ),
    closed(
        "sim.estimator_time_constant_scale",
        0.05,
        20.0,
        "× the model's",
    ),
    closed("sim.filter_alpha", 0.0, 1.0, ""),
    closed("sim.zeroing_samples", 1.0, 65_535.0, "samples"),
    closed("sim.physics.substeps", 1.0, 100.0, ""),
    closed("sim.physics.solver_iterations", 1.0, 100.0, ""),
    closed("sim.physics.pgs_iterations", 1.0, 100.0, ""),
    // The robot (Table 1 and the named assumptions: RobotParams).
    // Lower bounds: 1 g — the linear models degenerate (and the analysis iterates for ever) as
    // a mass goes to 0.
    closed("sim.robot.body_mass", 0.001, 100.0, "kg"),
    closed("sim.robot.pendulum_mass", 0.001, 100.0, "kg"),
    positive("sim.robot.wheel_diameter", 1.0, "m"),
    positive("sim.robot.wheel_spacing", 2.0, "m"),
    positive("sim.robot.friction", 10.0, ""),
    positive("sim.robot.body_com_height", 2.0, "m"),
    positive("sim.robot.pendulum_height", 2.0, "m"),
    positive("sim.robot.body_width", 2.0, "m"),
    positive("sim.robot.body_depth", 2.0, "m"),
    positive("sim.robot.body_height", 2.0, "m"),
    closed("sim.robot.wheel_mass", 0.001, 10.0, "kg"),
    positive("sim.robot.gear_ratio", 1000.0, ""),
    positive("sim.robot.rotor_inertia", 1e-2, "kg·m²"),
    positive("sim.robot.motor_nominal_voltage", 48.0, "V"),
    positive("sim.robot.motor_no_load_speed", 1000.0, "rad/s"),
    positive("sim.robot.motor_stall_torque", 100.0, "N·m"),
    closed("sim.robot.gear_friction", 0.0, 1.0, "N·m·s/rad"),
    positive("sim.robot.battery_voltage", 48.0, "V"),
    closed("sim.robot.driver_drop", 0.0, 10.0, "V"),
    closed("sim.robot.motor_dead_zone", 0.0, 0.9, "duty"),
    positive("sim.robot.imu_height", 2.0, "m"),
    // The IMU's imperfections (ImuParams; datasheet figures there): up to 20× the datasheet's
    // noise, beyond which start-up zeroing cannot tell a still robot from a moving one.
    closed("sim.imu.gyro_noise_density", 0.0, 0.1, "°/s/√Hz"),
    closed("sim.imu.accel_noise_density", 0.0, 0.01, "g/√Hz"),
    closed("sim.imu.gyro_residual_std", 0.0, 5.0, "°/s"),
    closed("sim.imu.accel_residual_std", 0.0, 0.2, "g"),
    closed("sim.imu.gyro_bias_walk", 0.0, 1.0, "°/s/√s"),
    // Reward weights.
    closed("sim.reward.*", 0.0, 100.0, ""),
    positive("sim.reward.pitch_scale_deg", 90.0, "degrees"),
    positive("sim.reward.rate_scale", 100.0, "rad/s"),
    positive("sim.reward.speed_scale", 10.0, "m/s"),
    positive("sim.reward.position_scale", 100.0, "m"),
    // Commands during training (the speed limit is the link's: RobotEnvConfig checks it).
    closed(
        "sim.commands.max_speed",
        0.0,
        epersist_firmware::protocol::limits::SPEED as f64,
        "m/s",
    ),
    closed(
        "sim.commands.max_turn",
        0.0,
        epersist_firmware::protocol::limits::TURN as f64,
        "rad/s (a duty within ±0.3 with `differential_turn`)",
    ),
    positive("sim.commands.hold_min_s", 3600.0, "s"),
    positive("sim.commands.hold_max_s", 3600.0, "s"),
    closed("sim.commands.zero_probability", 0.0, 1.0, ""),
    // Domain randomisation.
    closed("sim.randomize.mass", 0.0, 0.89, "relative"),
    closed("sim.randomize.com_height", 0.0, 0.89, "relative"),
    closed("sim.randomize.friction", 0.0, 0.89, "relative"),
    closed("sim.randomize.motor", 0.0, 0.89, "relative"),
    closed("sim.randomize.motor_mismatch", 0.0, 0.5, "relative"),
    closed("sim.randomize.imu_noise", 0.0, 0.89, "relative"),
    closed("sim.randomize.dead_zone", 0.0, 0.49, "duty"),
    closed("sim.randomize.latency_ticks", 0.0, 100.0, "ticks"),
    closed("sim.randomize.push_rate_hz", 0.0, 100.0, "per s"),
    closed("sim.randomize.push_impulse", 0.0, 10.0, "N·s"),
    // A control file.
    closed("pid.kp", 0.0, 1e4, "per rad"),
    closed("pid.ki", 0.0, 1e4, "per rad·s"),
    closed("pid.kd", 0.0, 1e4, "per rad/s"),
    closed("pid.speed", 0.0, 1e3, "rad·s/m"),
    closed("pid.position", 0.0, 1e3, "rad/m"),
    closed("pid.max_lean_deg", 0.0, 45.0, "degrees"),
    closed("lqr.q", 0.0, 1e9, ""),
    positive("lqr.r", 1e9, ""),
];

/// The rule for `key`: an exact entry first, then a `*` pattern.
pub fn rule(key: &str) -> Option<&'static Range> {
    TABLE.iter().find(|r| r.key == key).or_else(|| {
        TABLE.iter().find(|r| {
            let (a, b): (Vec<&str>, Vec<&str>) =
                (r.key.split('.').collect(), key.split('.').collect());
            a.len() == b.len() && a.iter().zip(&b).all(|(p, k)| *p == "*" || p == k)
        })
    })
}

/// A value outside its range, naming the key.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("invalid `{key}` = {value}: must be a finite number in {range}")]
pub struct RangeError {
    /// The dotted key.
    pub key: String,
    /// The value as given (`NaN or infinite` for a non-finite one).
    pub value: String,
    /// The allowed range with its unit.
    pub range: String,
}

impl Range {
    fn describe(&self) -> String {
        let lo = if self.open_lo { "(" } else { "[" };
        let unit = if self.unit.is_empty() {
            String::new()
        } else {
            format!(" {}", self.unit)
        };
        format!("{lo}{}, {}]{unit}", self.lo, self.hi)
    }

    fn admits(&self, v: f64) -> bool {
        // Most settings are f32: a bound given as such reads back a hair past the f64 bound
        // (0.1 as f32 is 0.10000000149), and is still the bound.
        let f32_value = f64::from(v as f32) == v;
        let at = |b: f64| v == b || (f32_value && v as f32 == b as f32);
        v.is_finite()
            && (v <= self.hi || at(self.hi))
            && (v > self.lo || (!self.open_lo && at(self.lo)))
    }
}

/// Checks every numeric leaf of `doc` (a serialised configuration) that the table knows;
/// `null` where the table expects a number is a non-finite value.
pub fn check(doc: &Value) -> Result<(), RangeError> {
    walk(doc, &mut String::new())
}

/// [`check`] for a section of the configuration on its own: `doc` is what lies under the
/// dotted `prefix` (`sim` for a robot environment's configuration, `sim.robot` for a robot's
/// parameters), and errors name the full key.
///
/// ```
/// let robot = serde_json::json!({ "body_mass": 1e30 });
/// let e = epersist_ranges::check_at("sim.robot", &robot).unwrap_err();
/// assert_eq!(e.key, "sim.robot.body_mass");
/// ```
pub fn check_at(prefix: &str, doc: &Value) -> Result<(), RangeError> {
    walk(doc, &mut prefix.to_string())
}

fn walk(v: &Value, key: &mut String) -> Result<(), RangeError> {
    match v {
        Value::Object(m) => {
            for (k, child) in m {
                let len = key.len();
                if !key.is_empty() {
                    key.push('.');
                }
                key.push_str(k);
                walk(child, key)?;
                key.truncate(len);
            }
            Ok(())
        }
        Value::Array(items) => items.iter().try_for_each(|i| walk(i, key)),
        Value::Number(n) => match rule(key) {
            Some(r) if !r.admits(n.as_f64().unwrap_or(f64::NAN)) => Err(RangeError {
                key: key.clone(),
                // Settings are f32: shown as the f32 the user typed, not its f64 widening.
                value: match n.as_f64() {
                    Some(v) if n.is_f64() => {
                        let v = v as f32;
                        if v != 0.0 && !(1e-4..1e7).contains(&v.abs()) {
                            format!("{v:e}")
                        } else {
                            format!("{v}")
                        }
                    }
                    _ => n.to_string(),
                },
                range: r.describe(),
            }),
            _ => Ok(()),
        },
        Value::Null => match rule(key) {
            Some(r) => Err(RangeError {
                key: key.clone(),
                value: "NaN or infinite".into(),
                range: r.describe(),
            }),
            None => Ok(()),
        },
        _ => Ok(()),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn patterns_and_exact_keys_resolve() {
        assert_eq!(rule("sim.reward.pitch").unwrap().key, "sim.reward.*");
        assert_eq!(
            rule("sim.reward.speed_scale").unwrap().key,
            "sim.reward.speed_scale"
        );
        assert!(rule("sim.nothing").is_none());
    }

    #[test]
    fn a_bound_given_as_an_f32_setting_is_admitted() {
        // `--set sim.imu.gyro_noise_density=0.1` is stored as f32 and read back as 0.1000000015.
        let at = |v: f64| serde_json::json!({"sim": {"imu": {"gyro_noise_density": v}}});
        assert!(check(&at(f64::from(0.1f32))).is_ok());
        assert!(check(&at(f64::from(0.1001f32))).is_err());
        let lo = |v: f64| serde_json::json!({"sim": {"robot": {"body_mass": v}}});
        assert!(check(&lo(f64::from(0.001f32))).is_ok());
        assert!(check(&lo(f64::from(0.000_999f32))).is_err());
        // Values no f32 holds keep the exact bound: a step count past it, a hair under zero.
        let steps = |v: f64| serde_json::json!({ "steps": v });
        assert!(check(&steps(1e10)).is_ok());
        assert!(check(&steps(1e10 + 512.0)).is_err());
        assert!(check(&lo(-1e-50)).is_err());
    }

    #[test]
    fn a_refusal_names_the_key_and_the_range() {
        let doc = serde_json::json!({"sim": {"robot": {"body_mass": 1e30}}});
        let e = check(&doc).unwrap_err().to_string();
        assert!(
            e.contains("sim.robot.body_mass")
                && e.contains("= 1e30")
                && e.contains("[0.001, 100] kg"),
            "{e}"
        );
        let doc = serde_json::json!({"agent": {"hidden": [64, 0]}});
        assert!(
            check(&doc)
                .unwrap_err()
                .to_string()
                .contains("agent.hidden")
        );
        let doc = serde_json::json!({"sim": {"imu": {"gyro_noise_density": null}}});
        assert!(
            check(&doc)
                .unwrap_err()
                .to_string()
                .contains("NaN or infinite")
        );
    }
}
