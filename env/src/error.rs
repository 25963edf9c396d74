//! Errors an environment reports instead of panicking.

/// Why an environment refused a call.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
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
}
