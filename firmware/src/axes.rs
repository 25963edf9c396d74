//! Which chip axes carry the robot's pitch: mounting is configuration, not code.

use crate::imu::ImuSample;

/// One of the chip's three axes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
#[cfg_attr(feature = "serde", serde(rename_all = "lowercase"))]
pub enum Axis {
    /// The chip's X axis.
    X,
    /// The chip's Y axis.
    Y,
    /// The chip's Z axis.
    Z,
}

impl Axis {
    const fn index(self) -> usize {
        match self {
            Self::X => 0,
            Self::Y => 1,
            Self::Z => 2,
        }
    }
}

/// How the chip is mounted: the axis along the wheel axle (pitch rotates about it), the axis
/// pointing forward and the one pointing up when the robot stands upright, each with a sign.
///
/// The default is the paper's eq. 5: pitch rate is `g_x` and the accelerometer pitch is
/// `atan2(a_y, a_z)`, i.e. X along the axle, Y forward, Z up. A positive pitch then tilts the
/// top of the robot towards +Y.
#[derive(Debug, Clone, Copy, PartialEq)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
pub struct AxisMap {
    /// Axis along the axle; the gyro reads pitch rate on it.
    pub axle: Axis,
    /// Axis pointing forward at upright.
    pub forward: Axis,
    /// Axis pointing up at upright.
    pub up: Axis,
    /// `+1.0` or `-1.0`: flips the pitch sign when the chip is mounted the other way round.
    pub sign: f32,
}

impl Default for AxisMap {
    fn default() -> Self {
        Self {
            axle: Axis::X,
            forward: Axis::Y,
            up: Axis::Z,
            sign: 1.0,
        }
    }
}

impl AxisMap {
    /// Pitch rate in rad/s from a gyro vector in the chip's axes.
    #[inline]
    pub fn pitch_rate(&self, gyro: &[f32; 3]) -> f32 {
        self.sign * gyro[self.axle.index()]
    }

    /// Yaw rate in rad/s (counterclockwise seen from above) from a gyro vector in the chip's
    /// axes: the rate about the up axis, which is the heading's rate while the robot stands near
    /// upright. Mounted the other way round (`sign` −1: axle and forward reversed), the up axis
    /// still points up, so no sign applies.
    #[inline]
    pub fn yaw_rate(&self, gyro: &[f32; 3]) -> f32 {
        gyro[self.up.index()]
    }

    /// The accelerometer's pitch estimate, `atan2(a_forward, a_up)` (eq. 5's `ATAN2(a_y, a_z)`).
    #[inline]
    pub fn accel_pitch(&self, sample: &ImuSample) -> f32 {
        libm::atan2f(
            self.sign * sample.accel[self.forward.index()],
            sample.accel[self.up.index()],
        )
    }

    /// True when the three axes are distinct and the sign is ±1.
    pub fn is_valid(&self) -> bool {
        self.axle != self.forward
            && self.axle != self.up
            && self.forward != self.up
            && (self.sign == 1.0 || self.sign == -1.0)
    }
}
