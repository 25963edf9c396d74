//! TensorBoard event files with namespaced tags (`train/value_loss`, `eval/return`), written from
//! what the loop and the other callbacks record.
//!
//! tensorboard-rs writes valid event files but panics on I/O errors (some in a background
//! thread) and leaves most methods `unimplemented!()`: only `add_scalar` and `flush` are called
//! here, and the directory is created and probed for writing before the writer exists, so a user
//! never sees its panic.

use std::io;
use std::path::{Path, PathBuf};

use epersist_checkpoint::atomic::ensure_writable_dir;
use tensorboard_rs::summary_writer::SummaryWriter;

use super::{Callback, CallbackError};

/// Writes every recorded scalar to TensorBoard event files in one directory, flushed after
/// each round of records (non-finite values are skipped).
pub struct TensorBoard {
    writer: SummaryWriter,
    dir: PathBuf,
}

impl std::fmt::Debug for TensorBoard {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("TensorBoard")
            .field("dir", &self.dir)
            .finish()
    }
}

impl TensorBoard {
    /// A logger writing into `dir` (created), refused before any writer exists if `dir` is not
    /// writable.
    pub fn new(dir: &Path) -> io::Result<Self> {
        ensure_writable_dir(dir).map_err(|e| {
            io::Error::new(
                e.kind(),
                format!(
                    "TensorBoard directory {} cannot be created or written: {e}",
                    dir.display()
                ),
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

impl<L: ?Sized> Callback<L> for TensorBoard {
    fn on_log(&mut self, step: u64, records: &[(String, f64)]) -> Result<(), CallbackError> {
        for (tag, value) in records {
            self.scalar(tag, *value, step);
        }
        self.flush();
        Ok(())
    }
}

/// Drops, from every event file in `dir`, the records logged after `step`: what a run killed
/// after its last checkpoint logged, which its resumption logs again (TensorBoard would show
/// both). Files are rewritten atomically; records are kept byte for byte; a file that does not
/// parse as event records is left as it is.
pub fn truncate_after(dir: &Path, step: u64) -> io::Result<()> {
    let Ok(entries) = std::fs::read_dir(dir) else {
        return Ok(());
    };
    for entry in entries {
        let path = entry?.path();
        let is_events = path
            .file_name()
            .is_some_and(|n| n.to_string_lossy().contains("tfevents"));
        if !is_events {
            continue;
        }
        let bytes = std::fs::read(&path)
            .map_err(|e| io::Error::new(e.kind(), format!("reading {}: {e}", path.display())))?;
        let Some(kept) = records_up_to(&bytes, step) else {
            continue;
        };
        if kept.len() != bytes.len() {
            epersist_checkpoint::atomic::write_atomic(&path, &kept).map_err(|e| {
                io::Error::new(e.kind(), format!("rewriting {}: {e}", path.display()))
            })?;
        }
    }
    Ok(())
}

/// The records of a TFRecord event file whose event step is at most `step` (`None` if the bytes
/// are not well-formed records).
fn records_up_to(bytes: &[u8], step: u64) -> Option<Vec<u8>> {
    let mut out = Vec::with_capacity(bytes.len());
    let mut at = 0;
    while at < bytes.len() {
        // u64 length, u32 masked CRC of it, the data, u32 masked CRC of the data.
        let len = u64::from_le_bytes(bytes.get(at..at + 8)?.try_into().ok()?) as usize;
        let end = at.checked_add(12)?.checked_add(len)?.checked_add(4)?;
        let record = bytes.get(at..end)?;
        let data = &record[12..12 + len];
        if event_step(data)? <= step {
            out.extend_from_slice(record);
        }
        at = end;
    }
    Some(out)
}

/// The `step` (field 2) of an `Event` protobuf, 0 when absent.
fn event_step(mut data: &[u8]) -> Option<u64> {
    fn varint(d: &mut &[u8]) -> Option<u64> {
        let mut v = 0u64;
        for shift in (0..64).step_by(7) {
            let (&b, rest) = d.split_first()?;
            *d = rest;
            v |= u64::from(b & 0x7f) << shift;
            if b & 0x80 == 0 {
                return Some(v);
            }
        }
        None
    }
    while !data.is_empty() {
        let key = varint(&mut data)?;
        let value = match key & 7 {
            0 => varint(&mut data)?,
            1 => {
                data = data.get(8..)?;
                0
            }
            2 => {
                let n = varint(&mut data)? as usize;
                data = data.get(n..)?;
                0
            }
            5 => {
                data = data.get(4..)?;
                0
            }
            _ => return None,
        };
        if key >> 3 == 2 && key & 7 == 0 {
            return Some(value);
        }
    }
    Some(0)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn points_logged_after_the_resumed_checkpoint_are_dropped() {
        let dir = std::env::temp_dir().join(format!("epersist-tb-trunc-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        {
            let mut tb = TensorBoard::new(&dir).unwrap();
            for step in 1..=10 {
                tb.scalar("x", step as f64, step * 100);
            }
            tb.flush();
        }
        let steps = |dir: &Path| -> Vec<u64> {
            let mut all = Vec::new();
            for e in std::fs::read_dir(dir).unwrap() {
                let b = std::fs::read(e.unwrap().path()).unwrap();
                let mut at = 0;
                while at < b.len() {
                    let len = u64::from_le_bytes(b[at..at + 8].try_into().unwrap()) as usize;
                    all.push(event_step(&b[at + 12..at + 12 + len]).unwrap());
                    at += 16 + len;
                }
            }
            all
        };
        assert!(steps(&dir).contains(&1000));
        truncate_after(&dir, 500).unwrap();
        let left = steps(&dir);
        assert!(
            left.contains(&500) && left.iter().all(|s| *s <= 500),
            "{left:?}"
        );
        let _ = std::fs::remove_dir_all(&dir);
    }
}
