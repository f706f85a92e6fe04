//! Command-line interface: one file per subcommand. Only this module knows clap and anyhow.

pub mod model;
pub mod plot;
pub mod young;

use clap::{Parser, Subcommand};

/// pumpbench: model, drive and record pneumatically actuated peristaltic PDMS micropumps.
#[derive(Debug, Parser)]
#[command(name = "pumpbench", version, about)]
pub struct Cli {
    /// The subcommand.
    #[command(subcommand)]
    pub command: Command,
}

/// Subcommands.
#[derive(Debug, Subcommand)]
pub enum Command {
    /// Run the paper's model for a pump, p0 and f (design-stage predictions).
    Model(Box<model::ModelArgs>),
    /// Fit the static Young modulus from (p, w0) measurements (paper §2).
    Young(young::YoungArgs),
}

/// Runs the parsed command.
pub fn run(cli: Cli) -> anyhow::Result<()> {
    match cli.command {
        Command::Model(a) => model::run(*a),
        Command::Young(a) => young::run(a),
    }
}
