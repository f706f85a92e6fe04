//! ADC counts → volts → pascals for the two ΔP sensors and the line transducers
//! (docs/MODEL.md §"Sensors and calibration"), and the zero reading that sets each sensor's
//! offset.
//!
//! # Zero reading semantics
//! A [`ZeroReading`] is the mean of the counts over a window taken **with the lines
//! vented and the pump at rest, before the run**. [`SensorChain::apply_zero`] sets each
//! sensor's `offset_v` to that mean (in volts) and keeps its span, so afterwards every
//! channel reads 0 Pa in the vented rest state. For sensors a and b that removes the
//! sensor's own offset error **and the hydrostatic head of the water columns above
//! them** (reservoir levels, tubing heights): P_a and P_b are gauge pressures relative
//! to the rest state, and ΔP = P_a − P_b is 0 at rest. That is what the calibration
//! Q(t) ∝ ΔP(t) needs (a static ΔP would otherwise bias ∫ΔP dt). A caller who needs
//! absolute gauge pressures sets `offset_v` from a bench calibration instead and does
//! not apply a zero. The line transducers are vented to atmosphere, so their zero is
//! their true 0 Pa gauge.

use crate::signal::error::SignalError;
use firmware_protocol::{ChannelMask, SampleBatch, UnitMicros};
use pumpbench_bench::sensor::{Adc, PressureSensor, CHANNELS, CH_LINES, CH_SENSOR_A, CH_SENSOR_B};
use serde::{Deserialize, Serialize};

/// Fewest samples a zero reading needs by default (16 samples average the ADC's
/// quantisation and noise down by 4×).
pub const DEFAULT_ZERO_MIN_SAMPLES: u64 = 16;
/// Largest standard deviation, in counts, a vented channel may show by default.
pub const DEFAULT_ZERO_MAX_STD_COUNTS: f64 = 8.0;

/// Which ADC channel sits at which position of an interleaved sample (channels in
/// ascending order, as in [`firmware_protocol::SampleBatch`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ChannelLayout {
    position: [Option<u8>; CHANNELS],
    count: u8,
}

impl ChannelLayout {
    /// The layout for a channel mask (bit c = channel c).
    pub fn from_mask_bits(mask: u8) -> Result<Self, SignalError> {
        if !ChannelMask(mask).is_valid() {
            return Err(SignalError::BadChannelMask { mask });
        }
        let mut position = [None; CHANNELS];
        let mut count = 0u8;
        for (channel, slot) in position.iter_mut().enumerate() {
            if mask & (1 << channel) != 0 {
                *slot = Some(count);
                count += 1;
            }
        }
        Ok(ChannelLayout { position, count })
    }

    /// The layout for a protocol channel mask.
    pub fn from_mask(mask: ChannelMask) -> Result<Self, SignalError> {
        Self::from_mask_bits(mask.0)
    }

    /// All five channels.
    pub fn all() -> Self {
        // ALL is valid by construction.
        Self::from_mask_bits(ChannelMask::ALL.0).unwrap_or(ChannelLayout {
            position: [Some(0), Some(1), Some(2), Some(3), Some(4)],
            count: 5,
        })
    }

    /// Number of interleaved channels.
    pub fn channel_count(&self) -> usize {
        usize::from(self.count)
    }

    /// Position of `channel` inside one sample, if it is sampled.
    pub fn position(&self, channel: usize) -> Option<usize> {
        self.position
            .get(channel)
            .copied()
            .flatten()
            .map(usize::from)
    }
}

/// Transfer functions of every channel (offset and span per sensor are settings: from a
/// datasheet, a zero reading or a calibration).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct SensorChainSettings {
    /// The ADC shared by all channels.
    pub adc: Adc,
    /// Sensor a (upstream), channel [`CH_SENSOR_A`].
    pub sensor_a: PressureSensor,
    /// Sensor b (downstream), channel [`CH_SENSOR_B`].
    pub sensor_b: PressureSensor,
    /// Line transducers V1, C, V2, channels [`CH_LINES`].
    pub lines: [PressureSensor; 3],
}

