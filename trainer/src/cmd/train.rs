//! `epersist train`: resolves the configuration (file, `--set`, flags) and runs training.

use std::path::PathBuf;

use crate::config::{self, EnvName};
use crate::training;

/// Arguments of `epersist train`.
#[derive(Debug, Clone, clap::Args)]
pub struct TrainArgs {
    /// TOML config file (see `configs/`); keys not given keep their defaults.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Override one config key, e.g. `--set agent.learning_rate=3e-4` (repeatable).
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub sets: Vec<String>,
    /// Environment (picks its default settings).
    #[arg(long, value_enum)]
    pub env: Option<EnvName>,
    /// Seed (same seed and config → same run).
    #[arg(long)]
    pub seed: Option<u64>,
    /// Environment-step budget.
    #[arg(long)]
    pub steps: Option<u64>,
    /// Environments stepped in parallel.
    #[arg(long)]
    pub envs: Option<usize>,
    /// Stop when the mean return of the last 20 training episodes reaches this.
    #[arg(long)]
    pub target_return: Option<f64>,
    /// Run directory (default: a fresh `runs/<env>-seed<seed>`).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Continue the run in DIR from its `latest` checkpoint (its config.toml, plus any
    /// `--set`/`--steps` given, e.g. a larger budget).
    #[arg(long, value_name = "DIR", conflicts_with_all = ["config", "out", "env"])]
    pub resume: Option<PathBuf>,
    /// No progress bar.
    #[arg(long)]
    pub quiet: bool,
}

/// The environment `train` uses when neither `--env` nor the config names one.
pub const DEFAULT_ENV: EnvName = EnvName::Twsbr;

/// Runs `epersist train`.
pub fn run(args: &TrainArgs) -> anyhow::Result<()> {
    let mut sets = args.sets.clone();
    let flags = [
        ("seed", args.seed.map(|v| v.to_string())),
        ("steps", args.steps.map(|v| v.to_string())),
        ("envs", args.envs.map(|v| v.to_string())),
        (
            "target_return",
            args.target_return.map(|v| format!("{v:?}")),
        ),
    ];
    sets.extend(
        flags
            .into_iter()
            .filter_map(|(k, v)| v.map(|v| format!("{k}={v}"))),
    );
    let (file, out) = match &args.resume {
        Some(dir) => (Some(dir.join("config.toml")), Some(dir.clone())),
        None => (args.config.clone(), args.out.clone()),
    };
    let cfg = config::resolve(file.as_deref(), &sets, args.env, DEFAULT_ENV)?;
    let opts = training::RunOptions {
        out,
        quiet: args.quiet,
        resume: args.resume.is_some(),
    };
    let summary = training::train(&cfg, &opts)?;
    training::print_summary(&summary);
    Ok(())
}
