//! `epersist`: train, evaluate and benchmark the self-balancing robot's controllers.

use clap::Parser;

fn main() -> std::process::ExitCode {
    let cli = epersist_trainer::cli::Cli::parse();
    match epersist_trainer::cli::run(cli) {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            std::process::ExitCode::FAILURE
        }
    }
}