impl Default for SensorChainSettings {
    /// Two 40PC001B and three ±100 kPa line transducers at 5 V, a 12-bit 5 V ADC.
    fn default() -> Self {
        SensorChainSettings::ratiometric(Adc::default())
    }
}

impl SensorChainSettings {
    /// The bench's chain for `adc`: the two 40PC001B and the line transducers ratiometric
    /// at the ADC's full scale (firmware-protocol/README.md, "ADC transfer").
    pub fn ratiometric(adc: Adc) -> Self {
        let supply_v = adc.vref_v;
        SensorChainSettings {
            adc,
            sensor_a: PressureSensor::honeywell_40pc001b(supply_v),
            sensor_b: PressureSensor::honeywell_40pc001b(supply_v),
            lines: [PressureSensor::line_transducer(supply_v); 3],
        }
    }

    /// The sensor on ADC channel `channel` (0..5).
    pub fn sensor(&self, channel: usize) -> Option<&PressureSensor> {
        match channel {
            CH_SENSOR_A => Some(&self.sensor_a),
            CH_SENSOR_B => Some(&self.sensor_b),
            c => CH_LINES
                .iter()
                .position(|&l| l == c)
                .map(|i| &self.lines[i]),
        }
    }

    fn sensor_mut(&mut self, channel: usize) -> Option<&mut PressureSensor> {
        match channel {
            CH_SENSOR_A => Some(&mut self.sensor_a),
            CH_SENSOR_B => Some(&mut self.sensor_b),
            c => CH_LINES
                .iter()
                .position(|&l| l == c)
                .map(|i| &mut self.lines[i]),
        }
    }
}

/// One converted sample.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct PressureSample {
    /// Sensor a, gauge Pa.
    pub p_a_pa: f64,
    /// Sensor b, gauge Pa.
    pub p_b_pa: f64,
    /// ΔP = P_a − P_b, Pa (docs/MODEL.md §"Sensors and calibration").
    pub dp_pa: f64,
    /// Line pressures V1, C, V2, gauge Pa; `None` where the channel is not sampled.
    pub line_pa: [Option<f64>; 3],
}

/// Counts → volts → Pa for every channel of a [`ChannelLayout`]. Sans-IO, no
/// allocation.
#[derive(Debug, Clone, PartialEq)]
pub struct SensorChain {
    settings: SensorChainSettings,
    layout: ChannelLayout,
}

impl SensorChain {
    /// A chain for `layout`; sensors a and b must both be sampled.
    pub fn new(settings: SensorChainSettings, layout: ChannelLayout) -> Result<Self, SignalError> {
        for channel in [CH_SENSOR_A, CH_SENSOR_B] {
            if layout.position(channel).is_none() {
                return Err(SignalError::MissingSensorChannel { channel });
            }
        }
        Ok(SensorChain { settings, layout })
    }

    /// The transfer functions in use (after any zero reading).
    pub fn settings(&self) -> &SensorChainSettings {
        &self.settings
    }

    /// The channel layout.
    pub fn layout(&self) -> &ChannelLayout {
        &self.layout
    }

    /// Volts for `counts` (the inverse ADC, V = counts · V_ref / (2^bits − 1)).
    pub fn volts_from_counts(&self, counts: u16) -> f64 {
        self.settings.adc.volts_from_counts(counts)
    }

    /// Gauge pressure on ADC `channel` for `counts`: P = (V − offset)/span · P_fs.
    /// `None` for a channel number above 4.
    pub fn pa_from_counts(&self, channel: usize, counts: u16) -> Option<f64> {
        let sensor = self.settings.sensor(channel)?;
        Some(sensor.pa_from_volts(self.volts_from_counts(counts)))
    }

    /// Half an ADC step expressed in pascals on `channel`: the largest quantisation error
    /// of one conversion, ½ · V_ref/(2^bits − 1) · P_fs/span.
    pub fn half_lsb_pa(&self, channel: usize) -> Option<f64> {
        let sensor = self.settings.sensor(channel)?;
        let adc = &self.settings.adc;
        let lsb_v = adc.vref_v / f64::from(adc.max_count());
        Some(0.5 * lsb_v * (sensor.full_scale_pa / sensor.span_v).abs())
    }

