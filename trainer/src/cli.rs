//! Command-line definition and dispatch.

use clap::{Parser, Subcommand, ValueEnum};

use crate::bench;

/// The Epersist command line.
#[derive(Debug, Parser)]
#[command(name = "epersist", version, about = "Train, evaluate and ship a self-balancing robot's controller")]
pub struct Cli {
    /// What to do.
    #[command(subcommand)]
    pub command: Command,
}

/// The subcommands.
#[derive(Debug, Subcommand)]
pub enum Command {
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

/// The environments the command line knows.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum EnvName {
    /// Gymnasium's CartPole-v1.
    Cartpole,
}

/// Arguments of `epersist bench env`.
#[derive(Debug, Clone, clap::Args)]
pub struct BenchEnvArgs {
    /// Environment to step.
    #[arg(long, value_enum, default_value_t = EnvName::Cartpole)]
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
}

fn parse_seconds(s: &str) -> Result<f64, String> {
    let v: f64 = s.parse().map_err(|_| format!("`{s}` is not a number of seconds"))?;
    if v.is_finite() && v > 0.0 && v <= 3600.0 {
        Ok(v)
    } else {
        Err(format!("`{s}` must be in (0, 3600] seconds"))
    }
}

/// Runs one parsed command line.
pub fn run(cli: Cli) -> anyhow::Result<()> {
    match cli.command {
        Command::Bench {
            what: BenchCommand::Env(args),
        } => bench::env(&args),
    }
}
