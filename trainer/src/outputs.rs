//! The files a command writes: a new file is never written over anything, and an output a
//! command may replace is only its own earlier output, checked before the work starts.

/// The refusal of a command that never overwrites its output (`capture`'s log, `sysid`'s robot
/// file, `tune-pid`'s control file): `command` would not write its `what` over the existing
/// `out`.
pub fn exists_error(out: &std::path::Path, command: &str, what: &str) -> anyhow::Error {
    anyhow::anyhow!(
        "{} exists; {command} does not overwrite a {what}: remove it or pick another --out",
        out.display()
    )
}

/// Refuses an `--out` that cannot become a new file, before a command's work: anything already
/// there (a dangling link too: writing would follow it) or a path naming a directory
/// (`runs/new/`), each of which the final write would refuse only after the work.
pub fn check_new_file(out: &std::path::Path, command: &str, what: &str) -> anyhow::Result<()> {
    check_name(out, command)?;
    if out.symlink_metadata().is_ok() {
        return Err(exists_error(out, command, what));
    }
    if ends_in_separator(out) {
        return Err(names_directory(out, command, what));
    }
    Ok(())
}

/// Refuses an `--out` whose file name no filesystem takes (over 255 bytes), which the final
/// write would refuse only after the work.
fn check_name(out: &std::path::Path, command: &str) -> anyhow::Result<()> {
    use epersist_checkpoint::atomic::MAX_NAME;
    let n = out.file_name().map_or(0, |n| n.len());
    if n > MAX_NAME {
        anyhow::bail!(
            "{} {}: its file name is {n} bytes, longer than the {MAX_NAME} a file name may have: pick a shorter one",
            flag(command),
            out.display()
        );
    }
    Ok(())
}

/// The option naming the output in `command` (`eval --csv` → `--csv`), `--out` by default, so
/// a refusal names the flag the user gave.
pub fn flag(command: &str) -> &str {
    command
        .split_whitespace()
        .find(|w| w.starts_with("--"))
        .unwrap_or("--out")
}

/// Whether `out` is written as a directory (`runs/new/`), existing or not.
fn ends_in_separator(out: &std::path::Path) -> bool {
    let text = out.as_os_str().to_string_lossy();
    text.ends_with(std::path::MAIN_SEPARATOR) || text.ends_with('/')
}

/// The refusal of an `--out` naming a directory where a file is written.
fn names_directory(out: &std::path::Path, command: &str, what: &str) -> anyhow::Error {
    anyhow::anyhow!(
        "{} {} names a directory; {command} writes a {what}: give its file name",
        flag(command),
        out.display()
    )
}

/// Refuses an `--out` that holds a file `command` did not write, so that re-running a command
/// replaces its own earlier output but never anything else (a checkpoint, a run's summary).
/// `ours` judges the file's first line. Called before the command's work, and again by
/// [`write_own_output`] just before the write. Returns the file to write: `out`, or for a
/// symbolic link the file it names (replaced as `upgrade` replaces one, the link kept).
pub fn check_replaceable(
    out: &std::path::Path,
    command: &str,
    what: &str,
    ours: impl Fn(&str) -> bool,
) -> anyhow::Result<std::path::PathBuf> {
    use std::io::Read;
    // Before any lookup: `x.rs/` on an existing file would fail as "Not a directory".
    if ends_in_separator(out) {
        return Err(names_directory(out, command, what));
    }
    check_name(out, command)?;
    let link = out
        .symlink_metadata()
        .is_ok_and(|m| m.file_type().is_symlink());
    let meta = match std::fs::metadata(out) {
        Ok(m) => m,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound && link => anyhow::bail!(
            "{f} {} is a symbolic link to nothing: {command} would replace the link, not write where it points; remove it or pick another {f}",
            out.display(),
            f = flag(command),
        ),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(out.to_path_buf()),
        Err(e) => anyhow::bail!("{} {}: {e}", flag(command), out.display()),
    };
    if meta.is_dir() {
        return Err(names_directory(out, command, what));
    }
    // A device or a pipe (`/dev/stdout`, a FIFO) would block the read below, or be replaced.
    if !meta.is_file() {
        anyhow::bail!(
            "{} {} is not a regular file: {command} writes a {what} file",
            flag(command),
            out.display()
        );
    }
    let target = if link {
        std::fs::canonicalize(out)
            .map_err(|e| anyhow::anyhow!("{} {}: {e}", flag(command), out.display()))?
    } else {
        out.to_path_buf()
    };
    let mut head = Vec::with_capacity(512);
    std::fs::File::open(&target)
        .and_then(|f| f.take(4096).read_to_end(&mut head))
        .map_err(|e| anyhow::anyhow!("{} {}: {e}", flag(command), out.display()))?;
    let first = String::from_utf8_lossy(&head);
    // A spreadsheet that saved a table may have put a byte-order mark before it.
    let first = first
        .trim_start_matches('\u{feff}')
        .lines()
        .next()
        .unwrap_or("");
    if !ours(first) {
        anyhow::bail!(
            "{} exists and is not a {what} written by {command}, which replaces only its own earlier output: remove it or pick another {}",
            out.display(),
            flag(command)
        );
    }
    Ok(target)
}

/// [`write_output`] for a command that replaces only its own earlier output
/// ([`check_replaceable`], checked again here in case the file changed while the command worked).
pub fn write_own_output(
    out: &std::path::Path,
    bytes: &[u8],
    command: &str,
    what: &str,
    ours: impl Fn(&str) -> bool,
) -> anyhow::Result<()> {
    let target = check_replaceable(out, command, what, ours)?;
    write_output(&target, bytes)
}

/// Writes an output file atomically, creating its directory first; errors name the path.
pub fn write_output(path: &std::path::Path, bytes: &[u8]) -> anyhow::Result<()> {
    use anyhow::Context;
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir)
            .with_context(|| format!("cannot create directory {}", dir.display()))?;
    }
    epersist_checkpoint::atomic::write_atomic(path, bytes)
        .with_context(|| format!("writing {}", path.display()))
}

/// Proves the directory `out` goes into writable (creating it if needed) before a command's
/// work, so a bad `--out` is refused first rather than after the work is done.
pub fn ensure_out_dir(out: &std::path::Path, command: &str) -> anyhow::Result<()> {
    use anyhow::Context;
    let dir = match out.parent() {
        Some(d) if !d.as_os_str().is_empty() => d,
        _ => std::path::Path::new("."),
    };
    epersist_checkpoint::atomic::ensure_writable_dir(dir)
        .with_context(|| format!("{}: {} cannot be written", flag(command), dir.display()))
}

/// The error of writing such an output: [`exists_error`] if the file appeared while the command
/// worked (checked before the work too, so this is a race), else the write's own error.
pub fn no_clobber_error(
    out: &std::path::Path,
    e: std::io::Error,
    command: &str,
    what: &str,
) -> anyhow::Error {
    if e.kind() == std::io::ErrorKind::AlreadyExists {
        exists_error(out, command, what)
    } else {
        anyhow::Error::new(e).context(format!("writing {}", out.display()))
    }
}
