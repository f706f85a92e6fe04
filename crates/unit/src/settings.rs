//! Settings of the simulated unit: its "true" pump, sensors, ADC and noise, its
//! capabilities, and the faults it injects.

use std::time::Duration;

use firmware_protocol::{Capabilities, FirmwareVersion, UnitMicros, MAX_SEQUENCE_STEPS};

use pumpbench_bench::sensor::{Adc, PressureSensor, CHANNELS};
use pumpbench_model::pump::{ModelOptions, Preset, Pump};

/// The sensing chain of the unit (docs/MODEL.md §"Sensors and calibration").
///
/// Channel 0 (sensor a, upstream) reads P_a = P_b + R_sense·Q_out, channel 1 (sensor b)
/// reads P_b = `offset_pa` (the hydrostatic offset), so ΔP = P_a − P_b = R_sense·Q_out.
/// Channels 2–4 read the line pressures V1, C, V2 through `line_sensor`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SensorSettings {
    /// Transfer function of sensor a (channel 0).
    pub sensor_a: PressureSensor,
    /// Transfer function of sensor b (channel 1).
    pub sensor_b: PressureSensor,
    /// Transfer function of the three line-pressure transducers (channels 2–4).
    pub line_sensor: PressureSensor,
    /// The ADC.
    pub adc: Adc,
    /// Flow resistance between the sensors, Pa·s/m³ (150 Pa·s/mm³ = 1.5e11).
    pub r_sense_pa_s_per_m3: f64,
    /// Hydrostatic pressure at both sensors, Pa.
    pub offset_pa: f64,
    /// Standard deviation of the Gaussian noise added to every channel's voltage, V.
    pub noise_v: f64,
}

impl Default for SensorSettings {
    fn default() -> Self {
        SensorSettings {
            sensor_a: PressureSensor::honeywell_40pc001b(5.0),
            sensor_b: PressureSensor::honeywell_40pc001b(5.0),
            line_sensor: PressureSensor::line_transducer(5.0),
            adc: Adc::default(),
            r_sense_pa_s_per_m3: 150.0 * 1e9,
            offset_pa: 3000.0,
            noise_v: 0.0,
        }
    }
}

/// What an unplugged link looks like from the host.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Unplug {
    /// The unit goes silent: it neither reads nor sends, but keeps its side open
    /// (a unit that crashed, or a cable pulled behind a USB-serial adapter that stays).
    #[default]
    Silent,
    /// The unit closes its side of the link (the host sees a hang-up) and
    /// [`pumpbench_runtime::unit_task::run_unit`] returns [`pumpbench_runtime::unit_task::UnitOutcome::Unplugged`].
    Close,
}

/// Faults the simulated unit injects. The default injects none.
///
/// The physical ones (stuck valve, drift, late edges) act in the sans-IO [`crate::SimUnit`];
/// the link ones act in [`pumpbench_runtime::unit_task::run_unit`] (`drop_tx_every`, latencies, unplug) or in the
/// sender built by [`pumpbench_runtime::unit_task::faulty_unit_tx`] (`corrupt_tx_every`, which needs the raw bytes
/// of a byte-stream link).
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Faults {
    /// From this unit time on, the valve of line i (0 V1, 1 C, 2 V2) ignores commands and
    /// keeps its physical state (also through Vent and watchdog). The firmware does not
    /// know: its StepEvents report the commanded states; only the line-pressure channel
    /// shows it.
    pub stuck_from: [Option<UnitMicros>; 3],
    /// Drift added to each channel's voltage, V/s, from `drift_from` on.
    pub drift_v_per_s: [f64; CHANNELS],
    /// Unit time the drift starts from.
    pub drift_from: UnitMicros,
    /// Every sequence and scheduled edge is applied this late. Above one sample period the
    /// unit also reports `Fault{ScheduleMissed}` for each edge, as the spec requires.
    pub edge_delay_us: u32,
    /// Drop every Nth outgoing message (counting from 1, as `link::Faults`).
    pub drop_tx_every: Option<u64>,
    /// Corrupt (flip one byte of) every Nth outgoing frame; honoured by
    /// [`pumpbench_runtime::unit_task::faulty_unit_tx`] only.
    pub corrupt_tx_every: Option<u64>,
    /// Every outgoing message leaves this much later than it was produced (pipelined:
    /// the link throughput is unchanged).
    pub tx_latency: Duration,
    /// Every received message is processed this much later than it arrived.
    pub rx_latency: Duration,
    /// From this unit time on, the link is unplugged (see [`Unplug`]).
    pub unplug_at: Option<UnitMicros>,
    /// From this unit time on, received heartbeats no longer re-arm the watchdog, which
    /// then vents the lines by itself (`Fault{WatchdogVent}`, state Vented) while the
    /// link stays up: a unit that stops pumping mid-run.
    pub heartbeat_deaf_from: Option<UnitMicros>,
    /// How the unplugged link behaves.
    pub unplug: Unplug,
    /// Deliberate breaches of the protocol (a broken firmware for the conformance suite).
    pub deviations: Vec<Deviation>,
}

