//! The learners: advantage actor-critic (A2C) in Burn, and PPO ([`ppo`]) on the same machinery.
//!
//! The networks are Burn modules ([`network::ActorCritic`]); the update's backward pass is
//! written out on Burn tensors ([`backprop`], [`loss_grad`]), bit for bit Burn autodiff's
//! (autodiff differentiates the loss only with CAPS on); parameters live in a
//! [`params::ParamStore`] of plain vectors that the optimizer, the checkpoint and the fast f32
//! rollout path ([`epersist_checkpoint::Mlp`]) share. PPO's many small minibatch steps run on
//! plain slices instead ([`ppo_grad`]).
//!
//! [`learn::learn`] is the learner loop every run goes through, with [`callbacks`] for
//! evaluation, checkpoints, logging and stopping; [`evaluation::evaluate_policy`] evaluates a
//! policy on any environment.

pub mod a2c;
pub mod backprop;
pub mod buffer;
pub mod callbacks;
pub mod checkpoint;
pub mod config;
pub mod device;
pub mod distribution;
pub mod gsde;
pub mod init;
pub mod learn;
pub mod learner;
pub mod loss_grad;
pub mod network;
pub mod normalizer;
pub mod optim;
pub mod params;
pub mod ppo;
pub mod ppo_grad;
#[cfg(test)]
mod ppo_loss;
pub mod reward_normalizer;
pub mod rollout;
pub mod stats;
pub mod update;

/// The one episode loop and `evaluate_policy` (the Burn-free `epersist-rollout` crate's).
pub use epersist_rollout::evaluation;
/// Export from code with calibration rollouts (the `epersist-rollout` crate's).
pub use epersist_rollout::export;
