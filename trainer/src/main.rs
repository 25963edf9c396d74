//! `epersist`: train, evaluate, tune, analyse, export and benchmark the robot's controllers.

use clap::Parser;

fn main() -> std::process::ExitCode {
    // Rust ignores SIGPIPE, which turns a closed pipe (`epersist analyze | head`) into a panic
    // inside `println!`; the default action ends the process quietly, as command-line tools do.
    #[cfg(unix)]
    // SAFETY: setting a signal disposition before any thread starts.
    unsafe {
        libc::signal(libc::SIGPIPE, libc::SIG_DFL);
    }
    let cli = epersist_trainer::cli::Cli::parse();
    match epersist_trainer::cli::run(cli) {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => match e.downcast_ref::<epersist_trainer::cmd::train::Interrupted>() {
            Some(stop) => {
                eprintln!("{stop}");
                std::process::ExitCode::from(stop.exit_status())
            }
            None => {
                eprintln!("error: {e:#}");
                std::process::ExitCode::FAILURE
            }
        },
    }
}
