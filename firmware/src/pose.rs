//! Dead reckoning: the robot's heading from the gyro's yaw rate, and its position on the ground
//! from the loop's speed estimate along that heading.
//!
//! The paper's robot has no wheel encoders, so this is all the chip knows of where it is: the
//! heading drifts with the zeroed gyro's residual bias and noise, and the position inherits the
//! encoderless speed estimate's error (it scales the distance). Evaluation, the SIL and the chip
//! run this same code, so each sees the same estimate.

/// Where the robot thinks it is since the pose was last reset: `x` along the heading at reset,
/// `y` to its left, `heading` counterclockwise from `x` seen from above (the frame of
/// `epersist_robot`'s truth `world_xy` and `yaw`).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Pose {
    /// Forward of the start, m.
    pub x: f32,
    /// Left of the start, m.
    pub y: f32,
    /// Heading, rad (unwrapped: a full turn is 2π, not 0).
    pub heading: f32,
}

/// Largest |x| and |y| the link reports, m: a bound on the replies' and telemetry's length
/// (dead reckoning has none of its own), far beyond any room a path runs in.
pub const REPORT_LIMIT_M: f32 = 9_999.0;

impl Pose {
    /// The pose as the link reports it (`PATH?`, telemetry): x and y within
    /// ±[`REPORT_LIMIT_M`], the heading wrapped into (−π, π].
    pub fn reported(&self) -> Self {
        Self {
            x: self.x.clamp(-REPORT_LIMIT_M, REPORT_LIMIT_M),
            y: self.y.clamp(-REPORT_LIMIT_M, REPORT_LIMIT_M),
            heading: crate::units::wrap_angle(self.heading),
        }
    }

    /// One tick of `dt` seconds at yaw rate `yaw_rate` (rad/s) and forward speed `speed` (m/s):
    /// the heading first, then the position along the heading at the tick's midpoint.
    #[inline]
    pub fn advance(&mut self, yaw_rate: f32, speed: f32, dt: f32) {
        let mid = self.heading + 0.5 * yaw_rate * dt;
        self.heading += yaw_rate * dt;
        self.x += speed * libm::cosf(mid) * dt;
        self.y += speed * libm::sinf(mid) * dt;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_quarter_circle_ends_a_radius_ahead_and_to_the_left() {
        // 0.1 m/s around a 0.5 m radius to the left: a quarter turn takes π/4·10 s.
        let (v, r, dt) = (0.1f32, 0.5f32, 0.005f32);
        let steps = (core::f32::consts::FRAC_PI_2 * r / v / dt).round() as u32;
        let mut p = Pose::default();
        for _ in 0..steps {
            p.advance(v / r, v, dt);
        }
        assert!(
            (p.heading - core::f32::consts::FRAC_PI_2).abs() < 1e-3,
            "{p:?}"
        );
        assert!((p.x - r).abs() < 1e-3 && (p.y - r).abs() < 1e-3, "{p:?}");
    }

    #[test]
    fn the_reported_pose_is_bounded_and_its_heading_wrapped() {
        let far = Pose {
            x: 1e30,
            y: f32::MIN,
            heading: 3.0 * core::f32::consts::PI + 0.5,
        };
        let r = far.reported();
        assert_eq!((r.x, r.y), (REPORT_LIMIT_M, -REPORT_LIMIT_M));
        assert!(
            (r.heading - (0.5 - core::f32::consts::PI)).abs() < 1e-5,
            "{r:?}"
        );
        let left = Pose {
            heading: -core::f32::consts::FRAC_PI_2,
            ..Pose::default()
        };
        assert_eq!(left.reported(), left);
    }

    #[test]
    fn straight_ahead_runs_along_x_and_the_heading_is_unwrapped() {
        let mut p = Pose::default();
        for _ in 0..200 {
            p.advance(0.0, 0.2, 0.005);
        }
        assert!((p.x - 0.2).abs() < 1e-5 && p.y.abs() < 1e-7, "{p:?}");
        for _ in 0..1000 {
            p.advance(2.0 * core::f32::consts::PI, 0.0, 0.005);
        }
        assert!(
            (p.heading - 10.0 * core::f32::consts::PI).abs() < 1e-3,
            "{p:?}"
        );
    }
}
