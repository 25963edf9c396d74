//! The PID law of the paper's eq. 6, as a fixed-sample-time controller for the chip and the
//! simulator alike.
//!
//! Eq. 6 writes `u = Kp·e + Ki·∫e dt + Kd·de/dx`; its `de/dx` is `de/dt`. Three refinements every
//! balancing firmware needs: the derivative acts on the measurement, not the error (a setpoint
//! step from the phone must not kick the motors), the integral stops growing while the output is
//! saturated in the direction it would push (anti-windup), and the output is clamped.

use crate::error::{ConfigError, check_range};

/// PID gains: output units per radian, per radian·second, per radian/second.
#[derive(Debug, Clone, Copy, PartialEq)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
pub struct PidGains {
    /// Proportional gain Kp.
    pub kp: f32,
    /// Integral gain Ki.
    pub ki: f32,
    /// Derivative gain Kd.
    pub kd: f32,
}

/// A PID controller with a fixed sample time, derivative on measurement, conditional-integration
/// anti-windup and an output clamp.
#[derive(Debug, Clone, PartialEq)]
pub struct Pid {
    gains: PidGains,
    dt: f32,
    out_min: f32,
    out_max: f32,
    /// The integral term itself (already multiplied by Ki), so a gain change does not jump it.
    integral: f32,
    prev_measurement: Option<f32>,
}

impl Pid {
    /// A controller sampled every `dt` seconds with its output clamped to `[out_min, out_max]`.
    pub fn new(gains: PidGains, dt: f32, out_min: f32, out_max: f32) -> Result<Self, ConfigError> {
        for (v, field) in [
            (gains.kp, "pid.kp"),
            (gains.ki, "pid.ki"),
            (gains.kd, "pid.kd"),
        ] {
            check_range(v, f32::MIN, f32::MAX, field, "a finite number")?;
        }
        if !(dt.is_finite() && dt > 0.0) {
            return Err(ConfigError::new("pid.dt", "a positive number of seconds"));
        }
        if !(out_min.is_finite() && out_max.is_finite() && out_min < out_max) {
            return Err(ConfigError::new(
                "pid.output_limits",
                "finite with min < max",
            ));
        }
        Ok(Self {
            gains,
            dt,
            out_min,
            out_max,
            integral: 0.0,
            prev_measurement: None,
        })
    }

    /// The gains.
    pub fn gains(&self) -> PidGains {
        self.gains
    }

    /// Changes the gains; the integral term is kept, so the output does not jump.
    pub fn set_gains(&mut self, gains: PidGains) -> Result<(), ConfigError> {
        // Same checks as construction; the state stays.
        Self::new(gains, self.dt, self.out_min, self.out_max)?;
        self.gains = gains;
        Ok(())
    }

    /// The integral term (in output units).
    pub fn integral(&self) -> f32 {
        self.integral
    }

    /// Presets the integral term, e.g. so that switching from another controller is bumpless.
    pub fn set_integral(&mut self, integral: f32) {
        if integral.is_finite() {
            self.integral = integral.clamp(self.out_min, self.out_max);
        }
    }

    /// Forgets the integral and the previous measurement.
    pub fn reset(&mut self) {
        self.integral = 0.0;
        self.prev_measurement = None;
    }

    /// One sample: returns the clamped output for `setpoint` and `measurement`. A non-finite
    /// input returns 0 and leaves the state unchanged.
    pub fn update(&mut self, setpoint: f32, measurement: f32) -> f32 {
        if !(setpoint.is_finite() && measurement.is_finite()) {
            return 0.0;
        }
        // Derivative on the measurement: −Kd·dy/dt equals Kd·de/dt for a constant setpoint and
        // ignores setpoint steps. The first sample has no history, so no derivative.
        let rate = match self.prev_measurement {
            Some(prev) => (measurement - prev) / self.dt,
            None => 0.0,
        };
        self.step(setpoint, measurement, rate)
    }

    /// One sample with the measurement's rate measured directly (a balancing robot's gyro),
    /// which is less noisy than differencing the filtered angle. Non-finite input returns 0.
    pub fn update_with_rate(&mut self, setpoint: f32, measurement: f32, rate: f32) -> f32 {
        if !(setpoint.is_finite() && measurement.is_finite() && rate.is_finite()) {
            return 0.0;
        }
        self.step(setpoint, measurement, rate)
    }

