//! The OHAUS precision balance over RS-232 (docs/MODEL.md §"Sensors and calibration", paper
//! §"Experimental setup": the outlet reservoir stands on an OHAUS EX224) and Q_av from
//! its readings.
//!
//! - [`ohaus`]: print-line parser and formatter, and the sans-IO [`BalanceReader`]
//!   (bytes in → readings out, with counters). Depends on `std` only (the fuzz target
//!   includes it by path).
//! - [`port`]: [`BalancePort`], the async shell over any `AsyncRead + AsyncWrite` (the
//!   serial port itself is opened by `crate::link::serial`, at 9600 Bd by default).
//! - [`sim`]: [`SimulatedBalance`], fed with volume increments, speaking `IP` / `CP`.
//! - [`qav`]: [`QavEstimator`], the least-squares slope of mass vs time ÷ ρ_water.
//!
//! SI inside: masses in kg, times in s, flows in m³/s.
pub mod error;
pub mod ohaus;
pub mod port;
pub mod qav;
pub mod sim;
mod unit_serde;

pub use error::BalanceError;
pub use ohaus::{
    format_reading, parse_line, BalanceCounters, BalanceReader, MassUnit, OhausLine,
    OhausParseError, OhausReading, WeighMode,
};
pub use port::{BalanceCommand, BalancePort, TimedReading, DEFAULT_BAUD_RATE};
pub use qav::{QavEstimate, QavEstimator, QavSettings, WATER_DENSITY_20C_KG_M3};
pub use sim::{serve_simulated_balance, SimBalanceSettings, SimulatedBalance};
