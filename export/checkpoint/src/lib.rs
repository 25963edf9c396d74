//! Epersist's checkpoint format and the policy it holds, readable without Burn.
//!
//! A checkpoint is one `.safetensors` file: every tensor (actor and critic weights, the
//! observation normaliser, optimizer state) as a named f32 tensor, and one JSON document in the
//! file's metadata under the key [`META_KEY`] (format version, step counts, the environment's
//! observation/action description, network shape, the loop contract, configuration). The
//! trainer writes it; evaluation, the exporter and the firmware's build script read it. Since
//! format 3 a SHA-256 over the metadata and every tensor is the metadata's last field, checked
//! by every reader ([`content_digest`]), so a damaged or edited file is refused instead
//! of acting differently.
//! [`Policy`] runs a checkpoint's deterministic policy in plain f32 ([`Mlp`]), as rollouts,
//! evaluation and the exporter's error measurement do.

pub mod atomic;
pub mod checkpoint;
pub mod digest;
pub mod error;
pub mod mlp;
pub mod policy;

pub use checkpoint::{
    ActionSpec, Checkpoint, CheckpointMeta, EnvSpec, FORMAT_VERSION, INTEGRITY_FIELD, LearnerSpec,
    META_KEY, NetworkSpec, OLDEST_FORMAT_VERSION, ObsNormSpec, RewardNormSpec, Tensor,
    content_digest,
};
pub use error::{CheckpointError, ContentError};
pub use mlp::{Activation, Dense, Mlp};
pub use policy::Policy;
