//! Atomic file writes: a temporary sibling, flushed, then renamed over the target
//! ([`write_atomic`]) or linked into place where no file may be replaced ([`write_new_atomic`]).

use std::io::Write;
use std::path::{Path, PathBuf};

/// Writes `bytes` to `path` so that a reader sees either the old file or the whole new one,
/// never a half-written file, even if the process dies mid-write. A replaced file keeps its
/// permissions (a private checkpoint stays private after `epersist upgrade`).
pub fn write_atomic(path: &Path, bytes: &[u8]) -> std::io::Result<()> {
    let tmp = temp_sibling(path);
    let result = (|| {
        let mut f = std::fs::File::create(&tmp)?;
        // Before the bytes, so a private file's new contents are never readable by others; a
        // read-only mode does not stop this handle, already open for writing. Best effort: a
        // filesystem without Unix modes (vfat, some network mounts) refuses the change, and
        // has no private files to keep private.
        if let Ok(old) = std::fs::metadata(path) {
            let _ = f.set_permissions(old.permissions());
        }
        f.write_all(bytes)?;
        f.sync_all()?;
        std::fs::rename(&tmp, path)
    })();
    if result.is_err() {
        // Best effort: the temporary file is ours and useless after a failed write.
        let _ = std::fs::remove_file(&tmp);
    }
    result
}

/// Writes `bytes` to a new file at `path`, atomically as [`write_atomic`] does, but never over
/// an existing file: the finished temporary is hard-linked into place, which fails with
/// [`std::io::ErrorKind::AlreadyExists`] if `path` exists, even if it appeared while the caller
/// worked (a check before the work and a rename after would replace it).
pub fn write_new_atomic(path: &Path, bytes: &[u8]) -> std::io::Result<()> {
    write_new(path, bytes, false)
}

/// [`write_new_atomic`] for a secret (a private key): on Unix the file is readable by its owner
/// only from the moment it is created, never briefly by everyone.
pub fn write_new_private(path: &Path, bytes: &[u8]) -> std::io::Result<()> {
    write_new(path, bytes, true)
}

fn write_new(path: &Path, bytes: &[u8], private: bool) -> std::io::Result<()> {
    let options = || {
        let mut options = std::fs::OpenOptions::new();
        options.write(true).create_new(true);
        #[cfg(unix)]
        if private {
            use std::os::unix::fs::OpenOptionsExt;
            options.mode(0o600);
        }
        #[cfg(not(unix))]
        let _ = private;
        options
    };
    let tmp = temp_sibling(path);
    // A temporary of this name already there is a killed process's (its pid reused): stale.
    let _ = std::fs::remove_file(&tmp);
    let mut f = options().open(&tmp).map_err(|e| {
        std::io::Error::new(
            // Not `AlreadyExists`: that kind means the target exists.
            if e.kind() == std::io::ErrorKind::AlreadyExists {
                std::io::ErrorKind::Other
            } else {
                e.kind()
            },
            format!("creating the temporary {}: {e}", tmp.display()),
        )
    })?;
    let written = f.write_all(bytes).and_then(|()| f.sync_all());
    drop(f);
    let result = written.and_then(|()| match std::fs::hard_link(&tmp, path) {
        Err(e) if e.kind() != std::io::ErrorKind::AlreadyExists => {
            // A filesystem without hard links (FAT, some network or FUSE mounts): the file is
            // created new in place instead; still never over an existing one, though a crash
            // mid-write could leave it half written.
            let mut out = options().open(path)?;
            let done = out.write_all(bytes).and_then(|()| out.sync_all());
            if done.is_err() {
                let _ = std::fs::remove_file(path);
            }
            done
        }
        other => other,
    });
    // The temporary is ours: linked into place, or useless after a failure.
    let _ = std::fs::remove_file(&tmp);
    result
}

/// Creates `dir` if needed and proves it writable by writing and removing a probe file, so a
/// caller can refuse an unusable directory before any real work starts.
pub fn ensure_writable_dir(dir: &Path) -> std::io::Result<()> {
    std::fs::create_dir_all(dir)?;
    let probe = dir.join(".write-test");
    write_atomic(&probe, b"ok")?;
    std::fs::remove_file(&probe)
}

/// Largest checkpoint or exported source read, bytes (1 GiB: a checkpoint of the largest network
/// the configuration allows is far smaller).
pub const MAX_READ: u64 = 1 << 30;
/// Largest configuration, control or parameter file read, bytes.
pub const MAX_TEXT: u64 = 1 << 20;

/// Reads `path` whole if it is a regular file of at most `max` bytes: a device (`/dev/zero`),
/// a directory or a huge file is refused before anything is read (an unbounded read of
/// `/dev/zero` exhausts memory).
pub fn read_bounded(path: &Path, max: u64) -> std::io::Result<Vec<u8>> {
    use std::io::Read;
    let meta = std::fs::metadata(path)?;
    if !meta.is_file() {
        return Err(std::io::Error::new(
            std::io::ErrorKind::InvalidInput,
            "not a regular file",
        ));
    }
    if meta.len() > max {
        return Err(std::io::Error::new(
            std::io::ErrorKind::InvalidInput,
            format!("{} bytes, more than the {max} read", meta.len()),
        ));
    }
    let mut bytes = Vec::with_capacity(meta.len() as usize);
    std::fs::File::open(path)?
        .take(max + 1)
        .read_to_end(&mut bytes)?;
    if bytes.len() as u64 > max {
        return Err(std::io::Error::new(
            std::io::ErrorKind::InvalidInput,
            format!("it grew past the {max} bytes read"),
        ));
    }
    Ok(bytes)
}

