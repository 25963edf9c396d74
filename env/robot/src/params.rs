//! The robot's physical parameters: the paper's Table 1 and every named assumption beside it.

use serde::{Deserialize, Serialize};

/// Every physical number the simulated robot is built from, in SI units.
///
/// The paper's Table 1 gives five of them (marked *Table 1*); everything else is an assumption
/// for a robot of that build (a 3D-printed plate, NodeMCU ESP32, MPU6050, L298N, two 6 V TT
/// gear motors), named and overridable from TOML (`[sim.robot]` section).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RobotParams {
    /// Main body mass, kg (*Table 1*: 135 g).
    pub body_mass: f32,
    /// Pendulum mass, kg (*Table 1*: 60 g), carried rigidly by the body.
    pub pendulum_mass: f32,
    /// Wheel diameter, m (*Table 1*: 5 cm).
    pub wheel_diameter: f32,
    /// Distance between the wheels, m (*Table 1*: 20 cm).
    pub wheel_spacing: f32,
    /// Static friction coefficient between wheels and ground (*Table 1*: 1.15).
    pub friction: f32,
    /// Height of the main body's centre of mass above the axle, m (assumption: 4 cm, the
    /// electronics plate just above the motors).
    pub body_com_height: f32,
    /// Height of the pendulum mass above the axle, m (assumption: 11 cm, the battery on top).
    pub pendulum_height: f32,
    /// Body width along the axle, m (assumption: 14 cm, inside the 20 cm track).
    pub body_width: f32,
    /// Body depth (front to back), m (assumption: 5 cm).
    pub body_depth: f32,
    /// Body height, m (assumption: 13 cm).
    pub body_height: f32,
    /// Mass of one wheel with its tyre and hub, kg (assumption: 25 g).
    pub wheel_mass: f32,
    /// Gear ratio of the TT gear motor (assumption: 1:48).
    pub gear_ratio: f32,
    /// Rotor inertia of one motor, kg·m² (assumption: 0.6 g·cm²; reflected through the gearbox it
    /// is N²·J ≈ 1.4e-4 kg·m², twenty times the wheel's own inertia).
    pub rotor_inertia: f32,
    /// Motor rated voltage, V (the paper: "6 V gear motors").
    pub motor_nominal_voltage: f32,
    /// Gearbox output no-load speed at the rated voltage, rad/s (assumption: 200 rpm).
    pub motor_no_load_speed: f32,
    /// Gearbox output stall torque at the rated voltage, N·m (assumption: 0.08 N·m).
    pub motor_stall_torque: f32,
    /// Viscous gearbox friction at the output, N·m·s/rad (assumption: 2e-4).
    pub gear_friction: f32,
    /// Battery voltage, V (assumption: two Li-ion cells, 7.4 V).
    pub battery_voltage: f32,
    /// Voltage lost in the L298N's bipolar switches, V (datasheet: 1.5–2.5 V at 0.5–1 A; 2 V).
    pub driver_drop: f32,
    /// Duty below which the motors do not turn (assumption: 0.2, typical of TT motors).
    pub motor_dead_zone: f32,
    /// IMU height above the axle, m (assumption: 6 cm, on the electronics plate).
    pub imu_height: f32,
}

impl Default for RobotParams {
    fn default() -> Self {
        Self {
            body_mass: 0.135,
            pendulum_mass: 0.060,
            wheel_diameter: 0.05,
            wheel_spacing: 0.20,
            friction: 1.15,
            body_com_height: 0.04,
            pendulum_height: 0.11,
            body_width: 0.14,
            body_depth: 0.05,
            body_height: 0.13,
            wheel_mass: 0.025,
            gear_ratio: 48.0,
            rotor_inertia: 0.6e-7,
            motor_nominal_voltage: 6.0,
            motor_no_load_speed: 200.0 * std::f32::consts::TAU / 60.0,
            motor_stall_torque: 0.08,
            gear_friction: 2e-4,
            battery_voltage: 7.4,
            driver_drop: 2.0,
            motor_dead_zone: 0.2,
            imu_height: 0.06,
        }
    }
}

/// A parameter value the robot cannot be built with.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("invalid robot parameter `{field}` = {value}: {reason}")]
pub struct ParamsError {
    /// The field, e.g. `wheel_diameter`.
    pub field: String,
    /// The value given, as written.
    pub value: String,
    /// What it must be.
    pub reason: String,
}

/// Why a parameters file could not be used.
#[derive(Debug, thiserror::Error)]
pub enum ParamsFileError {
    /// The file could not be read.
    #[error("cannot read robot parameters {path}")]
    Read {
        /// The file.
        path: String,
        /// Why.
        source: std::io::Error,
    },
    /// Bad TOML, unknown field or wrong type (the message names it).
    #[error("robot parameters {path}: {message}")]
    Parse {
        /// The file.
        path: String,
        /// The parser's message.
        message: String,
    },
    /// A value out of range.
    #[error("robot parameters {path}: {reason}")]
    Invalid {
        /// The file.
        path: String,
        /// The bad value.
        reason: ParamsError,
    },
}

impl RobotParams {
    /// Wheel radius, m.
    pub fn wheel_radius(&self) -> f32 {
        self.wheel_diameter / 2.0
    }

    /// Body plus pendulum mass, kg.
    pub fn chassis_mass(&self) -> f32 {
        self.body_mass + self.pendulum_mass
    }

    /// Height of the chassis' (body + pendulum) centre of mass above the axle, m.
    pub fn chassis_com_height(&self) -> f32 {
        (self.body_mass * self.body_com_height + self.pendulum_mass * self.pendulum_height)
            / self.chassis_mass()
    }

