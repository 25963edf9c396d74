//! `epersist upgrade`: rewrites older checkpoints in the current format.

use std::path::PathBuf;

/// Arguments of `epersist upgrade`.
#[derive(Debug, Clone, clap::Args)]
pub struct UpgradeArgs {
    /// Checkpoint files, each rewritten in place, atomically (a current one is left untouched).
    #[arg(required = true)]
    pub files: Vec<PathBuf>,
}

/// Runs `epersist upgrade`.
pub fn run(args: &UpgradeArgs) -> anyhow::Result<()> {
    crate::checkpoint::upgrade_files(&args.files)
}
