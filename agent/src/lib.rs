//! Advantage actor-critic (A2C) in Burn.
//!
//! The networks are Burn modules ([`network::ActorCritic`]); the update's backward pass is
//! written out on Burn tensors ([`backprop`], [`loss_grad`]), bit for bit Burn autodiff's
//! (autodiff differentiates the loss only with CAPS on); parameters live in a
//! [`params::ParamStore`] of plain vectors that the optimizer, the checkpoint and the fast f32
//! rollout path ([`epersist_checkpoint::Mlp`]) share.

pub mod a2c;
pub mod backprop;
pub mod buffer;
pub mod checkpoint;
pub mod config;
pub mod device;
pub mod distribution;
pub mod init;
pub mod loss_grad;
pub mod network;
pub mod normalizer;
pub mod optim;
pub mod params;
pub mod rollout;
pub mod update;