    /// Converts one interleaved sample (one count per sampled channel, ascending channel
    /// order).
    pub fn convert(&self, counts: &[u16]) -> Result<PressureSample, SignalError> {
        let expected = self.layout.channel_count();
        if counts.len() != expected {
            return Err(SignalError::WrongChannelCount {
                expected,
                got: counts.len(),
            });
        }
        let at = |channel: usize| -> Option<f64> {
            let position = self.layout.position(channel)?;
            self.pa_from_counts(channel, counts[position])
        };
        // Sensors a and b are present (checked in `new`).
        let p_a_pa = at(CH_SENSOR_A).unwrap_or(f64::NAN);
        let p_b_pa = at(CH_SENSOR_B).unwrap_or(f64::NAN);
        Ok(PressureSample {
            p_a_pa,
            p_b_pa,
            dp_pa: p_a_pa - p_b_pa,
            line_pa: [at(CH_LINES[0]), at(CH_LINES[1]), at(CH_LINES[2])],
        })
    }

    /// Converts every sample of a batch, each with its unit time
    /// `t_first_us + i · sample_period_us`. Errs per sample if the batch's channel count
    /// does not match the layout.
    pub fn convert_batch<'a>(
        &'a self,
        batch: &'a SampleBatch,
    ) -> impl Iterator<Item = Result<(UnitMicros, PressureSample), SignalError>> + 'a {
        let period_us = u64::from(batch.sample_period_us);
        let expected = self.layout.channel_count();
        let got = usize::from(batch.channel_count);
        batch.samples().enumerate().map(move |(i, counts)| {
            if got != expected {
                return Err(SignalError::WrongChannelCount { expected, got });
            }
            let t = UnitMicros(batch.t_first_us.0.wrapping_add(period_us * i as u64));
            self.convert(counts).map(|s| (t, s))
        })
    }

    /// Applies a zero reading: each channel with samples in `zero` gets
    /// `offset_v` = its mean volts, the span unchanged (see the module docs for what this
    /// removes). Refuses, changing nothing, when the window is shorter than
    /// `settings.min_samples`, a channel clipped, or a channel's spread exceeds
    /// `settings.max_std_counts`.
    pub fn apply_zero(
        &mut self,
        zero: &ZeroReading,
        settings: &ZeroSettings,
    ) -> Result<(), SignalError> {
        if zero.samples < settings.min_samples.max(1) {
            return Err(SignalError::ZeroTooShort {
                samples: zero.samples,
                min_samples: settings.min_samples.max(1),
            });
        }
        let mut next = self.settings;
        for channel in 0..CHANNELS {
            let (Some(mean), Some(std_counts)) =
                (zero.mean_counts(channel), zero.std_counts(channel))
            else {
                continue;
            };
            if zero.saturated[channel] > 0 {
                return Err(SignalError::ZeroSaturated {
                    channel,
                    saturated: zero.saturated[channel],
                });
            }
            if std_counts > settings.max_std_counts {
                return Err(SignalError::ZeroNoisy {
                    channel,
                    std_counts,
                    max_std_counts: settings.max_std_counts,
                });
            }
            let adc = &self.settings.adc;
            let volts = mean * adc.vref_v / f64::from(adc.max_count());
            if let Some(sensor) = next.sensor_mut(channel) {
                sensor.offset_v = volts;
            }
        }
        self.settings = next;
        Ok(())
    }
}

/// Limits a zero reading must meet.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ZeroSettings {
    /// Fewest samples in the window.
    pub min_samples: u64,
    /// Largest standard deviation of a channel over the window, counts.
    pub max_std_counts: f64,
}

impl Default for ZeroSettings {
    fn default() -> Self {
        ZeroSettings {
            min_samples: DEFAULT_ZERO_MIN_SAMPLES,
            max_std_counts: DEFAULT_ZERO_MAX_STD_COUNTS,
        }
    }
}

