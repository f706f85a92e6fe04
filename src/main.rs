//! The `pumpbench` binary. Exit codes: 0 success, 1 error (message on stderr), 2 usage
//! error, 3 `run` completed but data was dropped or the link was lost and resumed, 130
//! `run` interrupted by SIGINT, 143 by SIGTERM or SIGHUP (after finishing the file).
mod cli;

use clap::Parser;
use std::process::ExitCode;

fn main() -> ExitCode {
    let cli = cli::Cli::parse();
    match cli::run(cli) {
        Ok(code) => ExitCode::from(code),
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::from(1)
        }
    }
}
