//! Gymnasium-style environments for Epersist.
//!
//! [`Env`] is the contract every environment keeps (`reset`, `step` with `terminated` and
//! `truncated`, observation and action spaces); [`VecEnv`] steps N of them in parallel with rayon
//! into one contiguous observation buffer; [`wrappers`] holds Gymnasium's wrappers by their
//! names; [`CartPole`] is gymnasium's CartPole-v1, used to validate the learner before it meets
//! the robot, and [`Pendulum`] gymnasium's Pendulum-v1, the standard continuous-control check. Nothing here depends on a physics engine or the robot: the robot is the
//! `epersist-robot` crate, one user of this contract among others.

pub mod cartpole;
pub mod env;
pub mod error;
pub mod pendulum;
pub mod rng;
pub mod space;
pub mod vec_env;
pub mod wrappers;

pub use cartpole::CartPole;
pub use env::{Env, Step, check_obs, check_shapes, discrete_action};
pub use error::EnvError;
pub use pendulum::Pendulum;
pub use rng::EnvRng;
pub use space::{BoxSpace, Space};
pub use vec_env::{EnvChunk, EpisodeInfo, VecEnv};