/// Accumulates the counts of a vented window: exact integer sums, so the mean has no
/// rounding beyond one final division. No allocation.
#[derive(Debug, Clone, PartialEq)]
pub struct ZeroReading {
    layout: ChannelLayout,
    max_count: u16,
    samples: u64,
    sum: [u64; CHANNELS],
    sum_sq: [u128; CHANNELS],
    saturated: [u64; CHANNELS],
}

impl ZeroReading {
    /// An empty window for `layout` read by `adc` (for the saturation check).
    pub fn new(layout: ChannelLayout, adc: &Adc) -> Self {
        ZeroReading {
            layout,
            max_count: adc.max_count(),
            samples: 0,
            sum: [0; CHANNELS],
            sum_sq: [0; CHANNELS],
            saturated: [0; CHANNELS],
        }
    }

    /// Adds one interleaved sample.
    pub fn push(&mut self, counts: &[u16]) -> Result<(), SignalError> {
        let expected = self.layout.channel_count();
        if counts.len() != expected {
            return Err(SignalError::WrongChannelCount {
                expected,
                got: counts.len(),
            });
        }
        for channel in 0..CHANNELS {
            if let Some(position) = self.layout.position(channel) {
                let c = counts[position];
                self.sum[channel] += u64::from(c);
                self.sum_sq[channel] += u128::from(c) * u128::from(c);
                if c == 0 || c >= self.max_count {
                    self.saturated[channel] += 1;
                }
            }
        }
        self.samples += 1;
        Ok(())
    }

    /// Samples so far.
    pub fn samples(&self) -> u64 {
        self.samples
    }

    /// Mean counts of `channel`, if sampled and the window is not empty.
    pub fn mean_counts(&self, channel: usize) -> Option<f64> {
        self.layout.position(channel)?;
        (self.samples > 0).then(|| self.sum[channel] as f64 / self.samples as f64)
    }

    /// Population standard deviation of `channel`, counts (from exact integer sums).
    pub fn std_counts(&self, channel: usize) -> Option<f64> {
        self.layout.position(channel)?;
        if self.samples == 0 {
            return None;
        }
        let n = u128::from(self.samples);
        let s = u128::from(self.sum[channel]);
        // n·Σc² − (Σc)² ≥ 0 exactly in integers.
        let num = (n * self.sum_sq[channel]).saturating_sub(s * s);
        Some((num as f64).sqrt() / self.samples as f64)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn layout_positions_follow_the_mask() {
        let l = ChannelLayout::from_mask_bits(0b1_0011).unwrap();
        assert_eq!(l.channel_count(), 3);
        assert_eq!(l.position(0), Some(0));
        assert_eq!(l.position(1), Some(1));
        assert_eq!(l.position(2), None);
        assert_eq!(l.position(4), Some(2));
        assert_eq!(l.position(7), None);
        assert!(ChannelLayout::from_mask_bits(0).is_err());
        assert!(ChannelLayout::from_mask_bits(0b10_0000).is_err());
        assert_eq!(ChannelLayout::all().channel_count(), 5);
    }

    #[test]
    fn chain_needs_both_sensors() {
        let l = ChannelLayout::from_mask_bits(0b0_0101).unwrap();
        assert_eq!(
            SensorChain::new(SensorChainSettings::default(), l),
            Err(SignalError::MissingSensorChannel { channel: 1 })
        );
    }

    #[test]
    fn wrong_count_is_refused() {
        let chain = SensorChain::new(SensorChainSettings::default(), ChannelLayout::all()).unwrap();
        assert_eq!(
            chain.convert(&[1, 2]),
            Err(SignalError::WrongChannelCount {
                expected: 5,
                got: 2
            })
        );
    }

    #[test]
    fn zero_std_is_exact() {
        let adc = Adc::default();
        let mut z = ZeroReading::new(
            ChannelLayout::from_mask(ChannelMask::SENSORS).unwrap(),
            &adc,
        );
        for c in [10u16, 12, 10, 12] {
            z.push(&[c, 100]).unwrap();
        }
        assert_eq!(z.mean_counts(0), Some(11.0));
        assert_eq!(z.std_counts(0), Some(1.0));
        assert_eq!(z.std_counts(1), Some(0.0));
        assert_eq!(z.mean_counts(2), None);
    }
}
