//! The `pumpbench` binary. Exit codes: 0 success, 1 error (message on stderr), 2 usage error.
use clap::Parser;
use std::process::ExitCode;

fn main() -> ExitCode {
    let cli = pumpbench::cli::Cli::parse();
    match pumpbench::cli::run(cli) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::from(1)
        }
    }
}
