//! The `pumpbench` binary. Exit codes (`cli::usage`): 0 success, 1 a failure during the
//! work (message on stderr), 2 the command line refused before anything was opened, 3
//! `run` completed but incomplete, 130 `run` interrupted by SIGINT or stopped from the
//! live page, 143 by SIGTERM or SIGHUP (after finishing the file).
mod cli;

use std::process::ExitCode;

fn main() -> ExitCode {
    let cli = cli::parse();
    match cli::run(cli) {
        Ok(code) => ExitCode::from(code),
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::from(cli::usage::exit_code_of(&e))
        }
    }
}
