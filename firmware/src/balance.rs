//! The shipped balancing controller for a robot without wheel encoders: eq. 6 on pitch, plus the
//! outer loop real balancing firmwares use.
//!
//! A PID on pitch alone cannot stand still: the filtered pitch carries a residual bias (accel
//! offsets after calibration, mounting), so "upright" by the IMU is a small lean, the robot
//! accelerates to hold it and its integral winds the speed up until it runs away. Firmwares with
//! encoders close a speed loop around the pitch loop. This robot has none, so [`SpeedEstimator`]
//! estimates the speed from what the controller itself commanded, through the motor model: in
//! brake mode the wheels' speed relative to the body relaxes towards `u·ω_full` with the loaded
//! mechanical time constant, and ground speed is `r·(ω_rel + θ̇)`. [`Balance`] turns that
//! estimate (and its integral, a position estimate) into a pitch setpoint: moving forward, lean
//! back. The same estimate feeds the LQR in the simulator.

use libm::expf;

use crate::error::{ConfigError, check_range};
use crate::pid::{Pid, PidGains};

/// The motor model the speed estimate runs on.
#[derive(Debug, Clone, Copy, PartialEq)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
#[cfg_attr(feature = "serde", serde(deny_unknown_fields))]
pub struct SpeedEstimatorConfig {
    /// Wheel speed relative to the body at full command (`u = 1`) with no load, rad/s.
    pub full_speed: f32,
    /// Wheel radius, m.
    pub wheel_radius: f32,
    /// How fast the wheels follow the command with the robot's mass on them, s.
    pub time_constant: f32,
}

/// Ground speed and position estimated from commanded output and gyro rate (no encoders).
#[derive(Debug, Clone, PartialEq)]
pub struct SpeedEstimator {
    config: SpeedEstimatorConfig,
    /// Per-sample relaxation factor `1 − e^(−dt/τ)` (exact for a first-order lag).
    blend: f32,
    dt: f32,
    wheel_rate: f32,
    speed: f32,
    position: f32,
}

impl SpeedEstimator {
    /// An estimator sampled every `dt` seconds; refuses non-positive or non-finite settings.
    pub fn new(config: SpeedEstimatorConfig, dt: f32) -> Result<Self, ConfigError> {
        check_range(
            config.full_speed,
            1e-3,
            1e6,
            "estimator.full_speed",
            "a speed in [0.001, 1e6] rad/s",
        )?;
        check_range(
            config.wheel_radius,
            1e-4,
            10.0,
            "estimator.wheel_radius",
            "a radius in [0.0001, 10] m",
        )?;
        check_range(
            config.time_constant,
            1e-4,
            100.0,
            "estimator.time_constant",
            "a time in [0.0001, 100] s",
        )?;
        check_range(dt, 1e-6, 1.0, "estimator.dt", "a time in [1e-6, 1] s")?;
        Ok(Self {
            config,
            blend: 1.0 - expf(-dt / config.time_constant),
            dt,
            wheel_rate: 0.0,
            speed: 0.0,
            position: 0.0,
        })
    }

    /// Advances by one sample in which the motors got `u` (in [−1, 1]) and the gyro read
    /// `pitch_rate`; returns the speed estimate. Non-finite input is ignored.
    pub fn update(&mut self, u: f32, pitch_rate: f32) -> f32 {
        if !(u.is_finite() && pitch_rate.is_finite()) {
            return self.speed;
        }
        let target = u.clamp(-1.0, 1.0) * self.config.full_speed;
        self.wheel_rate += self.blend * (target - self.wheel_rate);
        self.speed = self.config.wheel_radius * (self.wheel_rate + pitch_rate);
        self.position += self.speed * self.dt;
        self.speed
    }

    /// Estimated forward speed, m/s.
    pub fn speed(&self) -> f32 {
        self.speed
    }

    /// Estimated forward position since the last reset, m.
    pub fn position(&self) -> f32 {
        self.position
    }

    /// Starts from rest at position 0.
    pub fn reset(&mut self) {
        self.wheel_rate = 0.0;
        self.speed = 0.0;
        self.position = 0.0;
    }
}

/// Gains of the shipped balancing controller.
#[derive(Debug, Clone, Copy, PartialEq)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
pub struct BalanceGains {
    /// The pitch loop (eq. 6): output per radian of pitch error, per radian·second, per rad/s.
    pub pitch: PidGains,
    /// Pitch setpoint per m/s of estimated speed error, rad·s/m.
    pub speed: f32,
    /// Pitch setpoint per m of estimated position error, rad/m (0: speed hold only).
    pub position: f32,
    /// Largest pitch setpoint the outer loop may ask for, rad.
    pub max_lean: f32,
}