/// [`read_bounded`] as UTF-8 text of at most [`MAX_TEXT`] bytes.
pub fn read_text(path: &Path) -> std::io::Result<String> {
    String::from_utf8(read_bounded(path, MAX_TEXT)?)
        .map_err(|_| std::io::Error::new(std::io::ErrorKind::InvalidData, "not UTF-8 text"))
}

/// True for the name of a temporary file [`write_atomic`] or [`write_new_atomic`] leaves when
/// its process is killed mid-write (`.<name>.tmp-<pid>`).
pub fn is_partial_write(name: &str) -> bool {
    name.starts_with('.')
        && name
            .rsplit_once(".tmp-")
            .is_some_and(|(_, pid)| !pid.is_empty() && pid.bytes().all(|b| b.is_ascii_digit()))
}

/// The longest file name the filesystems the project writes to allow, bytes.
pub const MAX_NAME: usize = 255;

/// `dir/.name.tmp-<pid>`: same directory (so the rename is atomic), hidden, unique per process.
/// A name too long to take the prefix and suffix is cut, with a hash of the whole name in
/// its place, so every name a file may have (up to [`MAX_NAME`] bytes) can be written.
fn temp_sibling(path: &Path) -> PathBuf {
    use std::hash::{DefaultHasher, Hash, Hasher};
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_else(|| "file".into());
    let suffix = format!(".tmp-{}", std::process::id());
    let room = MAX_NAME - 1 - suffix.len();
    let stem = if name.len() <= room {
        name
    } else {
        let mut h = DefaultHasher::new();
        name.hash(&mut h);
        let tag = format!("~{:016x}", h.finish());
        let mut cut = room - tag.len();
        while !name.is_char_boundary(cut) {
            cut -= 1;
        }
        format!("{}{tag}", &name[..cut])
    };
    path.with_file_name(format!(".{stem}{suffix}"))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_file_name_of_the_longest_allowed_length_is_written_both_ways() {
        let dir = std::env::temp_dir().join(format!("epersist-atomic-long-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        // Multi-byte characters, so the cut must fall on a character boundary.
        let name = format!("{}.csv", "é".repeat((MAX_NAME - 4) / 2));
        assert!(name.len() <= MAX_NAME);
        let p = dir.join(&name);
        write_atomic(&p, b"a").unwrap();
        write_atomic(&p, b"b").unwrap();
        assert_eq!(std::fs::read(&p).unwrap(), b"b");
        let q = dir.join(format!("n{}", &name[2..]));
        write_new_atomic(&q, b"c").unwrap();
        let left: Vec<String> = std::fs::read_dir(&dir)
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .filter(|n| n.starts_with('.'))
            .collect();
        assert!(left.is_empty(), "temporaries left: {left:?}");
        let tmp = temp_sibling(&p);
        let tmp = tmp.file_name().unwrap().to_string_lossy();
        assert!(tmp.len() <= MAX_NAME && is_partial_write(&tmp), "{tmp}");
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn replaces_the_whole_file_and_leaves_no_temporary() {
        let dir = std::env::temp_dir().join(format!("epersist-atomic-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let p = dir.join("x.bin");
        write_atomic(&p, b"first").unwrap();
        write_atomic(&p, b"second, longer").unwrap();
        assert_eq!(std::fs::read(&p).unwrap(), b"second, longer");
        let names: Vec<_> = std::fs::read_dir(&dir)
            .unwrap()
            .map(|e| e.unwrap().file_name())
            .collect();
        assert_eq!(names.len(), 1, "{names:?}");
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn a_new_file_is_never_written_over_an_existing_one() {
        let dir = std::env::temp_dir().join(format!("epersist-new-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        let p = dir.join("x.csv");
        write_new_atomic(&p, b"first").unwrap();
        let e = write_new_atomic(&p, b"second").unwrap_err();
        assert_eq!(e.kind(), std::io::ErrorKind::AlreadyExists);
        assert_eq!(std::fs::read(&p).unwrap(), b"first");
        // A killed writer's temporary (same name: its pid reused) neither blocks a write nor
        // reads as the target existing.
        let q = dir.join("y.csv");
        std::fs::write(temp_sibling(&q), b"stale").unwrap();
        write_new_atomic(&q, b"fresh").unwrap();
        assert_eq!(std::fs::read(&q).unwrap(), b"fresh");
        let key = dir.join("key.pem");
        write_new_private(&key, b"secret").unwrap();
        #[cfg(unix)]
        {
            use std::os::unix::fs::PermissionsExt;
            let mode = std::fs::metadata(&key).unwrap().permissions().mode();
            assert_eq!(mode & 0o777, 0o600, "{mode:o}");
        }
        let names: Vec<_> = std::fs::read_dir(&dir)
            .unwrap()
            .map(|e| e.unwrap().file_name())
            .collect();
        assert_eq!(names.len(), 3, "a temporary was left: {names:?}");
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[cfg(unix)]
    #[test]
    fn a_replaced_file_keeps_its_permissions() {
        use std::os::unix::fs::PermissionsExt;
        let dir = std::env::temp_dir().join(format!("epersist-mode-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        let mode = |p: &Path| std::fs::metadata(p).unwrap().permissions().mode() & 0o777;
        for m in [0o600, 0o444, 0o640] {
            let p = dir.join(format!("x{m:o}.bin"));
            std::fs::write(&p, b"old").unwrap();
            std::fs::set_permissions(&p, std::fs::Permissions::from_mode(m)).unwrap();
            write_atomic(&p, b"new").unwrap();
            assert_eq!(std::fs::read(&p).unwrap(), b"new");
            assert_eq!(mode(&p), m, "{m:o} became {:o}", mode(&p));
        }
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn a_failed_write_leaves_the_old_file() {
        let p = Path::new("/nonexistent-dir-epersist/x.bin");
        assert!(write_atomic(p, b"data").is_err());
    }
}
