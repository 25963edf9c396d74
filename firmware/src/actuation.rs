//! The actuation mapping: controller output in [−1, 1] → PWM duty and direction.
//!
//! Real gear motors do not turn below a minimum duty (the dead zone), so a small command would do
//! nothing; the mapping lifts every non-zero command past it, keeping the sign:
//! `duty = db + |u|·(1 − db)`. So every sign change of `u` reverses the motor with a jump of at
//! least `2·db`; an optional reversal band ([`Actuation::settle`]) holds the output at 0 until it
//! leaves the band in its new direction. The simulator's motor model reads the same
//! [`DriveMode`] the board glue drives the L298N with.

use crate::error::{ConfigError, check_range};

/// How PWM reaches the L298N, which decides what the motor does in the PWM off-phase.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
#[cfg_attr(feature = "serde", serde(rename_all = "lowercase"))]
pub enum DriveMode {
    /// PWM on the enable pin (ENA/ENB), direction on IN1/IN2: in the off-phase the bridge is open
    /// and the motor coasts, so the average torque follows duty minus a back-EMF term only while on.
    Coast,
    /// PWM on an input pin with the other held, enable high: in the off-phase both motor terminals
    /// are shorted through the low side and the motor brakes, so the average terminal voltage is
    /// duty × supply (a linear, strongly damped motor).
    #[default]
    Brake,
}

/// Direction of rotation the bridge is set to.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Direction {
    /// Positive command: wheels drive the robot towards its forward axis.
    Forward,
    /// Negative command.
    Reverse,
}

/// One motor's command for the bridge: duty in [0, 1] and a direction.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MotorCommand {
    /// PWM duty in [0, 1].
    pub duty: f32,
    /// Which way the bridge drives.
    pub direction: Direction,
}

impl MotorCommand {
    /// Motor off (coasting or braking per drive mode, zero duty).
    pub const OFF: Self = Self {
        duty: 0.0,
        direction: Direction::Forward,
    };

    /// The duty with the direction as a sign, in [−1, 1].
    #[inline]
    pub fn signed_duty(&self) -> f32 {
        match self.direction {
            Direction::Forward => self.duty,
            Direction::Reverse => -self.duty,
        }
    }

    /// The duty as a PWM compare value for a timer with `bits` bits of resolution (1..=16).
    pub fn duty_counts(&self, bits: u8) -> u16 {
        let max = ((1u32 << bits.clamp(1, 16)) - 1) as f32;
        // Rounding to nearest keeps full duty reachable and zero exact.
        (self.duty * max + 0.5) as u16
    }
}

/// The actuation settings: dead zone, drive mode and the reversal band.
#[derive(Debug, Clone, Copy, PartialEq)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
pub struct Actuation {
    dead_zone: f32,
    drive_mode: DriveMode,
    /// 0 (none) is left out of the serialised form, so loops recorded before it read the same.
    #[cfg_attr(feature = "serde", serde(default, skip_serializing_if = "is_zero"))]
    reversal_band: f32,
}

/// Whether a band is 0 (left out of serialised loops).
#[cfg(feature = "serde")]
fn is_zero(v: &f32) -> bool {
    *v == 0.0
}

impl Default for Actuation {
    fn default() -> Self {
        Self {
            dead_zone: Self::DEFAULT_DEAD_ZONE,
            drive_mode: DriveMode::default(),
            reversal_band: 0.0,
        }
    }
}

impl Actuation {
    /// Default dead-zone duty, 0.2: TT-style 6 V gear motors stay still below roughly 20 % duty
    /// (an assumption; the paper does not measure its motors).
    pub const DEFAULT_DEAD_ZONE: f32 = 0.2;

    /// Largest dead zone the mapping compensates (a duty fraction; f64 so the host's setting
    /// table states it exactly): above it nearly the whole command range is the jump.
    pub const MAX_DEAD_ZONE: f64 = 0.95;

    /// Largest reversal band, in controller output (f64 for the host's setting table).
    pub const MAX_REVERSAL_BAND: f64 = 0.5;

    /// The reversal band's resolution, steps per unit of output: the loop's words hold it in
    /// steps of 1e-4.
    pub const REVERSAL_BAND_STEPS: f32 = 10_000.0;

    /// A mapping with dead zone `dead_zone` (duty fraction in [0, [`Self::MAX_DEAD_ZONE`]])
    /// and the given drive mode.
    pub fn new(dead_zone: f32, drive_mode: DriveMode) -> Result<Self, ConfigError> {
        check_range(
            dead_zone,
            0.0,
            Self::MAX_DEAD_ZONE as f32,
            "actuation.dead_zone",
            "a duty fraction in [0, 0.95]",
        )?;
        Ok(Self {
            dead_zone,
            drive_mode,
            reversal_band: 0.0,
        })
    }

