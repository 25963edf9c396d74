//! L298N + DC gear motor: a PWM command becomes a velocity motor `τ = k·(ω_target − ω)`.
//!
//! A DC motor's output torque is `τ = τ_stall·V/V_nom − (τ_stall/ω_nl)·ω`: linear in the
//! terminal voltage and the speed (back-EMF). In **brake** mode (PWM on the input pins) the
//! off-phase shorts the motor, so the average terminal voltage is `duty·V_s` and the back-EMF
//! damping acts all the time. In **coast** mode (PWM on the enable pin) the bridge is open in the
//! off-phase, so both the drive and the back-EMF damping act only for the duty fraction. Either
//! way the torque has the form `k·(ω_t − ω)`, which rapier's force-based velocity motor solves
//! implicitly (stable for any damping). The dead zone (static friction in the gearbox) is modelled
//! as the duty below which nothing moves: the effective duty is `(d − d0)/(1 − d0)`.

use epersist_firmware::{DriveMode, MotorCommand};

use crate::params::RobotParams;

/// A velocity-motor setting: torque on the wheel (relative to the body) is
/// `factor·(target − ω_rel)`.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct MotorDrive {
    /// Target relative speed, rad/s.
    pub target: f32,
    /// Damping factor, N·m·s/rad.
    pub factor: f32,
}

impl MotorDrive {
    /// The torque at relative speed `omega`.
    #[inline]
    pub fn torque(&self, omega: f32) -> f32 {
        self.factor * (self.target - omega)
    }
}

/// One motor with its driver, from the robot's parameters.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MotorModel {
    damping: f32,
    gear_friction: f32,
    supply_speed: f32,
    dead_zone: f32,
}

impl MotorModel {
    /// The motor of `p` (supply = battery − driver drop).
    pub fn new(p: &RobotParams) -> Self {
        Self {
            damping: p.motor_damping(),
            gear_friction: p.gear_friction,
            supply_speed: p.motor_no_load_speed * p.motor_supply_voltage()
                / p.motor_nominal_voltage,
            dead_zone: p.motor_dead_zone,
        }
    }

    /// No-load output speed at full duty, rad/s.
    pub fn full_speed(&self) -> f32 {
        self.supply_speed
    }

    /// The velocity motor that `cmd` produces in `mode`.
    pub fn drive(&self, cmd: MotorCommand, mode: DriveMode) -> MotorDrive {
        let d = ((cmd.duty - self.dead_zone) / (1.0 - self.dead_zone)).clamp(0.0, 1.0);
        let signed_speed = if cmd.signed_duty() >= 0.0 {
            self.supply_speed
        } else {
            -self.supply_speed
        };
        let b = self.gear_friction;
        let (drive_gain, target_speed) = match mode {
            DriveMode::Brake => (self.damping, d * signed_speed),
            DriveMode::Coast => (d * self.damping, signed_speed),
        };
        let factor = drive_gain + b;
        MotorDrive {
            target: if factor > 0.0 {
                drive_gain * target_speed / factor
            } else {
                0.0
            },
            factor,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use epersist_firmware::{Actuation, Direction};

    #[test]
    fn brake_mode_is_a_linear_motor_and_coast_mode_free_wheels_at_zero_duty() {
        let p = RobotParams {
            gear_friction: 0.0,
            ..RobotParams::default()
        };
        let m = MotorModel::new(&p);
        let act = Actuation::new(p.motor_dead_zone, DriveMode::Brake).unwrap();
        // With the firmware's dead-zone compensation matching the motor's, torque at stall is
        // linear in the command.
        let t_half = m.drive(act.command(0.5), DriveMode::Brake).torque(0.0);
        let t_full = m.drive(act.command(1.0), DriveMode::Brake).torque(0.0);
        assert!((t_full - 2.0 * t_half).abs() < 1e-5);
        let stall = p.motor_stall_torque * p.motor_supply_voltage() / p.motor_nominal_voltage;
        assert!((t_full - stall).abs() < 1e-5, "{t_full} vs {stall}");
        // Brake at zero duty resists motion; coast does not.
        let off = MotorCommand {
            duty: 0.0,
            direction: Direction::Forward,
        };
        assert!(m.drive(off, DriveMode::Brake).torque(10.0) < -0.01);
        assert_eq!(m.drive(off, DriveMode::Coast).torque(10.0), 0.0);
        // Below the dead zone nothing drives.
        let low = MotorCommand {
            duty: 0.1,
            direction: Direction::Reverse,
        };
        assert_eq!(m.drive(low, DriveMode::Brake).torque(0.0), 0.0);
        // Full speed in reverse is the negative no-load speed.
        assert!(
            (m.drive(act.command(-1.0), DriveMode::Brake).target + m.full_speed()).abs() < 1e-4
        );
    }
}