impl Faults {
    /// True when `d` is injected.
    pub fn deviates(&self, d: Deviation) -> bool {
        self.deviations.contains(&d)
    }
}

/// A deliberate breach of firmware-protocol/README.md, so that `pumpbench conformance`
/// can be shown to catch it (`sim-unit --deviate NAME`). Each one breaks one rule; the
/// unit otherwise behaves as the reference.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum Deviation {
    /// The watchdog never fires ("Behaviour and timing", Watchdog).
    IgnoresWatchdog,
    /// `Start` while unconfigured is acknowledged (and does nothing) instead of
    /// `Nack{Start, NotConfigured}`.
    AcksStartUnconfigured,
    /// A Configure with |p0| above its limit is refused with `InvalidConfig` instead of
    /// `PressureLimit`.
    WrongConfigNack,
    /// Every sequence edge is applied one step period late, without `Fault{ScheduleMissed}`.
    LateEdges,
    /// The batch counter skips one value after batch 2 (a gap without lost samples or
    /// `Fault{AdcOverrun}`).
    BatchGap,
    /// Frames whose only fault is a bad CRC are accepted (serial only; applied by the
    /// link wrapper of `sim-unit`, [`pumpbench_runtime::unit_task::serve_stream`]).
    AcceptsBadCrc,
    /// A Configure whose p0 exceeds its limit is answered `PressureLimit` even when an
    /// `InvalidConfig` rule also applies (the wrong order of Nack reasons).
    LimitBeforeInvalid,
    /// HelloReply carries protocol version 2 instead of 1.
    WrongVersion,
    /// The COBS encoder mis-encodes a run of exactly 254 non-zero bytes (the full block,
    /// code 0xFF, with no implied zero after it): it writes the block's code as 0xFE, its
    /// length instead of length + 1. Runs of 253 or 255 bytes are encoded correctly. A
    /// receiver then fails the frame (COBS or CRC), so every frame whose body holds such a
    /// run is lost (serial only; applied by the link wrapper of `sim-unit`,
    /// [`pumpbench_runtime::unit_task::serve_stream`]).
    Cobs254,
    /// The COBS encoder appends the trailing `0x01` code byte after a final full block
    /// (a frame whose payload + CRC ends with a run of 254 non-zero bytes), which the spec's
    /// encoder must not do. The frames still decode (a receiver must accept both), so only
    /// a look at the bytes on the wire sees it (serial only; applied by the link wrapper of
    /// `sim-unit`, [`pumpbench_runtime::unit_task::serve_stream`]).
    TrailingCode,
    /// After the sixth SampleBatch of every run (sequence 5) the unit also sends a Status,
    /// unprompted, echoing the last Heartbeat's counter again (a firmware that reports its
    /// state along with its data): the spec allows Status only as the answer to a
    /// Heartbeat.
    UnpromptedStatus,
}