    /// Chassis inertia about its centre of mass, kg·m², about the axle direction (pitch), the
    /// forward direction (roll) and the vertical (yaw): the body as a uniform box, the pendulum
    /// as a point mass, combined with the parallel-axis theorem.
    pub fn chassis_inertia(&self) -> [f32; 3] {
        let (m, w, d, h) = (
            self.body_mass,
            self.body_width,
            self.body_depth,
            self.body_height,
        );
        let c = self.chassis_com_height();
        let body = [
            m * (d * d + h * h) / 12.0,
            m * (w * w + h * h) / 12.0,
            m * (w * w + d * d) / 12.0,
        ];
        let db = self.body_com_height - c;
        let dp = self.pendulum_height - c;
        let pend = self.pendulum_mass * dp * dp;
        [
            body[0] + m * db * db + pend,
            body[1] + m * db * db + pend,
            body[2],
        ]
    }

    /// One wheel's inertia about its axle including the motor rotor reflected through the
    /// gearbox (N²·J_rotor), kg·m². Adding the rotor to the wheel is an approximation: the rotor
    /// really spins relative to the body, a difference of J_rotor·θ̇ that is 1/N of its effect.
    pub fn wheel_axle_inertia(&self) -> f32 {
        let r = self.wheel_radius();
        0.5 * self.wheel_mass * r * r + self.gear_ratio * self.gear_ratio * self.rotor_inertia
    }

    /// Motor damping at the gearbox output in brake mode, `τ_stall/ω_no-load`, N·m·s/rad.
    pub fn motor_damping(&self) -> f32 {
        self.motor_stall_torque / self.motor_no_load_speed
    }

    /// Voltage across the motor at full duty, V.
    pub fn motor_supply_voltage(&self) -> f32 {
        (self.battery_voltage - self.driver_drop).max(0.0)
    }

    /// Checks every value; the error names the first bad field. Each number's range is the
    /// validation table's ([`epersist_ranges::TABLE`], under `sim.robot.`); what is checked
    /// here is what a range cannot say: the rules between values.
    pub fn validate(&self) -> Result<(), ParamsError> {
        const SECTION: &str = "sim.robot";
        let doc = serde_json::to_value(self).map_err(|e| ParamsError {
            field: "(all)".into(),
            value: String::new(),
            reason: e.to_string(),
        })?;
        epersist_ranges::check_at(SECTION, &doc).map_err(|e| ParamsError {
            field: e.key[SECTION.len() + 1..].to_string(),
            reason: format!("must be a finite number in {}", e.range),
            value: e.value,
        })?;
        let between = |field: &str, value: f32, reason: &str| {
            Err(ParamsError {
                field: field.into(),
                value: value.to_string(),
                reason: reason.into(),
            })
        };
        if self.driver_drop >= self.battery_voltage {
            return between(
                "driver_drop",
                self.driver_drop,
                "must be below battery_voltage",
            );
        }
        if self.body_width >= self.wheel_spacing {
            return between(
                "body_width",
                self.body_width,
                "must be narrower than wheel_spacing",
            );
        }
        Ok(())
    }

    /// Parameters from TOML text (missing fields keep their defaults), validated.
    pub fn from_toml(text: &str, origin: &str) -> Result<Self, ParamsFileError> {
        let p: Self = toml::from_str(text).map_err(|e| ParamsFileError::Parse {
            path: origin.into(),
            message: e.to_string(),
        })?;
        p.validate().map_err(|reason| ParamsFileError::Invalid {
            path: origin.into(),
            reason,
        })?;
        Ok(p)
    }

    /// Parameters from a TOML file, validated.
    pub fn load(path: &std::path::Path) -> Result<Self, ParamsFileError> {
        let origin = path.display().to_string();
        // A regular file of at most 1 MiB: a device such as /dev/zero would never end.
        let read = || -> std::io::Result<String> {
            let meta = std::fs::metadata(path)?;
            if !meta.is_file() || meta.len() > 1 << 20 {
                return Err(std::io::Error::new(
                    std::io::ErrorKind::InvalidInput,
                    "not a regular file of at most 1 MiB",
                ));
            }
            std::fs::read_to_string(path)
        };
        let text = read().map_err(|source| ParamsFileError::Read {
            path: origin.clone(),
            source,
        })?;
        Self::from_toml(&text, &origin)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_carry_table_1_and_validate() {
        let p = RobotParams::default();
        p.validate().unwrap();
        assert_eq!((p.body_mass, p.pendulum_mass), (0.135, 0.060));
        assert_eq!(
            (p.wheel_diameter, p.wheel_spacing, p.friction),
            (0.05, 0.20, 1.15)
        );
        let c = p.chassis_com_height();
        assert!(c > p.body_com_height && c < p.pendulum_height);
    }

    #[test]
    fn bad_values_are_refused_naming_the_field() {
        let e = RobotParams::from_toml("wheel_diameter = 0.0", "t.toml")
            .unwrap_err()
            .to_string();
        assert!(e.contains("wheel_diameter") && e.contains("t.toml"), "{e}");
        let e = RobotParams::from_toml("body_mass = -0.1", "t.toml")
            .unwrap_err()
            .to_string();
        assert!(e.contains("body_mass"), "{e}");
        let e = RobotParams::from_toml("body_mass = nan", "t.toml")
            .unwrap_err()
            .to_string();
        assert!(e.contains("body_mass"), "{e}");
        let e = RobotParams::from_toml("wheel_diamter = 0.05", "t.toml")
            .unwrap_err()
            .to_string();
        assert!(e.contains("wheel_diamter"), "{e}");
        let e = RobotParams::from_toml("friction = \"high\"", "t.toml")
            .unwrap_err()
            .to_string();
        assert!(e.contains("friction"), "{e}");
    }
}
