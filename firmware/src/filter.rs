//! The complementary filter of the paper's eq. 5.

use crate::error::{ConfigError, check_range};

/// Fuses the gyro's pitch rate with the accelerometer's pitch: φ = α(φ̂ + ω·dt) + (1−α)·θ_acc.
///
/// Eq. 5 as printed is `φ = α(φ̂ + g_x) + (1−α)·ATAN2(a_y, a_z)`: it adds the gyro rate without
/// multiplying by the sample time, and starts from φ̂(0) = 0. Here the rate is integrated over
/// `dt` (otherwise the units do not add up and the result depends on the loop rate), and the
/// first estimate is the accelerometer's own angle, so a robot switched on tilted does not see a
/// phantom transient of (1−α)-weighted convergence from zero.
#[derive(Debug, Clone, PartialEq)]
pub struct ComplementaryFilter {
    alpha: f32,
    dt: f32,
    estimate: Option<f32>,
}

impl ComplementaryFilter {
    /// Default α: 0.98 at 200 Hz, a crossover time constant α·dt/(1−α) ≈ 0.25 s (an assumption;
    /// the paper does not give α).
    pub const DEFAULT_ALPHA: f32 = 0.98;

    /// A filter with weight `alpha` on the gyro path (in [0, 1]) and sample time `dt` seconds (> 0).
    pub fn new(alpha: f32, dt: f32) -> Result<Self, ConfigError> {
        check_range(alpha, 0.0, 1.0, "filter.alpha", "a number in [0, 1]")?;
        if !(dt.is_finite() && dt > 0.0) {
            return Err(ConfigError::new(
                "filter.dt",
                "a positive number of seconds",
            ));
        }
        Ok(Self {
            alpha,
            dt,
            estimate: None,
        })
    }

    /// The gyro-path weight α.
    pub fn alpha(&self) -> f32 {
        self.alpha
    }

    /// The sample time in seconds.
    pub fn dt(&self) -> f32 {
        self.dt
    }

    /// The current estimate in radians, `None` before the first update.
    pub fn estimate(&self) -> Option<f32> {
        self.estimate
    }

    /// Forgets the estimate; the next update seeds it from the accelerometer again.
    pub fn reset(&mut self) {
        self.estimate = None;
    }

    /// One step: `rate` is the pitch rate (rad/s), `accel_pitch` the accelerometer's pitch (rad).
    /// Returns the new estimate in radians.
    #[inline]
    pub fn update(&mut self, rate: f32, accel_pitch: f32) -> f32 {
        let next = match self.estimate {
            None => accel_pitch,
            Some(prev) => self.alpha * (prev + rate * self.dt) + (1.0 - self.alpha) * accel_pitch,
        };
        self.estimate = Some(next);
        next
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::units::deg_to_rad;

    #[test]
    fn converges_to_a_held_tilt_within_one_degree() {
        let mut f = ComplementaryFilter::new(0.98, 0.005).unwrap();
        let tilt = deg_to_rad(12.0);
        // Start from a wrong seed (level) to show convergence, not just seeding.
        f.update(0.0, 0.0);
        let mut est = 0.0;
        for k in 0..400 {
            // Accelerometer noise of ±0.5°, gyro reads a small residual bias.
            let noise = if k % 2 == 0 {
                deg_to_rad(0.5)
            } else {
                -deg_to_rad(0.5)
            };
            est = f.update(deg_to_rad(0.05), tilt + noise);
        }
        assert!(
            (est - tilt).abs() < deg_to_rad(1.0),
            "estimate {est} vs {tilt}"
        );
    }

    #[test]
    fn tracks_a_ramp_with_bounded_lag() {
        let dt = 0.005;
        let mut f = ComplementaryFilter::new(0.98, dt).unwrap();
        let rate = deg_to_rad(20.0);
        let bias = deg_to_rad(0.2);
        let mut worst: f32 = 0.0;
        for k in 0..400 {
            let truth = rate * dt * k as f32;
            // ±1° accelerometer noise and a 0.2 °/s gyro bias: the estimate stays close.
            let noise = if k % 2 == 0 {
                deg_to_rad(1.0)
            } else {
                -deg_to_rad(1.0)
            };
            let est = f.update(rate + bias, truth + noise);
            // The seed carries the first sample's 1° noise; judge after four time constants.
            if k >= 200 {
                worst = worst.max((est - truth).abs());
            }
        }
        assert!(worst < deg_to_rad(0.25), "worst ramp error {worst}");
    }

    #[test]
    fn seeds_from_the_accelerometer() {
        let mut f = ComplementaryFilter::new(0.98, 0.005).unwrap();
        assert_eq!(f.estimate(), None);
        assert_eq!(f.update(1.0, 0.3), 0.3);
    }

    #[test]
    fn refuses_bad_parameters() {
        assert_eq!(
            ComplementaryFilter::new(1.5, 0.005).unwrap_err().field,
            "filter.alpha"
        );
        assert_eq!(
            ComplementaryFilter::new(f32::NAN, 0.005).unwrap_err().field,
            "filter.alpha"
        );
        assert_eq!(
            ComplementaryFilter::new(0.9, 0.0).unwrap_err().field,
            "filter.dt"
        );
    }
}
