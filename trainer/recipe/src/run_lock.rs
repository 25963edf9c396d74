//! A run directory's lock: one training process at a time writes a run directory, so two
//! `train --resume` of the same run (or a new run racing into an empty directory) cannot
//! interleave their checkpoints.

use std::fs::{File, OpenOptions, TryLockError};
use std::path::Path;

use anyhow::{Context, bail};

/// The lock file's name in a run directory (empty; kept after the run, ignored by the checks
/// that a new run's directory is empty).
pub const LOCK_NAME: &str = ".lock";

/// An exclusive lock on a run directory, held until dropped. The operating system releases it
/// when the process ends, however it ends, so a killed run leaves no stale lock behind.
#[derive(Debug)]
pub struct RunLock {
    _file: File,
}

impl RunLock {
    /// Takes `dir`'s lock, or refuses if another process holds it.
    pub fn acquire(dir: &Path) -> anyhow::Result<Self> {
        let path = dir.join(LOCK_NAME);
        let file = OpenOptions::new()
            .create(true)
            .truncate(false)
            .write(true)
            .open(&path)
            .with_context(|| {
                format!(
                    "run directory {} cannot be written (creating its lock {})",
                    dir.display(),
                    path.display()
                )
            })?;
        match file.try_lock() {
            Ok(()) => Ok(Self { _file: file }),
            Err(TryLockError::WouldBlock) => bail!(
                "another epersist process is training in {} (it holds {}): wait for it to finish, or train into another directory",
                dir.display(),
                path.display()
            ),
            Err(TryLockError::Error(e)) => {
                Err(e).with_context(|| format!("locking {}", path.display()))
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_second_holder_is_refused_until_the_first_lets_go() {
        let dir = std::env::temp_dir().join(format!("epersist-lock-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let first = RunLock::acquire(&dir).unwrap();
        let e = format!("{:#}", RunLock::acquire(&dir).unwrap_err());
        assert!(e.contains("another epersist process is training"), "{e}");
        drop(first);
        let _again = RunLock::acquire(&dir).unwrap();
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
