//! Errors reading or writing checkpoints.

use std::path::PathBuf;

/// Why a checkpoint could not be read, checked or written. Every variant names the file.
#[derive(Debug, thiserror::Error)]
pub enum CheckpointError {
    /// The file could not be read or written.
    // The I/O error is in the message and deliberately not the error's `source()`: a caller
    // printing the chain (`{:#}`) would say it twice.
    #[error("cannot {action} {}: {error}", path.display())]
    Io {
        /// `"read"` or `"write"`.
        action: &'static str,
        /// The checkpoint file.
        path: PathBuf,
        /// The I/O error.
        error: std::io::Error,
    },
    /// The bytes are not a valid safetensors file (truncated, corrupt header, …).
    #[error("{}: not a valid checkpoint file ({reason})", path.display())]
    Corrupt {
        /// The checkpoint file.
        path: PathBuf,
        /// What is wrong with it.
        reason: String,
    },
    /// The file is valid safetensors but its content breaks the checkpoint contract.
    #[error("{}: {reason}", path.display())]
    Invalid {
        /// The checkpoint file.
        path: PathBuf,
        /// Which tensor or field is wrong and how.
        reason: String,
    },
}

/// What is wrong with a checkpoint's content (the file it came from is named by
/// [`CheckpointError`] around it).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ContentError {
    /// A tensor the network or normaliser needs is absent.
    #[error("tensor `{0}` is missing")]
    MissingTensor(String),
    /// A tensor has the wrong shape.
    #[error("tensor `{name}` has shape {got:?}, expected {expected:?}")]
    Shape {
        /// The tensor.
        name: String,
        /// Its shape in the file.
        got: Vec<usize>,
        /// The shape the metadata implies.
        expected: Vec<usize>,
    },
    /// The normaliser's variance is negative somewhere.
    #[error("tensor `obs_norm.var` is negative at index {0}")]
    NegativeVariance(usize),
    /// The action space cannot be acted in (no actions, bounds non-finite or crossed).
    #[error("action space: {0}")]
    ActionSpace(String),
    /// The normaliser's settings cannot work.
    #[error("obs_norm clip must be positive and epsilon non-negative")]
    Normaliser,
    /// The checkpoint could not be serialised (metadata or tensor layout).
    #[error("cannot serialise the checkpoint: {0}")]
    Serialise(String),
}
