//! TensorBoard event files under the run directory, with namespaced tags.
//!
//! tensorboard-rs writes valid event files but panics on I/O errors (some in a background
//! thread) and leaves most methods `unimplemented!()`: only `add_scalar` and `flush` are called
//! here, and the directory is created and probed for writing before the writer exists, so a user
//! never sees its panic.

use std::path::{Path, PathBuf};

use anyhow::Context;
use epersist_checkpoint::atomic::ensure_writable_dir;
use tensorboard_rs::summary_writer::SummaryWriter;

/// Scalars for TensorBoard.
pub struct TbLogger {
    writer: SummaryWriter,
    dir: PathBuf,
}

impl TbLogger {
    /// A logger writing into `dir` (created), refused before any writer exists if `dir` is not
    /// writable.
    pub fn new(dir: &Path) -> anyhow::Result<Self> {
        ensure_writable_dir(dir).with_context(|| {
            format!(
                "TensorBoard directory {} cannot be created or written",
                dir.display()
            )
        })?;
        Ok(Self {
            writer: SummaryWriter::new(dir),
            dir: dir.to_path_buf(),
        })
    }

    /// The event-file directory.
    pub fn dir(&self) -> &Path {
        &self.dir
    }

    /// One scalar at `step` (environment steps); non-finite values are skipped.
    pub fn scalar(&mut self, tag: &str, value: f64, step: u64) {
        if value.is_finite() {
            self.writer.add_scalar(tag, value as f32, step as usize);
        }
    }

    /// Writes buffered events to disk.
    pub fn flush(&mut self) {
        self.writer.flush();
    }
}