    /// This mapping with a reversal band of `band` (controller output, in [0,
    /// [`Self::MAX_REVERSAL_BAND`]], rounded to 1e-4, [`Self::REVERSAL_BAND_STEPS`]; 0: none).
    pub fn with_reversal_band(self, band: f32) -> Result<Self, ConfigError> {
        check_range(
            band,
            0.0,
            Self::MAX_REVERSAL_BAND as f32,
            "actuation.reversal_band",
            "a controller output in [0, 0.5]",
        )?;
        let steps = libm::roundf(band * Self::REVERSAL_BAND_STEPS);
        Ok(Self {
            reversal_band: steps / Self::REVERSAL_BAND_STEPS,
            ..self
        })
    }

    /// A mapping from trusted parts (decoded words; [`crate::LoopConfig::validate`] checks them).
    pub(crate) const fn unchecked(
        dead_zone: f32,
        drive_mode: DriveMode,
        reversal_band: f32,
    ) -> Self {
        Self {
            dead_zone,
            drive_mode,
            reversal_band,
        }
    }

    /// The reversal band (0: none).
    pub const fn reversal_band(&self) -> f32 {
        self.reversal_band
    }

    /// The output to apply after `previous`, for the decided `u`: 0 while `u` would start or
    /// reverse the motors from `previous` with |u| below the reversal band, else `u`. Sensor
    /// noise around u = 0 then rests the motors instead of reversing them at every decision.
    #[inline]
    pub fn settle(&self, previous: f32, u: f32) -> f32 {
        if self.reversal_band > 0.0 && previous * u <= 0.0 && u.abs() < self.reversal_band {
            0.0
        } else {
            u
        }
    }

    /// The dead-zone duty this mapping compensates for.
    pub const fn dead_zone(&self) -> f32 {
        self.dead_zone
    }

    /// The drive mode the bridge is wired for.
    pub const fn drive_mode(&self) -> DriveMode {
        self.drive_mode
    }

    /// Maps a controller output to a motor command. `u` is clamped to [−1, 1]; exactly 0 and any
    /// non-finite value give zero duty, the safe answer to a broken controller.
    #[inline]
    pub fn command(&self, u: f32) -> MotorCommand {
        if !u.is_finite() || u == 0.0 {
            return MotorCommand::OFF;
        }
        let m = u.abs().min(1.0);
        MotorCommand {
            duty: self.dead_zone + m * (1.0 - self.dead_zone),
            direction: if u > 0.0 {
                Direction::Forward
            } else {
                Direction::Reverse
            },
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn dead_zone_mapping_is_monotonic_and_odd() {
        let a = Actuation::new(0.2, DriveMode::Brake).unwrap();
        let mut prev = -f32::INFINITY;
        for k in -1000..=1000 {
            let u = k as f32 / 1000.0;
            let d = a.command(u).signed_duty();
            assert!(d >= prev, "not monotonic at u={u}");
            assert_eq!(d, -a.command(-u).signed_duty(), "not odd at u={u}");
            prev = d;
        }
        assert_eq!(a.command(0.0).duty, 0.0);
        assert!((a.command(1e-6).duty - 0.2).abs() < 1e-5);
        assert_eq!(a.command(1.0).duty, 1.0);
        assert_eq!(a.command(7.0).duty, 1.0);
        assert!((a.command(-0.5).signed_duty() + 0.6).abs() < 1e-6);
    }

    #[test]
    fn the_reversal_band_rests_the_motors_instead_of_reversing_them() {
        let none = Actuation::default();
        assert_eq!(none.settle(0.3, -0.01), -0.01);
        let a = none.with_reversal_band(0.1).unwrap();
        assert!((a.reversal_band() - 0.1).abs() < 1e-7);
        // Reversing or starting below the band rests at 0; beyond it, or on the same side, the
        // output passes.
        assert_eq!(a.settle(0.3, -0.05), 0.0);
        assert_eq!(a.settle(0.0, 0.05), 0.0);
        assert_eq!(a.settle(0.0, -0.15), -0.15);
        assert_eq!(a.settle(0.3, 0.01), 0.01);
        assert_eq!(a.settle(-0.2, -0.02), -0.02);
        // The band is held in steps of 1e-4, and refused outside [0, 0.5].
        let b = none.with_reversal_band(0.123_456).unwrap().reversal_band();
        assert!((b - 0.1235).abs() < 1e-6, "{b}");
        for bad in [-0.1, 0.6, f32::NAN] {
            assert_eq!(
                none.with_reversal_band(bad).unwrap_err().field,
                "actuation.reversal_band"
            );
        }
    }

    #[test]
    fn broken_controller_output_turns_the_motor_off() {
        let a = Actuation::default();
        assert_eq!(a.command(f32::NAN), MotorCommand::OFF);
        assert_eq!(a.command(f32::INFINITY), MotorCommand::OFF);
    }

    #[test]
    fn duty_counts_cover_the_timer_range() {
        let full = MotorCommand {
            duty: 1.0,
            direction: Direction::Forward,
        };
        assert_eq!(full.duty_counts(8), 255);
        assert_eq!(MotorCommand::OFF.duty_counts(10), 0);
    }

    #[test]
    fn refuses_a_dead_zone_outside_the_duty_range() {
        assert_eq!(
            Actuation::new(-0.1, DriveMode::Coast).unwrap_err().field,
            "actuation.dead_zone"
        );
        assert!(Actuation::new(f32::NAN, DriveMode::Coast).is_err());
    }
}
