//! Command-line definition and dispatch.

use clap::{Parser, Subcommand};

use std::path::PathBuf;

use crate::config::{self, EnvName};
use crate::{bench, train};

/// The Epersist command line.
#[derive(Debug, Parser)]
#[command(
    name = "epersist",
    version,
    about = "Train, evaluate and ship a self-balancing robot's controller"
)]
pub struct Cli {
    /// What to do.
    #[command(subcommand)]
    pub command: Command,
}

/// The subcommands.
#[derive(Debug, Subcommand)]
pub enum Command {
    /// Train an A2C policy (defaults: the paper robot; see `--env`).
    Train(TrainArgs),
    /// Evaluate controllers on the same fresh, seeded episodes.
    Eval(crate::evaluate::EvalArgs),
    /// Export a checkpoint as fixed-point Rust source for the firmware.
    Export(crate::export_cmd::ExportArgs),
    /// Rewrite older checkpoints in the current format (in place, atomically).
    Upgrade {
        /// Checkpoint files.
        #[arg(required = true)]
        files: Vec<PathBuf>,
    },
    /// The paper's model analysis (eq. 3–4), our wheeled model, closed-loop poles and responses.
    Analyze(crate::analyze::AnalyzeArgs),
    /// Tune the shipped PID cascade's gains in simulation; writes a control file.
    TunePid(crate::tune::TuneArgs),
    /// Measure throughput.
    Bench {
        /// What to measure.
        #[command(subcommand)]
        what: BenchCommand,
    },
}

/// What `epersist bench` measures.
#[derive(Debug, Subcommand)]
pub enum BenchCommand {
    /// Environment step throughput of a VecEnv with random actions; last line `steps_per_s=<n>`.
    Env(BenchEnvArgs),
}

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

/// Arguments of `epersist bench env`.
#[derive(Debug, Clone, clap::Args)]
pub struct BenchEnvArgs {
    /// Environment to step.
    #[arg(long, value_enum, default_value_t = EnvName::Twsbr)]
    pub env: EnvName,
    /// Number of environments in the VecEnv.
    #[arg(long, default_value_t = 8, value_parser = clap::value_parser!(u32).range(1..=65536))]
    pub envs: u32,
    /// Seconds to measure for (after a short warm-up).
    #[arg(long, default_value_t = 3.0, value_parser = parse_seconds)]
    pub seconds: f64,
    /// Rayon threads (default: all cores).
    #[arg(long)]
    pub threads: Option<usize>,
    /// Steps per fork-join: 1 measures `VecEnv::step`; more measures `VecEnv::par_chunks`, the
    /// path rollouts take (each chunk runs this many steps per parallel section).
    #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u32).range(1..=4096))]
    pub steps_per_join: u32,
}

fn parse_seconds(s: &str) -> Result<f64, String> {
    let v: f64 = s
        .parse()
        .map_err(|_| format!("`{s}` is not a number of seconds"))?;
    if v.is_finite() && v > 0.0 && v <= 3600.0 {
        Ok(v)
    } else {
        Err(format!("`{s}` must be in (0, 3600] seconds"))
    }
}

/// Runs one parsed command line.
pub fn run(cli: Cli) -> anyhow::Result<()> {
    match cli.command {
        Command::Train(args) => {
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
            let opts = train::RunOptions {
                out,
                quiet: args.quiet,
                resume: args.resume.is_some(),
            };
            let summary = train::train(&cfg, &opts)?;
            train::print_summary(&summary);
            Ok(())
        }
        Command::Eval(args) => crate::evaluate::eval(&args).map(|_| ()),
        Command::Upgrade { files } => crate::checkpoint::upgrade_files(&files),
        Command::Export(args) => crate::export_cmd::export(&args).map(|_| ()),
        Command::Analyze(args) => crate::analyze::analyze(&args).map(|_| ()),
        Command::TunePid(args) => crate::tune::tune(&args).map(|_| ()),
        Command::Bench {
            what: BenchCommand::Env(args),
        } => bench::env(&args),
    }
}