/// The cascade: estimated speed and position → pitch setpoint → eq. 6 PID → output in [−1, 1].
#[derive(Debug, Clone, PartialEq)]
pub struct Balance {
    gains: BalanceGains,
    pitch: Pid,
    estimator: SpeedEstimator,
    speed_setpoint: f32,
    position_setpoint: f32,
    pitch_offset: f32,
    dt: f32,
    last_output: f32,
}

impl Balance {
    /// A controller sampled every `dt` seconds.
    pub fn new(
        gains: BalanceGains,
        estimator: SpeedEstimatorConfig,
        dt: f32,
    ) -> Result<Self, ConfigError> {
        check_range(
            gains.speed,
            f32::MIN,
            f32::MAX,
            "balance.speed",
            "a finite number",
        )?;
        check_range(
            gains.position,
            f32::MIN,
            f32::MAX,
            "balance.position",
            "a finite number",
        )?;
        check_range(
            gains.max_lean,
            0.0,
            1.0,
            "balance.max_lean",
            "in [0, 1] rad",
        )?;
        Ok(Self {
            gains,
            pitch: Pid::new(gains.pitch, dt, -1.0, 1.0)?,
            estimator: SpeedEstimator::new(estimator, dt)?,
            speed_setpoint: 0.0,
            position_setpoint: 0.0,
            pitch_offset: 0.0,
            dt,
            last_output: 0.0,
        })
    }

    /// The gains.
    pub fn gains(&self) -> BalanceGains {
        self.gains
    }

    /// Changes the gains without a jump in output (the integral term is kept).
    pub fn set_gains(&mut self, gains: BalanceGains) -> Result<(), ConfigError> {
        let mut next = Self::new(gains, self.estimator.config, self.dt)?;
        next.pitch.set_integral(self.pitch.integral());
        next.estimator = self.estimator.clone();
        next.speed_setpoint = self.speed_setpoint;
        next.position_setpoint = self.position_setpoint;
        next.pitch_offset = self.pitch_offset;
        next.last_output = self.last_output;
        *self = next;
        Ok(())
    }

    /// Asks for a forward speed in m/s (the position setpoint then moves with it).
    pub fn set_speed_setpoint(&mut self, speed: f32) {
        if speed.is_finite() {
            self.speed_setpoint = speed;
        }
    }

    /// The position setpoint the speed command has integrated to since the last reset, m.
    pub fn position_setpoint(&self) -> f32 {
        self.position_setpoint
    }

    /// The speed setpoint, m/s.
    pub fn speed_setpoint(&self) -> f32 {
        self.speed_setpoint
    }

    /// Adds a fixed trim to the pitch setpoint, rad (the paper's app sends a pitch setpoint).
    pub fn set_pitch_offset(&mut self, offset: f32) {
        if offset.is_finite() {
            self.pitch_offset = offset.clamp(-self.gains.max_lean, self.gains.max_lean);
        }
    }

    /// The speed and position estimator.
    pub fn estimator(&self) -> &SpeedEstimator {
        &self.estimator
    }

    /// The pitch loop's integral term, in output units.
    pub fn integral(&self) -> f32 {
        self.pitch.integral()
    }

    /// Presets the pitch loop's integral so that taking over from `output` is bumpless.
    pub fn take_over(&mut self, output: f32, pitch: f32, pitch_rate: f32) {
        // Solve the next update's output for the integral that reproduces `output`.
        let setpoint = self.setpoint();
        let g = self.gains.pitch;
        let pd = -(g.kp * (setpoint - pitch)) + g.kd * pitch_rate;
        self.pitch.set_integral(-(output - pd));
        self.last_output = output;
    }

    /// Forgets the integral, the estimate and the setpoints' progress.
    pub fn reset(&mut self) {
        self.pitch.reset();
        self.estimator.reset();
        self.position_setpoint = 0.0;
        self.last_output = 0.0;
    }

    /// The estimated speed and position minus the speed command and the setpoint it integrates
    /// (m/s, m): what the outer loop, the LQR and a policy's `position_error` act on.
    pub fn tracking_errors(&self) -> [f32; 2] {
        [
            self.estimator.speed() - self.speed_setpoint,
            self.estimator.position() - self.position_setpoint,
        ]
    }

    fn setpoint(&self) -> f32 {
        let [e_v, e_p] = self.tracking_errors();
        let lean = -(self.gains.speed * e_v + self.gains.position * e_p);
        self.pitch_offset + lean.clamp(-self.gains.max_lean, self.gains.max_lean)
    }

    /// One sample from the filtered pitch and the zeroed gyro rate (rad, rad/s); returns the
    /// output in [−1, 1], positive driving forward. Non-finite input returns 0.
    pub fn update(&mut self, pitch: f32, pitch_rate: f32) -> f32 {
        self.update_with(pitch, pitch_rate, 0.0)
    }

