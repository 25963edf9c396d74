//! `epersist train`: resolves the configuration (file, `--set`, flags) and runs training.

use std::path::PathBuf;

use epersist_config::train::{self as config, Algo, EnvName};
use epersist_recipe::training;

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
    /// Learner (picks its default settings for `[agent]`; A2C unless given).
    #[arg(long, value_enum)]
    pub algo: Option<Algo>,
    /// Seed (same seed and config → same run).
    #[arg(long, value_parser = clap::value_parser!(u64).range(..=i64::MAX as u64))]
    pub seed: Option<u64>,
    /// Environment-step budget.
    #[arg(long, value_parser = clap::value_parser!(u64).range(1..=10_000_000_000))]
    pub steps: Option<u64>,
    /// Environments stepped in parallel.
    #[arg(long)]
    pub envs: Option<usize>,
    /// Stop when the mean return of the last 20 training episodes reaches this.
    #[arg(long, value_parser = finite)]
    pub target_return: Option<f64>,
    /// Run directory (default: a fresh `runs/<env>-seed<seed>`).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Continue the run in DIR from its `latest` checkpoint (its config.toml, plus any
    /// `--set`/`--steps` given, e.g. a larger budget).
    #[arg(long, value_name = "DIR", conflicts_with_all = ["config", "out", "env", "algo"])]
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
        ("algo", args.algo.map(|a| a.as_str().to_string())),
        ("seed", args.seed.map(|v| v.to_string())),
        ("steps", args.steps.map(|v| v.to_string())),
        ("envs", args.envs.map(|v| v.to_string())),
        (
            "target_return",
            args.target_return.map(|v| format!("{v:?}")),
        ),
    ];
    for (key, value) in flags {
        let Some(value) = value else { continue };
        // One setting, one place: a flag and a `--set` of the same key would silently
        // override each other.
        if args
            .sets
            .iter()
            .any(|s| s.split_once('=').is_some_and(|(k, _)| k.trim() == key))
        {
            anyhow::bail!(
                "`{key}` is given both as --{} and as --set {key}=…: give it once",
                key.replace('_', "-")
            );
        }
        sets.push(format!("{key}={value}"));
    }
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
    match summary.signal {
        // Saved, but not finished: the exit status says so, so `train && export` stops here.
        Some(signal) => Err(Interrupted {
            signal,
            run_dir: summary.run_dir,
        }
        .into()),
        None => Ok(()),
    }
}

/// A run stopped by a signal after saving its state: `epersist` exits with 128 + the signal
/// (130 for Ctrl-C, 143 for SIGTERM), as shells report a process the signal ended.
#[derive(Debug)]
pub struct Interrupted {
    /// The signal's number.
    pub signal: i32,
    /// The run's directory, to resume.
    pub run_dir: std::path::PathBuf,
}

impl Interrupted {
    /// The process's exit status.
    pub fn exit_status(&self) -> u8 {
        u8::try_from(128 + self.signal).unwrap_or(u8::MAX)
    }
}

impl std::fmt::Display for Interrupted {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let name = if self.signal == epersist_agent::callbacks::SIGTERM {
            "SIGTERM"
        } else {
            "Ctrl-C"
        };
        write!(
            f,
            "interrupted by {name}: {dir}/latest.safetensors holds the state at the stop; continue with `epersist train --resume {dir}`",
            dir = self.run_dir.display()
        )
    }
}

impl std::error::Error for Interrupted {}

fn finite(s: &str) -> Result<f64, String> {
    match s.parse::<f64>() {
        Ok(v) if v.is_finite() => Ok(v),
        _ => Err(format!("`{s}` is not a finite number")),
    }
}
