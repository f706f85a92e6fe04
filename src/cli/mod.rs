//! Command-line interface: one file per subcommand. Only this module knows clap and anyhow.

/// `println!` that returns an error instead of panicking when standard output cannot be
/// written (a full disk, `> /dev/full`, a closed pipe).
macro_rules! outln {
    ($($arg:tt)*) => {{
        use std::io::Write as _;
        writeln!(std::io::stdout().lock(), $($arg)*)
            .map_err(|e| anyhow::anyhow!("writing to standard output: {e}"))?;
    }};
}

/// `print!` that returns an error instead of panicking (see `outln!`).
#[allow(unused_macros)]
macro_rules! out {
    ($($arg:tt)*) => {{
        use std::io::Write as _;
        let mut o = std::io::stdout().lock();
        write!(o, $($arg)*)
            .and_then(|()| o.flush())
            .map_err(|e| anyhow::anyhow!("writing to standard output: {e}"))?;
    }};
}

pub mod completions;
pub mod conformance;
pub mod export;
pub mod fit;
pub mod import;
pub mod live;
pub mod model;
pub mod paths;
pub mod plot;
pub mod plot_cmd;
pub mod ports;
pub mod progress;
pub mod replay;
pub mod run;
pub mod run_long;
pub mod sim_unit;
pub mod status;
pub mod usage;
pub mod young;

use clap::{Parser, Subcommand};

/// pumpbench: model, drive and record pneumatically actuated peristaltic PDMS micropumps.
#[derive(Debug, Parser)]
#[command(name = "pumpbench", version, about)]
pub struct Cli {
    /// More diagnostics on stderr (-v: debug, -vv: trace); `RUST_LOG` overrides.
    #[arg(short, long, action = clap::ArgAction::Count, global = true, help_heading = HEADING_OUTPUT)]
    pub verbose: u8,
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
    /// Drive a unit (real or --sim), acquire, calibrate, run the model live, record MCAP.
    Run(Box<run::RunArgs>),
    /// Re-run the signal chain and the model over a recording.
    Replay(replay::ReplayArgs),
    /// Fit model parameters (E, η, hydraulic resistances, throttle area) to a recording.
    Fit(fit::FitArgs),
    /// Export recorded topics at full rate (CSV).
    Export(export::ExportArgs),
    /// Turn an oscilloscope capture (Tektronix CSV or plain CSV) into a recording.
    Import(Box<import::ImportArgs>),
    /// Draw the measured cycle against the model's, Q_av against f and p0 (--qav), or Q_av per cycle against run time (--trend).
    Plot(plot_cmd::PlotArgs),
    /// Serve the simulated control unit on a pseudo-terminal or a CAN interface.
    SimUnit(sim_unit::SimUnitArgs),
    /// Check a control unit against the protocol spec (firmware-protocol/README.md).
    Conformance(conformance::ConformanceArgs),
    /// List serial ports (for --serial PORT[@BAUD] or --can slcan:PORT[@BAUD]).
    Ports(ports::PortsArgs),
    /// Print a shell completion script (bash, zsh, fish, elvish, powershell).
    Completions(completions::CompletionsArgs),
    /// Print the man page (roff), or write one per command into a folder (--output DIR).
    Man(completions::ManArgs),
}

/// The heading of the output flags (`--json`, `--quiet`, `-v`, …) in every command's help.
pub const HEADING_OUTPUT: &str = "Output";

/// The command line as clap sees it: the derived [`Cli`] with the help of the flags that
/// `run` shares with `model` adjusted to `run` (their heading, and no mention of `--sweep`).
pub fn command() -> clap::Command {
    use clap::CommandFactory;
    Cli::command().mut_subcommand("run", run::adjust_help)
}

/// Parses the process's arguments (clap's refusals exit with code 2).
pub fn parse() -> Cli {
    use clap::FromArgMatches;
    let matches = command().get_matches();
    Cli::from_arg_matches(&matches).unwrap_or_else(|e| e.exit())
}

/// Installs the diagnostics subscriber: warnings by default, `-v` debug, `-vv` trace;
/// `RUST_LOG` (e.g. `RUST_LOG=pumpbench=debug`) overrides. The run's own log lines reach
/// the terminal through its status line, so only what goes beyond them is shown here.
pub fn init_tracing(verbose: u8) {
    use tracing_subscriber::EnvFilter;
    let default = match verbose {
        0 => "off",
        1 => "pumpbench=debug",
        _ => "pumpbench=trace",
    };
    let filter = EnvFilter::try_from_default_env().unwrap_or_else(|_| EnvFilter::new(default));
    let _ = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .with_target(false)
        .try_init();
}

/// Runs the parsed command; returns the process exit code.
pub fn run(cli: Cli) -> anyhow::Result<u8> {
    init_tracing(cli.verbose);
    match cli.command {
        Command::Model(a) => model::run(*a).map(|()| 0),
        Command::Young(a) => young::run(a).map(|()| 0),
        Command::Run(a) => run::run(*a),
        Command::Replay(a) => replay::run(a),
        Command::Fit(a) => fit::run(a),
        Command::Export(a) => export::run(a),
        Command::Import(a) => import::run(*a),
        Command::Plot(a) => plot_cmd::run(a),
        Command::SimUnit(a) => sim_unit::run(a).map(|()| 0),
        Command::Conformance(a) => conformance::run(a),
        Command::Ports(a) => ports::run(a).map(|()| 0),
        Command::Completions(a) => completions::completions(&a).map(|()| 0),
        Command::Man(a) => completions::man(&a).map(|()| 0),
    }
}
