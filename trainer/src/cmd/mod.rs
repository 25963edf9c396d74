//! One file per `epersist` command, each with its own arguments.

pub mod analyze;
pub mod bench;
pub mod capture;
pub mod compare;
pub mod eval;
pub mod export;
pub mod sysid;
pub mod train;
pub mod tune_pid;
pub mod upgrade;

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
    if out.symlink_metadata().is_ok() {
        return Err(exists_error(out, command, what));
    }
    let text = out.as_os_str().to_string_lossy();
    if text.ends_with(std::path::MAIN_SEPARATOR) || text.ends_with('/') {
        anyhow::bail!(
            "--out {} names a directory; {command} writes a {what}: give its file name",
            out.display()
        );
    }
    Ok(())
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
pub fn ensure_out_dir(out: &std::path::Path) -> anyhow::Result<()> {
    use anyhow::Context;
    let dir = match out.parent() {
        Some(d) if !d.as_os_str().is_empty() => d,
        _ => std::path::Path::new("."),
    };
    epersist_checkpoint::atomic::ensure_writable_dir(dir)
        .with_context(|| format!("--out: {} cannot be written", dir.display()))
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
