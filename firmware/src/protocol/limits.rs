//! Limits of the settable values: what a command may set, and the smallest number it takes.

/// Pitch offset, degrees.
pub const PITCH_DEG: f32 = 10.0;
/// Speed setpoint, m/s, in both modes (the policy observes it; training draws commands
/// within it): the encoderless speed estimate is an open-loop motor model, and in simulation
/// 0.2 m/s already drove the motors into saturation and the robot over.
pub const SPEED: f32 = 0.15;
/// Turn: the yaw rate the loop holds, rad/s, counterclockwise positive (the differential that
/// holds it stays within [`crate::yaw_rate::MAX_DIFFERENTIAL`]).
pub const TURN: f32 = crate::yaw_rate::MAX_RATE;
/// A waypoint's coordinates, m (`WP x y`): the path's own bound.
pub const WAYPOINT: f32 = crate::path::MAX_COORDINATE;
/// Pitch-loop gains (kp, ki, kd) at most this.
pub const GAIN: f32 = 1000.0;
/// Outer-loop gains (speed, position) at most this.
pub const OUTER_GAIN: f32 = 10.0;
/// Telemetry rate, Hz (0 = off).
pub const TELEMETRY_HZ: u16 = 50;
/// Largest excitation amplitude, in controller output (duty) units: enough to cross the
/// motors' dead zone, small enough that the cascade (which has the rest) keeps the robot up.
pub const EXCITE_AMPLITUDE: f32 = 0.3;
/// Longest excitation, s.
pub const EXCITE_SECONDS: f32 = 300.0;
/// Smallest magnitude of a non-zero number: smaller ones are refused as out of range (they
/// do nothing a 0 would not, and their decimal form is long).
pub const MIN_MAGNITUDE: f32 = 1e-6;
