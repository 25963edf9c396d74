//! Epersist's checkpoint format and what reads it without Burn.
//!
//! A checkpoint is one `.safetensors` file: every tensor (actor and critic weights, the
//! observation normaliser, optimizer state) as a named f32 tensor, and one JSON document in the
//! file's metadata under the key [`checkpoint::META_KEY`] (format version, step counts, the
//! environment's observation/action description, network shape, configuration). The trainer
//! writes it, the exporter and the firmware's build script read it; see the README's
//! "Checkpoint format" section, which this crate is the reference implementation of.

pub mod atomic;
pub mod checkpoint;
pub mod embed;
pub mod error;
pub mod mlp;
pub mod policy;
pub mod quantize;

pub use checkpoint::{
    ActionSpec, Checkpoint, CheckpointMeta, EnvSpec, NetworkSpec, ObsNormSpec, Tensor,
};
pub use error::CheckpointError;
pub use mlp::{Activation, Dense, Mlp};
pub use policy::Policy;
