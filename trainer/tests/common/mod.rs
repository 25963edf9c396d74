//! Where the trainer's integration tests find the workspace's files.
// Each test crate that includes this module uses a different part of it.
#![allow(dead_code)]

use std::path::PathBuf;

/// The workspace root.
pub fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("..")
}

/// The committed reference checkpoint.
pub fn reference() -> PathBuf {
    root().join("firmware/policy/reference.safetensors")
}

/// The committed reference checkpoint as `eval --controller` takes it.
pub fn reference_policy() -> String {
    reference().display().to_string()
}
