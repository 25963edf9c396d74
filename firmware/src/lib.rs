//! The Epersist robot's brain, as the ESP32 runs it: `#![no_std]`, no heap, no build-time inputs.
//!
//! Everything between the chip's pins and the controller's numbers lives here exactly once:
//! MPU6050 raw counts → SI units, start-up gyro zeroing, the complementary filter of the paper's
//! eq. 5, and the actuation mapping (controller output → PWM duty with dead-zone compensation).
//! The simulator links this crate, so a policy in training sees exactly what the chip computes.
#![no_std]

pub mod actuation;
pub mod app;
pub mod axes;
pub mod balance;
pub mod control;
pub mod defaults;
pub mod error;
pub mod excitation;
pub mod filter;
pub mod gyro_zero;
pub mod imu;
pub mod l298n;
pub mod loop_config;
pub mod mpu6050;
pub mod outbox;
pub mod path;
pub mod path_run;
pub mod pid;
pub mod pose;
pub mod protocol;
pub mod safety;
pub mod sensing;
pub mod units;
pub mod yaw_rate;

/// The fixed-point MLP kernel (its own crate, so that other microcontroller crates can run
/// exported policies without the robot's drivers).
pub use epersist_qmlp as qmlp;
pub use epersist_qmlp::q_policy;

pub use actuation::{Actuation, Direction, DriveMode, MotorCommand};
pub use axes::{Axis, AxisMap};
pub use balance::{Balance, BalanceGains, SpeedEstimator, SpeedEstimatorConfig};
pub use control::{ControlLoop, Mode, PolicyFn, QPolicyRunner, Sensed, Steering, Tick};
pub use error::ConfigError;
pub use filter::ComplementaryFilter;
pub use gyro_zero::{GyroZeroing, ZeroingStatus};
pub use imu::{AccelRange, GyroRange, ImuSample, ImuScale, OffsetRegisters, RawSample};
pub use loop_config::{Feature, LoopConfig, Observation};
pub use path::{Follower, FollowerConfig, Guidance, Path, PathError};
pub use path_run::{PathRun, PathState};
pub use pid::{Pid, PidGains};
pub use pose::Pose;
pub use sensing::{Attitude, Sensing, SensingConfig, SensingOutput};