    fn step(&mut self, setpoint: f32, measurement: f32, rate: f32) -> f32 {
        let e = setpoint - measurement;
        let p = self.gains.kp * e;
        let d = -self.gains.kd * rate;
        self.prev_measurement = Some(measurement);
        let candidate = self.integral + self.gains.ki * e * self.dt;
        let unclamped = p + candidate + d;
        // Conditional integration: keep the new integral unless the output is saturated and the
        // error would push it further out.
        let winding_up =
            (unclamped > self.out_max && e > 0.0) || (unclamped < self.out_min && e < 0.0);
        if !winding_up {
            self.integral = candidate.clamp(self.out_min, self.out_max);
        }
        (p + self.integral + d).clamp(self.out_min, self.out_max)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn pid(kp: f32, ki: f32, kd: f32) -> Pid {
        Pid::new(PidGains { kp, ki, kd }, 0.01, -10.0, 10.0).unwrap()
    }

    #[test]
    fn terms_match_a_hand_computation() {
        let mut c = pid(2.0, 5.0, 0.1);
        // Step 1: e = 1 − 0.2 = 0.8; P = 1.6, I = 5·0.8·0.01 = 0.04, D = 0 (no history).
        assert!((c.update(1.0, 0.2) - 1.64).abs() < 1e-6);
        // Step 2: y 0.2 → 0.3, e = 0.7; P = 1.4, I = 0.04 + 0.035 = 0.075, D = −0.1·0.1/0.01 = −1.
        assert!((c.update(1.0, 0.3) - (1.4 + 0.075 - 1.0)).abs() < 1e-5);
        assert!((c.integral() - 0.075).abs() < 1e-6);
    }

    #[test]
    fn anti_windup_holds_the_integral_at_the_clamp() {
        let mut c = pid(1.0, 50.0, 0.0);
        for _ in 0..1000 {
            assert_eq!(c.update(100.0, 0.0), 10.0);
        }
        // P alone saturates, so the integral never grew.
        assert_eq!(c.integral(), 0.0);
        // A large integral alone is held at the clamp as well.
        let mut c = pid(0.0, 50.0, 0.0);
        for _ in 0..1000 {
            c.update(5.0, 0.0);
        }
        assert!(c.integral() <= 10.0 + 1e-4, "{}", c.integral());
        // Once the error reverses, the output comes off the clamp at once.
        assert!(c.update(0.0, 5.0) < 10.0);
    }

    #[test]
    fn a_setpoint_step_does_not_kick_the_derivative() {
        let mut c = pid(0.0, 0.0, 1.0);
        c.update(0.0, 0.5);
        // Setpoint jumps by 3 while the measurement stays: no derivative output.
        assert_eq!(c.update(3.0, 0.5), 0.0);
        // A moving measurement does produce derivative action, against the motion.
        assert!((c.update(3.0, 0.51) + 1.0).abs() < 1e-3);
    }

    /// The field a construction with these arguments is refused for.
    fn refused(kp: f32, dt: f32, lo: f32, hi: f32) -> &'static str {
        Pid::new(
            PidGains {
                kp,
                ki: 0.0,
                kd: 0.0,
            },
            dt,
            lo,
            hi,
        )
        .unwrap_err()
        .field
    }

    #[test]
    fn bad_gains_and_inputs_are_refused() {
        assert_eq!(refused(f32::NAN, 0.01, -1.0, 1.0), "pid.kp");
        assert_eq!(refused(1.0, 0.0, -1.0, 1.0), "pid.dt");
        assert_eq!(refused(1.0, 0.01, 1.0, -1.0), "pid.output_limits");
        let mut c = pid(1.0, 1.0, 1.0);
        c.update(0.0, 0.1);
        let before = c.clone();
        assert_eq!(c.update(f32::NAN, 0.0), 0.0);
        assert_eq!(c, before);
    }

    #[test]
    fn a_measured_rate_replaces_the_difference() {
        let mut c = pid(1.0, 0.0, 0.5);
        // e = −0.1, P = −0.1, D = −0.5·2 = −1.
        assert!((c.update_with_rate(0.0, 0.1, 2.0) + 1.1).abs() < 1e-6);
        assert_eq!(c.update_with_rate(0.0, 0.1, f32::NAN), 0.0);
    }

    #[test]
    fn changing_gains_keeps_the_integral() {
        let mut c = pid(1.0, 10.0, 0.0);
        for _ in 0..10 {
            c.update(1.0, 0.0);
        }
        let i = c.integral();
        c.set_gains(PidGains {
            kp: 2.0,
            ki: 1.0,
            kd: 0.5,
        })
        .unwrap();
        assert_eq!(c.integral(), i);
        assert_eq!(c.gains().kp, 2.0);
    }
}
