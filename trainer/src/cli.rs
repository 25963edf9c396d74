//! Command-line definition and dispatch: each command's arguments and work live in its own
//! file under `cmd/`.

use clap::{Parser, Subcommand};

use crate::cmd;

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
    /// Train a policy with A2C or PPO (defaults: the paper robot; see `--env`, `--algo`).
    Train(cmd::train::TrainArgs),
    /// Evaluate controllers on the same fresh, seeded episodes.
    Eval(cmd::eval::EvalArgs),
    /// Whether one evaluation's controllers are better or worse than another's, beyond chance.
    Compare(cmd::compare::CompareArgs),
    /// Each controller's motor chatter against its push recovery (from `eval --episodes-csv`).
    Tradeoff(cmd::tradeoff::TradeoffArgs),
    /// Export a checkpoint as fixed-point Rust source for the firmware.
    Export(cmd::export::ExportArgs),
    /// Rewrite older checkpoints in the current format (in place, atomically).
    Upgrade(cmd::upgrade::UpgradeArgs),
    /// The paper's model analysis (eq. 3–4), our wheeled model, closed-loop poles and responses.
    Analyze(cmd::analyze::AnalyzeArgs),
    /// Tune the shipped PID cascade's gains in simulation; writes a control file.
    TunePid(cmd::tune_pid::TuneArgs),
    /// Record the robot (or `--sim` the simulated one) with excitation, for `sysid`.
    Capture(cmd::capture::CaptureArgs),
    /// Fit the simulated robot to a captured log (`capture`); writes a robot file.
    Sysid(cmd::sysid::SysidArgs),
    /// Measure throughput.
    Bench {
        /// What to measure.
        #[command(subcommand)]
        what: cmd::bench::BenchCommand,
    },
}

/// Runs one parsed command line.
pub fn run(cli: Cli) -> anyhow::Result<()> {
    match cli.command {
        Command::Train(args) => cmd::train::run(&args),
        Command::Eval(args) => match &args.replay {
            Some(log) => cmd::eval::replay(&args, log).map(|_| ()),
            None => cmd::eval::eval(&args).map(|_| ()),
        },
        Command::Compare(args) => cmd::compare::compare(&args).map(|_| ()),
        Command::Tradeoff(args) => cmd::tradeoff::tradeoff(&args).map(|_| ()),
        Command::Export(args) => cmd::export::export(&args).map(|_| ()),
        Command::Upgrade(args) => cmd::upgrade::run(&args),
        Command::Analyze(args) => cmd::analyze::analyze(&args).map(|_| ()),
        Command::TunePid(args) => cmd::tune_pid::tune(&args).map(|_| ()),
        Command::Capture(args) => cmd::capture::run(&args).map(|_| ()),
        Command::Sysid(args) => cmd::sysid::sysid(&args).map(|_| ()),
        Command::Bench {
            what: cmd::bench::BenchCommand::Env(args),
        } => cmd::bench::env(&args),
    }
}
