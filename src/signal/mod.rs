//! The signal chain: ADC counts → volts → pressures → ΔP → calibrated Q(t).
pub mod sensor;
