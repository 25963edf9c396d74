//! Where the trainer's integration tests find the workspace's files, and the scratch
//! directories they write in.
// Each test crate that includes this module uses a different part of it.
#![allow(dead_code)]

use std::path::{Path, PathBuf};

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

/// A test's own directory under the system's temporary directory, removed when the test passes
/// and kept, with its path printed, when it fails (what the failing run wrote is the evidence).
#[derive(Debug)]
pub struct Scratch(PathBuf);

impl Scratch {
    /// `epersist-<group>-<name>-<pid>`, emptied of an earlier run's files and created.
    pub fn new(group: &str, name: &str) -> Self {
        let s = Self::unmade(group, name);
        std::fs::create_dir_all(&s.0).unwrap();
        s
    }

    /// The same path, emptied but not created: for a command that must make it itself.
    pub fn unmade(group: &str, name: &str) -> Self {
        let d =
            std::env::temp_dir().join(format!("epersist-{group}-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        Self(d)
    }
}

impl std::ops::Deref for Scratch {
    type Target = Path;
    fn deref(&self) -> &Path {
        &self.0
    }
}

impl AsRef<Path> for Scratch {
    fn as_ref(&self) -> &Path {
        &self.0
    }
}

impl Drop for Scratch {
    fn drop(&mut self) {
        if std::thread::panicking() {
            eprintln!("kept {} for inspection", self.0.display());
        } else {
            let _ = std::fs::remove_dir_all(&self.0);
        }
    }
}
