//! The paper's two-wheeled self-balancing robot as an [`epersist_env::Env`]: parameters (the
//! paper's Table 1), motors, MPU6050, the rapier3d simulation, the wheeled-pendulum reduced
//! model, and the environment over either, whose step runs the firmware's own control loop.

pub mod config;
pub mod env;
pub mod imu;
pub mod loop_config;
pub mod motor;
pub mod params;
pub mod plant;
pub mod rapier_plant;
pub mod wheeled;

pub use config::{
    CommandConfig, FULL_OBSERVATION, PITCH_OBSERVATION, Randomization, RewardConfig, RobotEnvConfig,
};
pub use env::{Recording, RobotEnv, TwsbrEnv, WheeledEnv};
pub use loop_config::loop_config;
pub use params::RobotParams;
pub use plant::{Plant, PlantState};
