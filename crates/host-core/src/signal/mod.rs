//! The signal chain: ADC counts → volts → pressures → ΔP → calibrated Q(t)
//! (docs/MODEL.md §"Sensors and calibration", §"Data flow"; paper §"Experimental setup").
//!
//! Sans-IO and synchronous: the service feeds samples and step events in, values come
//! out. Nothing here allocates per sample.
//! - [`sensor`]: transfer functions of the sensors and the ADC.
//! - [`chain`]: [`SensorChain`] (counts → Pa, ΔP = P_a − P_b) and the [`ZeroReading`].
//! - [`calib`]: the streaming [`Calibrator`] Q(t) = ΔP(t)·Q_av / ((1/(kT))∫ΔP dt) and the
//!   RMS helper for the live measured-vs-model comparison.
pub mod calib;
pub mod chain;
pub mod error;

pub use calib::{
    rms_per_cycle, CalibratedSample, Calibrator, CalibratorCounters, CalibratorSettings,
    CycleStats, RmsDiff, Uncalibrated,
};
pub use chain::{
    ChannelLayout, PressureSample, SensorChain, SensorChainSettings, ZeroReading, ZeroSettings,
};
pub use error::SignalError;
