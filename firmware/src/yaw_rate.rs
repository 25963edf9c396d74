//! Holding a yaw rate (`TURN`'s) with the differential output, added to the left motor and
//! taken from the right one: a PI on the zeroed gyro's yaw rate, so that the robot turns at the
//! rate asked for whatever its motors' mismatch, rather than by a fixed differential.

/// Largest yaw rate the loop holds, rad/s (`TURN`'s limit): in the simulator the standing
/// robot turns at about 1.3 rad/s at the largest differential, so this leaves the PI room to
/// correct a mismatch while turning.
pub const MAX_RATE: f32 = 1.0;

/// Largest differential output, added to one wheel's duty and taken from the other's: the
/// pitch loop keeps the rest of the duty range.
pub const MAX_DIFFERENTIAL: f32 = 0.3;

/// Proportional gain, differential per rad/s of yaw-rate error. In the simulator a differential
/// of 0.1 turns the standing robot at about 0.42 rad/s, so the loop's gain is about 0.2: gentle,
/// with the integral doing most of the work. An assumption to re-measure on the real robot.
pub const KP: f32 = 0.05;

/// Integral gain, differential per rad of accumulated yaw error: it removes the motors' steady
/// mismatch within a few seconds.
pub const KI: f32 = 0.25;

/// A PI holding the yaw rate.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct YawRateHold {
    integral: f32,
}

impl YawRateHold {
    /// Forgets the accumulated error (when the controllers reset, e.g. on arming, or the loop
    /// returns to holding a yaw rate from a raw differential).
    pub fn reset(&mut self) {
        self.integral = 0.0;
    }

    /// The differential output (positive: left wheel faster, turning right, clockwise) that drives the
    /// measured yaw rate `measured` towards `wanted` (rad/s, counterclockwise), after `dt`
    /// seconds; within ±[`MAX_DIFFERENTIAL`], the integral held where the output saturates.
    pub fn update(&mut self, wanted: f32, measured: f32, dt: f32) -> f32 {
        let error = wanted - measured;
        let next = self.integral + error * dt;
        // Counterclockwise is a negative differential (the right wheel faster).
        let out = -(KP * error + KI * next);
        if out.abs() <= MAX_DIFFERENTIAL {
            self.integral = next;
            out
        } else {
            (-(KP * error + KI * self.integral)).clamp(-MAX_DIFFERENTIAL, MAX_DIFFERENTIAL)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_steady_error_winds_the_output_up_to_its_limit_and_no_further_than_it() {
        let mut h = YawRateHold::default();
        // Wanting to turn left (counterclockwise) while still: a growing negative differential.
        let first = h.update(0.5, 0.0, 0.005);
        assert!(first < 0.0);
        let mut last = first;
        for _ in 0..10_000 {
            last = h.update(0.5, 0.0, 0.005);
        }
        assert!(
            (-MAX_DIFFERENTIAL..-MAX_DIFFERENTIAL + 1e-3).contains(&last),
            "{last}"
        );
        // The integral stopped at the limit: reversing the error unwinds at once.
        assert!(h.update(-0.5, 0.0, 0.005) > -MAX_DIFFERENTIAL);
        h.reset();
        assert_eq!(h.update(0.0, 0.0, 0.005), 0.0);
    }
}
