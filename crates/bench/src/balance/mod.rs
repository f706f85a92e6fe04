//! The OHAUS precision balance as the bench has it: its print lines (parser and formatter, the
//! sans-IO [`BalanceReader`]) and the [`SimulatedBalance`] that speaks them. The host's Q_av
//! estimator is in the host core; the async port and the simulated balance's server are in
//! the runtime.
//!
//! SI inside: masses in kg, times in s, flows in m³/s.
pub mod error;
pub mod ohaus;
pub mod sim;
mod unit_serde;

pub use error::BalanceError;
pub use ohaus::{
    format_reading, parse_line, BalanceCounters, BalanceReader, MassUnit, OhausLine,
    OhausParseError, OhausReading, WeighMode,
};
pub use sim::{SimBalanceSettings, SimulatedBalance};

/// Density of water at 20 °C, kg/m³ (docs/MODEL.md §"Sensors and calibration"; the default of the setting).
pub const WATER_DENSITY_20C_KG_M3: f64 = 998.2;