    /// [`Self::update`] with `extra` added to the output (an excitation signal): the speed
    /// estimate follows the sum, which is what the motors get.
    pub fn update_with(&mut self, pitch: f32, pitch_rate: f32, extra: f32) -> f32 {
        self.update_shaped(pitch, pitch_rate, extra, |u| u)
    }

    /// [`Self::update_with`] with the output passed through `shape` (the loop's reversal band)
    /// before the speed estimate follows it: the estimate models what the motors get.
    pub fn update_shaped(
        &mut self,
        pitch: f32,
        pitch_rate: f32,
        extra: f32,
        shape: impl FnOnce(f32) -> f32,
    ) -> f32 {
        if !(pitch.is_finite() && pitch_rate.is_finite()) {
            return 0.0;
        }
        self.position_setpoint += self.speed_setpoint * self.dt;
        let setpoint = self.setpoint();
        // Leaning forward (pitch above setpoint) must drive forward, so the PID's output, which
        // pushes the measurement towards the setpoint, is negated.
        let u = shape(-self.pitch.update_with_rate(setpoint, pitch, pitch_rate) + extra);
        self.estimator.update(u, pitch_rate);
        self.last_output = u;
        u
    }

    /// Advances the estimator with an output another controller sent (so a later switch to this
    /// controller starts from a current speed estimate).
    pub fn observe(&mut self, output: f32, pitch_rate: f32) {
        self.position_setpoint += self.speed_setpoint * self.dt;
        self.estimator.update(output, pitch_rate);
        self.last_output = output;
    }

    /// The last output.
    pub fn last_output(&self) -> f32 {
        self.last_output
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const EST: SpeedEstimatorConfig = SpeedEstimatorConfig {
        full_speed: 20.0,
        wheel_radius: 0.025,
        time_constant: 0.1,
    };

    fn gains() -> BalanceGains {
        BalanceGains {
            pitch: PidGains {
                kp: 5.0,
                ki: 1.0,
                kd: 0.2,
            },
            speed: 0.1,
            position: 0.05,
            max_lean: 0.1,
        }
    }

    #[test]
    fn the_estimate_follows_a_first_order_lag_and_integrates_position() {
        let mut e = SpeedEstimator::new(EST, 0.01).unwrap();
        // After one time constant of full command the wheel rate is 1 − 1/e of full speed.
        for _ in 0..10 {
            e.update(1.0, 0.0);
        }
        let want = 0.025 * 20.0 * (1.0 - expf(-1.0));
        assert!((e.speed() - want).abs() < 1e-4, "{} vs {want}", e.speed());
        assert!(e.position() > 0.0 && e.position() < want * 0.1);
        // Body rotation adds r·θ̇ to ground speed at once (the wheel turns with the body).
        let before = e.speed();
        let s = e.update(e.wheel_rate / 20.0, 2.0);
        assert!((s - before - 0.05).abs() < 1e-4);
    }

    #[test]
    fn leaning_forward_drives_forward_and_moving_forward_leans_back() {
        let mut b = Balance::new(gains(), EST, 0.01).unwrap();
        assert!(b.update(0.05, 0.0) > 0.0);
        // After driving forward for a while the setpoint has moved backwards.
        for _ in 0..50 {
            b.update(0.05, 0.0);
        }
        assert!(b.estimator().speed() > 0.0);
        assert!(b.setpoint() < 0.0 && b.setpoint() >= -0.1);
    }

    #[test]
    fn take_over_is_bumpless() {
        let mut b = Balance::new(gains(), EST, 0.01).unwrap();
        b.take_over(0.3, 0.02, 0.1);
        let u = b.update(0.02, 0.1);
        // The integral moves by Ki·e·dt in one sample: 1·0.02·0.01.
        assert!((u - 0.3).abs() < 1e-3, "{u}");
    }

    #[test]
    fn bad_settings_are_refused_and_nan_is_ignored() {
        let mut bad = EST;
        bad.time_constant = 0.0;
        assert_eq!(
            SpeedEstimator::new(bad, 0.01).unwrap_err().field,
            "estimator.time_constant"
        );
        let mut g = gains();
        g.max_lean = f32::NAN;
        assert_eq!(
            Balance::new(g, EST, 0.01).unwrap_err().field,
            "balance.max_lean"
        );
        let mut b = Balance::new(gains(), EST, 0.01).unwrap();
        b.update(0.01, 0.0);
        let before = b.clone();
        assert_eq!(b.update(f32::NAN, 0.0), 0.0);
        assert_eq!(b, before);
    }
}
