//! The paper's two-wheeled self-balancing robot: parameters, motors, MPU6050, the rapier3d
//! simulation, the wheeled-pendulum reduced model, and the environment over either.

pub mod config;
pub mod env;
pub mod imu;
pub mod motor;
pub mod params;
pub mod plant;
pub mod rapier_plant;
pub mod wheeled;

pub use config::{DriveModeName, Randomization, RewardConfig, RobotEnvConfig};
pub use env::{RobotEnv, TwsbrEnv, WheeledEnv};
pub use params::RobotParams;
pub use plant::{Plant, PlantState};
