//! Sensor transfer functions and the ADC, in both directions (the simulated unit uses
//! the forward direction, the signal chain the inverse).
//!
//! - Honeywell 40PC001B: 0–1 psi gauge (6894.757 Pa), ratiometric,
//!   V_out = V_s (0.1 + 0.8 P/P_max) (docs/MODEL.md §"Sensors and calibration"); offset and span
//!   are per-sensor settings (from a zero reading or a calibration).
//! - Line-pressure transducers (where the unit has them): assumed ratiometric ±100 kPa
//!   gauge, V_out = V_s (0.5 + 0.4 p/p_fs), i.e. 0.5 V at −p_fs, 2.5 V at 0, 4.5 V at +p_fs
//!   for V_s = 5 V. The paper gives no line sensor; this is pumpbench's convention.
//! - ADC: unipolar, `bits` bits over 0..V_ref, counts = round(V / V_ref · (2^bits − 1)).

use serde::{Deserialize, Serialize};

/// One psi in pascals (NIST SP 811).
pub const PA_PER_PSI: f64 = 6894.757;

/// ADC channel of sensor a (upstream).
pub const CH_SENSOR_A: usize = 0;
/// ADC channel of sensor b (downstream).
pub const CH_SENSOR_B: usize = 1;
/// ADC channels of the line pressures V1, C, V2.
pub const CH_LINES: [usize; 3] = [2, 3, 4];
/// Channels a fully fitted unit reports.
pub const CHANNELS: usize = 5;

/// A ratiometric gauge-pressure sensor V = offset + span · P/P_fs (for 40PC001B:
/// offset 0.1 V_s, span 0.8 V_s, P from 0 to P_fs).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct PressureSensor {
    /// Output at zero gauge pressure, V.
    pub offset_v: f64,
    /// Output change over the full-scale pressure, V.
    pub span_v: f64,
    /// Full-scale pressure, Pa.
    pub full_scale_pa: f64,
}

impl PressureSensor {
    /// A 40PC001B at supply voltage `supply_v` with the datasheet's offset and span.
    pub fn honeywell_40pc001b(supply_v: f64) -> Self {
        PressureSensor {
            offset_v: 0.1 * supply_v,
            span_v: 0.8 * supply_v,
            full_scale_pa: PA_PER_PSI,
        }
    }

    /// The assumed ±100 kPa line transducer: 2.5 V at 0, ±2 V over ±100 kPa (V_s = 5 V).
    pub fn line_transducer(supply_v: f64) -> Self {
        PressureSensor {
            offset_v: 0.5 * supply_v,
            span_v: 0.4 * supply_v,
            full_scale_pa: 100e3,
        }
    }

    /// Output voltage at gauge pressure `p_pa`.
    pub fn volts_from_pa(&self, p_pa: f64) -> f64 {
        self.offset_v + self.span_v * p_pa / self.full_scale_pa
    }

    /// Gauge pressure for output voltage `v`.
    pub fn pa_from_volts(&self, v: f64) -> f64 {
        (v - self.offset_v) / self.span_v * self.full_scale_pa
    }
}

/// A unipolar ADC.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Adc {
    /// Resolution, bits.
    pub bits: u32,
    /// Reference voltage (full scale), V.
    pub vref_v: f64,
}

impl Default for Adc {
    fn default() -> Self {
        Adc {
            bits: 12,
            vref_v: 5.0,
        }
    }
}

impl Adc {
    /// Largest count.
    pub fn max_count(&self) -> u16 {
        ((1u32 << self.bits) - 1) as u16
    }

    /// Counts for `v` (rounded, clipped to the range).
    pub fn counts_from_volts(&self, v: f64) -> u16 {
        let c = (v / self.vref_v * self.max_count() as f64).round();
        c.clamp(0.0, self.max_count() as f64) as u16
    }

    /// Volts for `counts`.
    pub fn volts_from_counts(&self, counts: u16) -> f64 {
        counts as f64 * self.vref_v / self.max_count() as f64
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn datasheet_points_and_round_trips() {
        let s = PressureSensor::honeywell_40pc001b(5.0);
        assert!((s.volts_from_pa(0.0) - 0.5).abs() < 1e-12);
        assert!((s.volts_from_pa(PA_PER_PSI) - 4.5).abs() < 1e-12);
        assert!((s.pa_from_volts(s.volts_from_pa(1234.5)) - 1234.5).abs() < 1e-9);
        let adc = Adc::default();
        assert_eq!(adc.counts_from_volts(5.0), 4095);
        assert_eq!(adc.counts_from_volts(-1.0), 0);
        let v = adc.volts_from_counts(adc.counts_from_volts(2.5));
        assert!((v - 2.5).abs() <= 0.5 * 5.0 / 4095.0);
    }
}
