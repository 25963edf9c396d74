//! `epersist upgrade`: rewrites older checkpoints in the current format.

use std::path::PathBuf;

use anyhow::Context;
use epersist_checkpoint::{Checkpoint, FORMAT_VERSION};
use epersist_config::upgrade::upgrade;

/// Arguments of `epersist upgrade`.
#[derive(Debug, Clone, clap::Args)]
pub struct UpgradeArgs {
    /// Checkpoint files, each rewritten in place, atomically (a current one is left untouched).
    #[arg(required = true)]
    pub files: Vec<PathBuf>,
}

/// Runs `epersist upgrade`.
pub fn run(args: &UpgradeArgs) -> anyhow::Result<()> {
    upgrade_files(&args.files)
}

/// `epersist upgrade FILE…`: rewrites each older checkpoint in the current format, in place and
/// atomically; a file already current is left untouched, a file that cannot be read or
/// converted is refused and left as it was.
pub fn upgrade_files(files: &[PathBuf]) -> anyhow::Result<()> {
    for path in files {
        let ck = Checkpoint::load(path)?;
        let from = ck.meta.format_version;
        if from == FORMAT_VERSION {
            println!(
                "{}: already format version {FORMAT_VERSION}",
                path.display()
            );
            continue;
        }
        let ck = upgrade(ck).with_context(|| format!("{}: cannot convert it", path.display()))?;
        // Through a symbolic link: the file it names is the one converted.
        let target = std::fs::canonicalize(path)
            .with_context(|| format!("{}: cannot resolve it", path.display()))?;
        ck.save(&target)?;
        println!(
            "{}: format version {from} -> {FORMAT_VERSION}",
            path.display()
        );
    }
    Ok(())
}
