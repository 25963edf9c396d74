//! Errors an environment reports instead of panicking.

use std::sync::Arc;

/// Why an environment refused a call. New variants may be added, so a `match` needs a
/// wildcard arm.
#[derive(Debug, Clone, thiserror::Error)]
#[non_exhaustive]
pub enum EnvError {
    /// The action slice has the wrong length.
    #[error("action has {got} values, the action space needs {expected}")]
    ActionShape {
        /// Values the action space needs.
        expected: usize,
        /// Values given.
        got: usize,
    },
    /// The observation buffer has the wrong length.
    #[error("observation buffer has {got} slots, the observation space needs {expected}")]
    ObservationShape {
        /// Slots the observation space needs.
        expected: usize,
        /// Slots given.
        got: usize,
    },
    /// An action value is NaN, infinite, or not a valid discrete index.
    #[error("action value {value} at index {index} is invalid: {reason}")]
    InvalidAction {
        /// Position in the action slice.
        index: usize,
        /// The value given.
        value: f32,
        /// What a valid value is.
        reason: &'static str,
    },
    /// The firmware's start-up gyro zeroing gave up on the robot held still: the simulated IMU
    /// is too noisy for its motion limit.
    #[error(
        "gyro zeroing gave up after {restarts} restarts on a robot held still: the simulated IMU is too noisy for the firmware's motion limit (lower sim.imu.gyro_noise_density or sim.randomize.imu_noise)"
    )]
    ZeroingFailed {
        /// Restarts before it gave up.
        restarts: u16,
    },
    /// `step` was called before the first `reset`, or after an episode ended without a reset.
    #[error("step called on an environment that needs reset first")]
    NeedsReset,
    /// A user environment's own failure ([`EnvError::custom`]), its message as given.
    #[error("{0}")]
    Custom(Arc<dyn std::error::Error + Send + Sync>),
}

impl EnvError {
    /// An environment's own failure, from an error or a message:
    /// `EnvError::custom("the simulator diverged")`.
    pub fn custom(error: impl Into<Box<dyn std::error::Error + Send + Sync>>) -> Self {
        Self::Custom(Arc::from(error.into()))
    }
}

/// Two errors are equal when they are the same variant with the same fields; two
/// [`EnvError::Custom`] when their messages are.
impl PartialEq for EnvError {
    fn eq(&self, other: &Self) -> bool {
        use EnvError::*;
        match (self, other) {
            (
                ActionShape {
                    expected: a,
                    got: b,
                },
                ActionShape {
                    expected: c,
                    got: d,
                },
            )
            | (
                ObservationShape {
                    expected: a,
                    got: b,
                },
                ObservationShape {
                    expected: c,
                    got: d,
                },
            ) => a == c && b == d,
            (
                InvalidAction {
                    index: a,
                    value: b,
                    reason: c,
                },
                InvalidAction {
                    index: d,
                    value: e,
                    reason: f,
                },
            ) => a == d && b.to_bits() == e.to_bits() && c == f,
            (ZeroingFailed { restarts: a }, ZeroingFailed { restarts: b }) => a == b,
            (NeedsReset, NeedsReset) => true,
            (Custom(a), Custom(b)) => a.to_string() == b.to_string(),
            _ => false,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_users_error_keeps_its_message() {
        let e = EnvError::custom("the simulator diverged at t = 3 s");
        assert_eq!(e.to_string(), "the simulator diverged at t = 3 s");
        assert_eq!(e, EnvError::custom("the simulator diverged at t = 3 s"));
        assert_ne!(e, EnvError::NeedsReset);
        let io = EnvError::custom(std::io::Error::other("socket closed"));
        assert_eq!(io.to_string(), "socket closed");
    }
}