impl Deviation {
    /// Every deviation, in the order of [`Deviation::name`]s in the help text.
    pub const ALL: [Deviation; 11] = [
        Deviation::IgnoresWatchdog,
        Deviation::AcksStartUnconfigured,
        Deviation::WrongConfigNack,
        Deviation::LateEdges,
        Deviation::BatchGap,
        Deviation::AcceptsBadCrc,
        Deviation::LimitBeforeInvalid,
        Deviation::WrongVersion,
        Deviation::Cobs254,
        Deviation::TrailingCode,
        Deviation::UnpromptedStatus,
    ];

    /// The command-line name (`--deviate NAME`).
    pub const fn name(self) -> &'static str {
        match self {
            Deviation::IgnoresWatchdog => "ignores-watchdog",
            Deviation::AcksStartUnconfigured => "acks-start-unconfigured",
            Deviation::WrongConfigNack => "wrong-config-nack",
            Deviation::LateEdges => "late-edges",
            Deviation::BatchGap => "batch-gap",
            Deviation::AcceptsBadCrc => "accepts-bad-crc",
            Deviation::LimitBeforeInvalid => "limit-before-invalid",
            Deviation::WrongVersion => "wrong-version",
            Deviation::Cobs254 => "cobs-254",
            Deviation::TrailingCode => "trailing-01",
            Deviation::UnpromptedStatus => "unprompted-status",
        }
    }
}

impl std::fmt::Display for Deviation {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// An unknown deviation name.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("unknown deviation {0:?} (one of: {names})", names = Deviation::ALL.map(Deviation::name).join(", "))]
pub struct UnknownDeviation(pub String);

impl std::str::FromStr for Deviation {
    type Err = UnknownDeviation;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        Deviation::ALL
            .into_iter()
            .find(|d| d.name() == s)
            .ok_or_else(|| UnknownDeviation(s.to_string()))
    }
}

/// Everything a [`crate::SimUnit`] is built from.
#[derive(Debug, Clone, PartialEq)]
pub struct UnitSettings {
    /// The unit's true pump (the host's model may differ: that is what fitting is for).
    pub pump: Pump,
    /// Options of the unit's model.
    pub options: ModelOptions,
    /// What the unit reports in HelloReply and enforces. `adc_bits` must match
    /// `sensors.adc.bits`; `has_line_pressure_sensors` must match `channel_count == 5`.
    pub capabilities: Capabilities,
    /// Firmware version reported in HelloReply.
    pub firmware_version: FirmwareVersion,
    /// Sensors, ADC and noise.
    pub sensors: SensorSettings,
    /// Largest |p0| the unit's regulators can supply, Pa; a Configure asking for more is
    /// refused with `PressureLimit` whatever its own limit says.
    pub hardware_max_pa: i32,
    /// Internal step of the membrane model, s (the model advises ≤ 1 ms); the unit uses
    /// the smaller of this and the sample period.
    pub max_model_step_s: f64,
    /// Seed of the noise generator (Pcg64).
    pub seed: u64,
    /// The unit clock at construction (a unit that booted earlier), µs.
    pub boot_time: UnitMicros,
    /// Faults to inject.
    pub faults: Faults,
}

impl UnitSettings {
    /// A fully fitted unit (5 channels, 12 bit, 20 kHz, 16 steps, queue of 16, serial and
    /// CAN, line sensors) on `pump`, with the default model options, no noise, no faults.
    pub fn new(pump: Pump) -> Self {
        UnitSettings {
            pump,
            options: ModelOptions::default(),
            capabilities: Capabilities {
                channel_count: 5,
                adc_bits: 12,
                max_sample_rate_hz: 20_000,
                max_sequence_steps: MAX_SEQUENCE_STEPS as u8,
                schedule_queue_len: 16,
                has_can: true,
                has_serial: true,
                has_line_pressure_sensors: true,
            },
            firmware_version: FirmwareVersion {
                major: 0,
                minor: 1,
                patch: 0,
            },
            sensors: SensorSettings::default(),
            hardware_max_pa: 100_000,
            max_model_step_s: 1e-3,
            seed: 0,
            boot_time: UnitMicros(0),
            faults: Faults::default(),
        }
    }
}

impl Default for UnitSettings {
    /// [`UnitSettings::new`] with pump I.
    fn default() -> Self {
        UnitSettings::new(Pump::preset(Preset::I))
    }
}
