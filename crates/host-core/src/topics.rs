//! Every topic a pumpbench recording holds: its name, its message struct and
//! the JSON Schema stored beside it (docs/MODEL.md §"Recordings (MCAP)").
//!
//! Messages are JSON (`message_encoding = "json"`), each channel carries a
//! `jsonschema` schema so that Foxglove-compatible viewers can plot every
//! numeric field. The schemas are written by hand next to the structs; the
//! tests check that every serialized field appears in the schema with the
//! right JSON type and vice versa.
//!
//! Conventions (one time base): every message's MCAP log time is the run's start on
//! the wall clock (Unix ns, `run_config.start_time_utc`) plus its run time; `t_s` is that
//! run time in seconds since the origin (the unit time of the warm-up edge, where the
//! model's lines start at 0 Pa), negative before it (the zero reading); `t_unit_us` /
//! `t0_us` are the control unit's own clock in microseconds. Line arrays are in the
//! order `[V1, C, V2]`. An absent value is omitted from the message (its field is not
//! `required`), never written as `null`; no schema uses a type array, so Foxglove and
//! Lichtblick parse every topic.

use std::fmt;

use firmware_protocol::{FaultCode, LineState, LineStates, RunState, SampleBatch};
use serde::{de::DeserializeOwned, Deserialize, Deserializer, Serialize};
use serde_json::{json, Value};

/// MCAP schema encoding of every channel.
pub const SCHEMA_ENCODING: &str = "jsonschema";
/// MCAP message encoding of every channel.
pub const MESSAGE_ENCODING: &str = "json";

/// Declares every topic once: its variant of [`Topic`] (with its doc), its message type, its
/// MCAP topic name and its schema name. From the one entry follow [`Topic::ALL`],
/// [`Topic::name`], [`Topic::schema_name`], [`Topic::reencode`] and the type's
/// [`TopicMessage`] impl; its JSON Schema is [`Topic::json_schema`] (checked against the type
/// by the tests: every property decodes into the type and survives its re-encoding, and
/// every required property is required by the type).
macro_rules! topics {
    ($( $(#[$doc:meta])* $variant:ident : $ty:ty = $name:literal, $schema:literal; )*) => {
        /// The topics of a recording. [`Topic::name`] is the MCAP channel topic.
        #[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
        pub enum Topic {
            $( $(#[$doc])* $variant, )*
        }

        impl Topic {
            /// Every topic, in channel-id order.
            pub const ALL: [Topic; [$($name),*].len()] = [$(Topic::$variant),*];

            /// The MCAP topic name, e.g. `"/unit/raw_batch"`.
            pub const fn name(self) -> &'static str {
                match self {
                    $(Topic::$variant => $name,)*
                }
            }

            /// The schema name, e.g. `"pumpbench.RawBatch"`.
            pub const fn schema_name(self) -> &'static str {
                match self {
                    $(Topic::$variant => $schema,)*
                }
            }

            /// Decodes `value` as this topic's message type and encodes it again: what a
            /// reader that knows the type keeps of a message.
            pub fn reencode(self, value: Value) -> Result<Value, serde_json::Error> {
                match self {
                    $(Topic::$variant => serde_json::to_value(serde_json::from_value::<$ty>(value)?),)*
                }
            }
        }

        $(impl TopicMessage for $ty {
            const TOPIC: Topic = Topic::$variant;
        })*
    };
}

topics! {
    /// `/unit/raw_batch`: raw ADC counts at full rate, batched ([`RawBatch`]).
    UnitRawBatch: RawBatch = "/unit/raw_batch", "pumpbench.RawBatch";
    /// `/signal/volts`: decimated sensor voltages ([`SignalVolts`]).
    SignalVolts: SignalVolts = "/signal/volts", "pumpbench.SignalVolts";
    /// `/signal/delta_p`: sensor pressures and ΔP ([`DeltaP`]).
    SignalDeltaP: DeltaP = "/signal/delta_p", "pumpbench.DeltaP";
    /// `/signal/q_measured`: measured (calibrated) flow ([`QMeasured`]).
    SignalQMeasured: QMeasured = "/signal/q_measured", "pumpbench.QMeasured";
    /// `/model/q`: the model's flow per membrane and at the ports ([`ModelQ`]).
    ModelQ: ModelQ = "/model/q", "pumpbench.ModelQ";
    /// `/lines/pressure`: pneumatic line pressures, measured and modelled ([`LinePressures`]).
    LinesPressure: LinePressures = "/lines/pressure", "pumpbench.LinePressures";
    /// `/unit/step`: a step edge applied by the unit ([`UnitStep`]).
    UnitStep: UnitStep = "/unit/step", "pumpbench.UnitStep";
    /// `/balance/reading`: one balance reading ([`BalanceReading`]).
    BalanceReading: BalanceReading = "/balance/reading", "pumpbench.BalanceReading";
    /// `/unit/status`: unit status ([`UnitStatus`]).
    UnitStatus: UnitStatus = "/unit/status", "pumpbench.UnitStatus";
    /// `/unit/fault`: a fault reported by the unit ([`UnitFault`]).
    UnitFault: UnitFault = "/unit/fault", "pumpbench.UnitFault";
    /// `/link/stats`: link counters ([`LinkStats`]).
    LinkStats: LinkStats = "/link/stats", "pumpbench.LinkStats";
    /// `/run/summary`: the run's outcome, written once at the end ([`RunSummary`]).
    RunSummary: RunSummary = "/run/summary", "pumpbench.RunSummary";
    /// `/link/gap`: the link was lost, or came back after a loss ([`LinkGap`]).
    LinkGap: LinkGap = "/link/gap", "pumpbench.LinkGap";
    /// `/log`: every line the run prints, as `foxglove.Log` ([`FoxgloveLog`]).
    Log: FoxgloveLog = "/log", "foxglove.Log";
    /// `/cycle/qav`: Q_av over each completed steady cycle, measured and modelled
    /// ([`CycleQav`]).
    CycleQav: CycleQav = "/cycle/qav", "pumpbench.CycleQav";
    /// `/plan/segment`: a segment of an experiment plan starts ([`PlanSegment`]).
    PlanSegment: PlanSegment = "/plan/segment", "pumpbench.PlanSegment";
    /// `/plan/result`: a segment's results, at its end ([`PlanResult`]).
    PlanResult: PlanResult = "/plan/result", "pumpbench.PlanResult";
    /// `/setpoint`: the flow-rate setpoint's controller after each trim segment
    /// ([`SetpointState`]).
    Setpoint: SetpointState = "/setpoint", "pumpbench.SetpointState";
}

impl Topic {
    /// Number of topics.
    pub const COUNT: usize = Topic::ALL.len();

    /// The topic for an MCAP topic name, `None` if it is not one of ours.
    pub fn from_name(name: &str) -> Option<Topic> {
        Topic::ALL.into_iter().find(|t| t.name() == name)
    }

    /// Position in [`Topic::ALL`] (for per-topic counters).
    pub const fn index(self) -> usize {
        self as usize
    }

    /// The JSON Schema (draft 2020-12) of this topic's messages.
    pub fn json_schema(self) -> Value {
        let (description, properties): (&str, Vec<Prop>) = match self {
            Topic::UnitRawBatch => (
                "Raw ADC counts at full rate, batched as sent by the unit.",
                vec![
                    ("t_s", num(), "Run time of the first sample, s."),
                    ("t0_us", int(), "Unit time of the first sample of the first channel, µs."),
                    ("dt_us", int(), "Time between consecutive samples of one channel, µs."),
                    ("sequence", int(), "Batch counter from the unit (+1 per batch, wrapping); a gap means lost batches."),
                    ("channel_count", int(), "Number of interleaved channels."),
                    ("counts", array(int()), "Raw counts, interleaved: sample 0 of every channel in ascending channel order, then sample 1, ..."),
                ],
            ),
            Topic::SignalVolts => (
                "Decimated sensor voltages, one message per sample.",
                vec![
                    ("t_s", num(), "Host time since run start, s."),
                    ("volts", array(num()), "Voltage per enabled ADC channel in ascending channel order, V."),
                ],
            ),
            Topic::SignalDeltaP => (
                "Membrane sensor pressures and their difference (dP = P_a - P_b).",
                vec![
                    ("t_s", num(), "Host time since run start, s."),
                    ("p_a_pa", num(), "Gauge pressure at sensor a (upstream), Pa."),
                    ("p_b_pa", num(), "Gauge pressure at sensor b (downstream), Pa."),
                    ("delta_p_pa", num(), "p_a - p_b, Pa."),
                ],
            ),
            Topic::SignalQMeasured => (
                "Measured flow from dP.",
                vec![
                    ("t_s", num(), "Host time since run start, s."),
                    ("q_ul_s", optional(num()), "Flow, uL/s (mm^3/s); omitted until Q_av is known (calibrated false)."),
                    ("calibrated", boolean(), "True once scaled by a Q_av calibration; false while it is raw dP scaled by a provisional factor."),
                ],
            ),
            Topic::ModelQ => (
                "The model's flow at the ports and per membrane; positive = towards the outlet / membrane pushing fluid out.",
                vec![
                    ("t_s", num(), "Model time since run start, s."),
                    ("q_out_ul_s", num(), "Flow routed to the outlet, uL/s."),
                    ("q_in_ul_s", num(), "Flow routed to the inlet, uL/s."),
                    ("q_v1_ul_s", num(), "Flow displaced by membrane V1, uL/s."),
                    ("q_c_ul_s", num(), "Flow displaced by the chamber membrane C, uL/s."),
                    ("q_v2_ul_s", num(), "Flow displaced by membrane V2, uL/s."),
                ],
            ),
            Topic::LinesPressure => (
                "Pneumatic line pressures [V1, C, V2], measured and modelled.",
                vec![
                    ("t_s", num(), "Host time since run start, s."),
                    ("measured_kpa", optional(fixed_array(num(), 3)), "Measured gauge pressure per line [V1, C, V2], kPa; omitted where the line sensors are not fitted."),
                    ("model_kpa", fixed_array(num(), 3), "Modelled gauge pressure per line [V1, C, V2], kPa."),
                ],
            ),
            Topic::UnitStep => (
                "A step edge applied by the unit.",
                vec![
                    ("t_s", num(), "Run time of the edge, s."),
                    ("t_unit_us", int(), "Unit time at which the valve outputs changed, µs."),
                    ("step_index", int(), "Index into the sequence table (0-based)."),
                    ("cycle_index", int(), "Cycle number since start (0-based)."),
                    ("lines", lines_schema(), "Line states from this edge on."),
                ],
            ),
            Topic::BalanceReading => (
                "One balance reading.",
                vec![
                    ("t_s", num(), "Run time at which the line was received, s."),
                    ("mass_g", num(), "Mass, g."),
                    ("stable", boolean(), "The balance marked the reading stable."),
                    ("raw_line", string(), "The line as received (without line terminator)."),
                ],
            ),
            Topic::UnitStatus => (
                "Unit status, answering a heartbeat.",
                vec![
                    ("t_s", num(), "Run time when the status was made (mapped from the unit's clock), s."),
                    ("t_unit_us", int(), "Unit time when the status was made, µs."),
                    ("state_code", int(), "Run state: 0 Unconfigured, 1 Idle, 2 Armed, 3 Running, 4 Vented."),
                    ("state", string(), "Run state name."),
                    ("heartbeat_counter", int(), "Counter of the heartbeat being answered."),
                    ("queued_commands", int(), "Scheduled line commands still queued on the unit."),
                ],
            ),
            Topic::UnitFault => (
                "A fault reported by the unit.",
                vec![
                    ("t_s", num(), "Run time of the fault (mapped from the unit's clock), s."),
                    ("t_unit_us", int(), "Unit time of the fault, µs."),
                    ("code_index", int(), "Fault code wire value (firmware-protocol FaultCode index)."),
                    ("code", string(), "Fault code name."),
                    ("detail", int(), "Code-specific detail."),
                ],
            ),
            Topic::LinkStats => (
                "Link counters since the run started (monotone, summed over reconnections), written every second and at the end.",
                vec![
                    ("t_s", num(), "Run time, s."),
                    ("messages", int(), "Messages decoded."),
                    ("crc_errors", int(), "Frames dropped for a bad checksum."),
                    ("decode_errors", int(), "Frames dropped for bad framing or content."),
                    ("dropped", int(), "Records the recorder dropped for lack of queue space."),
                    ("framing_errors", int(), "Of decode_errors, frames dropped for their framing: invalid COBS, too short, oversize (serial); out-of-order or lost parts (CAN)."),
                    ("garbage_units", int(), "Serial: bytes of dropped frames (garbage between frames, damaged frames). CAN: malformed adapter input."),
                    ("rx_units", int(), "Serial: bytes received. CAN: frames received."),
                ],
            ),
            Topic::RunSummary => (
                "The outcome of the run, written once at the end.",
                vec![
                    ("t_s", num(), "Run time at the end (the last sample), s."),
                    ("duration_s", num(), "Duration of the sequence, s."),
                    ("cycles_completed", int(), "Whole pump cycles completed."),
                    ("outcome", string(), "How the run ended: Completed, Cancelled, LinkLost, UnitRefused, RecorderFailed."),
                    ("q_av_measured_ul_s", optional(num()), "Average flow from the balance or given by hand, uL/s; omitted when unknown."),
                    ("q_av_model_ul_s", optional(num()), "Average flow predicted by the model, uL/s; omitted when unknown."),
                ],
            ),
            Topic::LinkGap => (
                "A gap in the data: the link was lost (event \"lost\") or came back (event \"resumed\"). The cycles the gap touches are left out of every average.",
                vec![
                    ("t_s", num(), "Run time of the event, s (lost: the last sample before the loss; resumed: the restart edge)."),
                    ("event", string(), "\"lost\" or \"resumed\"."),
                    ("reason", string(), "Why the link was lost (empty for resumed)."),
                    ("t_lost_s", num(), "Run time of the last sample before the loss, s."),
                    ("gap_s", num(), "Run time from the last sample before the loss to the restart edge, s (0 for lost)."),
                    ("wall_gap_s", num(), "Host wall-clock time from the loss to the reconnection, s (0 for lost)."),
                    ("attempts", int(), "Connection attempts until the link came back (0 for lost)."),
                    ("unit_clock_reset", boolean(), "The unit's clock restarted (a power-cycled unit): run time across the gap comes from the host's wall clock."),
                ],
            ),
            Topic::CycleQav => (
                "Q_av over one completed steady cycle (written at its end): measured from dP, the balance's so far and the model's. Cycles before the steady ones, cycles cut by a gap and cycles without samples are not written.",
                vec![
                    ("t_s", num(), "Run time of the cycle's end (the next cycle's start), s."),
                    ("cycle_index", int(), "The cycle's index (as on /unit/step; counted on past a gap)."),
                    ("t_start_s", num(), "Run time of the cycle's start, s."),
                    ("t_end_s", num(), "Run time of the cycle's end, s."),
                    ("samples", int(), "Samples in the cycle."),
                    ("q_av_measured_ul_s", optional(num()), "Mean of the calibrated Q(t) over the cycle / the calibration's mean factor, uL/s; omitted while Q(t) is uncalibrated."),
                    ("q_av_balance_ul_s", optional(num()), "The balance's Q_av so far (the running slope; or the Q_av given by hand), uL/s; omitted while unknown."),
                    ("q_av_model_ul_s", num(), "The live model's outlet volume over the cycle / its duration, uL/s."),
                    ("residual_ul_s", optional(num()), "q_av_measured_ul_s - q_av_model_ul_s, uL/s; omitted with q_av_measured_ul_s."),
                ],
            ),
            Topic::PlanSegment | Topic::PlanResult | Topic::Setpoint => plan_properties(self),
            Topic::Log => return foxglove_log_schema(),
        };
        object_schema(self.schema_name(), description, &properties)
    }
}

/// The description and properties of the experiment plan's and the setpoint's topics.
fn plan_properties(topic: Topic) -> (&'static str, Vec<Prop>) {
    match topic {
        Topic::PlanSegment => (
            "A segment of an experiment plan starts (run --plan), at its warm-up edge: its settings and its planned end.",
            vec![
                ("t_s", num(), "Run time of the segment's warm-up edge, s."),
                ("index", int(), "The segment's index in the plan, from 0."),
                ("count", int(), "Segments in the plan."),
                ("p0_kpa", num(), "Supply pressure p0, kPa."),
                ("f_hz", num(), "Step rate f, Hz."),
                ("steps", int(), "Steps per cycle of the segment's table."),
                ("settle_cycles", int(), "Whole cycles after the warm-up period left out of the segment's averages."),
                ("cycles", int(), "Whole cycles averaged over, after the settle cycles."),
                ("target_q_ul_s", optional(num()), "The flow-rate setpoint, uL/s; omitted for a segment at a fixed f."),
                ("t_start_s", num(), "Run time of the segment's start (its warm-up edge), s."),
                ("t_end_s", num(), "Run time the segment is planned to end, s."),
            ],
        ),
        Topic::PlanResult => (
            "A segment's results, written at its end: the balance's Q_av over its steady part (after its settle cycles) with its standard error, Q_av measured from dP and modelled over its steady whole cycles, the RMS of measured - model.",
            vec![
                ("t_s", num(), "Run time of the segment's end, s."),
                ("index", int(), "The segment's index in the plan, from 0."),
                ("p0_kpa", num(), "Supply pressure p0, kPa."),
                ("f_hz", num(), "Step rate f, Hz (for a setpoint: the last f)."),
                ("t_start_s", num(), "Run time of the segment's start, s."),
                ("t_end_s", num(), "Run time of the segment's end (the last sample), s."),
                ("steady_from_s", num(), "Run time from which the segment counts as steady, s."),
                ("cycles", int(), "Steady whole cycles averaged over."),
                ("cycles_planned", int(), "Steady whole cycles the plan asked for."),
                ("completed", boolean(), "Whether the segment ran all its planned cycles."),
                ("status", json!({"type": "string", "enum": ["completed", "incomplete", "interrupted", "not_started", "running"]}), "How the segment ended: completed (every planned cycle), incomplete (its planned length, fewer steady cycles: a link gap), interrupted (the run ended before its planned end: a signal, a lost link), not_started (a summary row only), running (a summary taken during the run)."),
                ("q_av_balance_ul_s", optional(num()), "Q_av from the balance's slope over the steady part, uL/s; omitted when unknown."),
                ("q_av_balance_stderr_ul_s", optional(num()), "Its standard error, uL/s."),
                ("q_av_measured_ul_s", optional(num()), "Mean calibrated Q(t) over the steady whole cycles / the mean factor, uL/s."),
                ("q_av_model_ul_s", optional(num()), "The live model's Q_av over the same cycles, uL/s."),
                ("q_rms_diff_ul_s", optional(num()), "RMS of measured - model Q over the steady cycles, uL/s."),
            ],
        ),
        Topic::Setpoint => (
            "The flow-rate setpoint (run --target-q-ul-s): at the close of each trim segment's last cycle, the balance's Q_av over its steady part, the error, and the f the controller sets next (PI on f in velocity form, bounded step, clamped f).",
            vec![
                ("t_s", num(), "Run time of the segment's last cycle's close, s."),
                ("index", int(), "The trim segment's index, from 0 (0: at the feed-forward f)."),
                ("target_q_ul_s", num(), "The setpoint, uL/s."),
                ("f_hz", num(), "f of the segment, Hz."),
                ("f_ff_hz", num(), "The feed-forward f from the nominal model, Hz."),
                ("q_av_ul_s", optional(num()), "The balance's Q_av over the segment's steady part, uL/s; omitted when unknown (f is kept)."),
                ("q_av_stderr_ul_s", optional(num()), "Its standard error, uL/s."),
                ("error_ul_s", optional(num()), "target - Q_av, uL/s."),
                ("error_fraction", optional(num()), "error / target."),
                ("next_f_hz", num(), "f of the next trim segment, Hz."),
                ("limited", boolean(), "The step was bounded or f clamped."),
                ("settled", boolean(), "|error| within the tolerance."),
            ],
        ),
        _ => ("", Vec::new()),
    }
}

impl fmt::Display for Topic {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// A message type that belongs to exactly one topic.
pub trait TopicMessage: Serialize + DeserializeOwned {
    /// The topic this message is recorded on.
    const TOPIC: Topic;
}

type Prop = (&'static str, Value, &'static str);

fn num() -> Value {
    json!({"type": "number"})
}
/// Marks a property as optional: it is left out of `required` (the marker is removed).
fn optional(mut schema: Value) -> Value {
    if let Value::Object(map) = &mut schema {
        map.insert(OPTIONAL.into(), Value::Bool(true));
    }
    schema
}
const OPTIONAL: &str = "x-optional";
fn int() -> Value {
    json!({"type": "integer", "minimum": 0})
}
fn boolean() -> Value {
    json!({"type": "boolean"})
}
fn string() -> Value {
    json!({"type": "string"})
}
fn array(items: Value) -> Value {
    json!({"type": "array", "items": items})
}
fn fixed_array(items: Value, len: usize) -> Value {
    json!({"type": "array", "items": items, "minItems": len, "maxItems": len})
}
fn lines_schema() -> Value {
    let code = || {
        json!({"type": "integer", "enum": [0, 1, 2],
               "description": "0 = low (-p0, open), 1 = high (+p0, closed), 2 = vented (0)"})
    };
    json!({
        "type": "object",
        "properties": {"v1_state": code(), "c_state": code(), "v2_state": code()},
        "required": ["v1_state", "c_state", "v2_state"],
        "additionalProperties": false
    })
}

fn object_schema(title: &str, description: &str, props: &[Prop]) -> Value {
    let mut properties = serde_json::Map::new();
    let mut required = Vec::new();
    for (name, schema, doc) in props {
        let mut schema = schema.clone();
        if let Value::Object(map) = &mut schema {
            if map.remove(OPTIONAL).is_none() {
                required.push(*name);
            }
            map.entry("description")
                .or_insert_with(|| Value::String((*doc).to_string()));
        }
        properties.insert((*name).to_string(), schema);
    }
    json!({
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": title,
        "description": description,
        "type": "object",
        "properties": properties,
        "required": required,
        "additionalProperties": false
    })
}

/// Foxglove's `foxglove.Log` schema (JSON), as Foxglove and Lichtblick expect it for
/// their log panels: `timestamp` {sec, nsec} on the wall clock, `level` 1 debug … 5 fatal.
fn foxglove_log_schema() -> Value {
    json!({
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": "foxglove.Log",
        "description": "A log message",
        "type": "object",
        "properties": {
            "timestamp": {
                "type": "object",
                "title": "time",
                "description": "Timestamp of the log message (wall clock)",
                "properties": {
                    "sec": {"type": "integer", "minimum": 0},
                    "nsec": {"type": "integer", "minimum": 0, "maximum": 999_999_999}
                },
                "required": ["sec", "nsec"]
            },
            "level": {
                "title": "foxglove.LogLevel",
                "description": "Log level: 0 unknown, 1 debug, 2 info, 3 warning, 4 error, 5 fatal",
                "type": "integer",
                "enum": [0, 1, 2, 3, 4, 5]
            },
            "message": {"type": "string", "description": "Log message"},
            "name": {"type": "string", "description": "Process or node name"},
            "file": {"type": "string", "description": "Filename"},
            "line": {"type": "integer", "minimum": 0, "description": "Line number in the file"}
        },
        "required": ["timestamp", "level", "message", "name", "file", "line"]
    })
}

fn nan() -> f64 {
    f64::NAN
}

/// Deserializes an `f64` that may have been written as `null` (non-finite) into NaN.
fn f64_or_nan<'de, D: Deserializer<'de>>(d: D) -> Result<f64, D::Error> {
    Ok(Option::<f64>::deserialize(d)?.unwrap_or(f64::NAN))
}

fn vec_f64_or_nan<'de, D: Deserializer<'de>>(d: D) -> Result<Vec<f64>, D::Error> {
    let v = Vec::<Option<f64>>::deserialize(d)?;
    Ok(v.into_iter().map(|x| x.unwrap_or(f64::NAN)).collect())
}

fn arr3_f64_or_nan<'de, D: Deserializer<'de>>(d: D) -> Result<[f64; 3], D::Error> {
    let v = <[Option<f64>; 3]>::deserialize(d)?;
    Ok(v.map(|x| x.unwrap_or(f64::NAN)))
}

/// `/unit/raw_batch`: raw ADC counts at full rate, as batched by the unit.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RawBatch {
    /// Run time of the first sample, s (NaN in recordings of format 1).
    #[serde(default = "nan", deserialize_with = "f64_or_nan")]
    pub t_s: f64,
    /// Unit time of the first sample of the first channel, µs.
    pub t0_us: u64,
    /// Time between consecutive samples of one channel, µs.
    pub dt_us: u32,
    /// Batch counter from the unit (+1 per batch, wrapping).
    pub sequence: u32,
    /// Number of interleaved channels.
    pub channel_count: u8,
    /// Raw ADC counts, interleaved in ascending channel order.
    pub counts: Vec<u16>,
}

impl From<&SampleBatch> for RawBatch {
    /// The batch with `t_s` NaN: the caller maps the unit time to run time.
    fn from(batch: &SampleBatch) -> Self {
        RawBatch {
            t_s: f64::NAN,
            t0_us: batch.t_first_us.as_us(),
            dt_us: batch.sample_period_us,
            sequence: batch.sequence,
            channel_count: batch.channel_count,
            counts: batch.counts.as_slice().to_vec(),
        }
    }
}

/// `/signal/volts`: decimated sensor voltages, one message per sample.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SignalVolts {
    /// Host time since run start, s.
    #[serde(deserialize_with = "f64_or_nan")]
    pub t_s: f64,
    /// Voltage per enabled ADC channel in ascending channel order, V.
    #[serde(deserialize_with = "vec_f64_or_nan")]
    pub volts: Vec<f64>,
}

/// `/signal/delta_p`: membrane sensor pressures and ΔP = P_a − P_b.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DeltaP {
    /// Host time since run start, s.
    #[serde(deserialize_with = "f64_or_nan")]
    pub t_s: f64,
    /// Gauge pressure at sensor a (upstream), Pa.
    #[serde(deserialize_with = "f64_or_nan")]
    pub p_a_pa: f64,
    /// Gauge pressure at sensor b (downstream), Pa.
    #[serde(deserialize_with = "f64_or_nan")]
    pub p_b_pa: f64,
    /// `p_a_pa − p_b_pa`, Pa.
    #[serde(deserialize_with = "f64_or_nan")]
    pub delta_p_pa: f64,
}

/// `/signal/q_measured`: flow measured from ΔP.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct QMeasured {
    /// Host time since run start, s.
    #[serde(deserialize_with = "f64_or_nan")]
    pub t_s: f64,
    /// Flow, µL/s (mm³/s); `None` (omitted) until Q_av is known.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub q_ul_s: Option<f64>,
    /// True once scaled by a Q_av calibration.
    pub calibrated: bool,
}

/// `/model/q`: the model's flow at the ports and per membrane, µL/s.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ModelQ {
    /// Model time since run start, s.
    #[serde(deserialize_with = "f64_or_nan")]
    pub t_s: f64,
    /// Flow routed to the outlet, µL/s.
    #[serde(deserialize_with = "f64_or_nan")]
    pub q_out_ul_s: f64,
    /// Flow routed to the inlet, µL/s.
    #[serde(deserialize_with = "f64_or_nan")]
    pub q_in_ul_s: f64,
    /// Flow displaced by membrane V1, µL/s.
    #[serde(deserialize_with = "f64_or_nan")]
    pub q_v1_ul_s: f64,
    /// Flow displaced by the chamber membrane C, µL/s.
    #[serde(deserialize_with = "f64_or_nan")]
    pub q_c_ul_s: f64,
    /// Flow displaced by membrane V2, µL/s.
    #[serde(deserialize_with = "f64_or_nan")]
    pub q_v2_ul_s: f64,
}

/// `/lines/pressure`: pneumatic line pressures `[V1, C, V2]`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LinePressures {
    /// Host time since run start, s.
    #[serde(deserialize_with = "f64_or_nan")]
    pub t_s: f64,
    /// Measured gauge pressure per line, kPa; `None` (omitted) where the line sensors
    /// are not fitted.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub measured_kpa: Option<[f64; 3]>,
    /// Modelled gauge pressure per line, kPa.
    #[serde(deserialize_with = "arr3_f64_or_nan")]
    pub model_kpa: [f64; 3],
}

/// The three line states as wire codes (0 = low/−p0, 1 = high/+p0, 2 = vented), numeric so
/// that viewers can plot them.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LineCodes {
    /// Line V1 state code.
    pub v1_state: u8,
    /// Line C state code.
    pub c_state: u8,
    /// Line V2 state code.
    pub v2_state: u8,
}

impl From<LineStates> for LineCodes {
    fn from(lines: LineStates) -> Self {
        LineCodes {
            v1_state: lines.v1.code(),
            c_state: lines.c.code(),
            v2_state: lines.v2.code(),
        }
    }
}

impl LineCodes {
    /// The protocol line states, `None` if a code is not 0, 1 or 2.
    pub fn to_line_states(self) -> Option<LineStates> {
        Some(LineStates {
            v1: LineState::from_code(self.v1_state)?,
            c: LineState::from_code(self.c_state)?,
            v2: LineState::from_code(self.v2_state)?,
        })
    }
}

/// `/unit/step`: a step edge applied by the unit.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct UnitStep {
    /// Run time of the edge, s (NaN in recordings of format 1).
    #[serde(default = "nan", deserialize_with = "f64_or_nan")]
    pub t_s: f64,
    /// Unit time at which the valve outputs changed, µs.
    pub t_unit_us: u64,
    /// Index into the sequence table (0-based).
    pub step_index: u8,
    /// Cycle number since start (0-based).
    pub cycle_index: u32,
    /// Line states from this edge on.
    pub lines: LineCodes,
}

/// `/balance/reading`: one balance reading.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BalanceReading {
    /// Host time since run start at which the line was received, s.
    #[serde(deserialize_with = "f64_or_nan")]
    pub t_s: f64,
    /// Mass, g.
    #[serde(deserialize_with = "f64_or_nan")]
    pub mass_g: f64,
    /// The balance marked the reading stable.
    pub stable: bool,
    /// The line as received, without its terminator.
    pub raw_line: String,
}

/// `/unit/status`: unit status.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct UnitStatus {
    /// Host time since run start at reception, s.
    #[serde(deserialize_with = "f64_or_nan")]
    pub t_s: f64,
    /// Unit time when the status was made, µs.
    pub t_unit_us: u64,
    /// Run state wire value (0 Unconfigured … 4 Vented).
    pub state_code: u8,
    /// Run state name.
    pub state: String,
    /// Counter of the heartbeat being answered.
    pub heartbeat_counter: u32,
    /// Scheduled line commands still queued on the unit.
    pub queued_commands: u8,
}

impl UnitStatus {
    /// Builds the record from a protocol status.
    pub fn new(
        t_s: f64,
        t_unit_us: u64,
        state: RunState,
        heartbeat_counter: u32,
        queued_commands: u8,
    ) -> Self {
        UnitStatus {
            t_s,
            t_unit_us,
            state_code: state as u8,
            state: format!("{state:?}"),
            heartbeat_counter,
            queued_commands,
        }
    }
}

/// `/unit/fault`: a fault reported by the unit.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct UnitFault {
    /// Host time since run start at reception, s.
    #[serde(deserialize_with = "f64_or_nan")]
    pub t_s: f64,
    /// Unit time of the fault, µs.
    pub t_unit_us: u64,
    /// Fault code wire value.
    pub code_index: u8,
    /// Fault code name.
    pub code: String,
    /// Code-specific detail.
    pub detail: u8,
}

impl UnitFault {
    /// Builds the record from a protocol fault.
    pub fn new(t_s: f64, t_unit_us: u64, code: FaultCode, detail: u8) -> Self {
        UnitFault {
            t_s,
            t_unit_us,
            code_index: code as u8,
            code: format!("{code:?}"),
            detail,
        }
    }
}

/// `/link/stats`: link counters since the link was opened.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LinkStats {
    /// Host time since run start, s.
    #[serde(deserialize_with = "f64_or_nan")]
    pub t_s: f64,
    /// Messages decoded (count).
    pub messages: u64,
    /// Frames dropped for a bad checksum (count).
    pub crc_errors: u64,
    /// Frames dropped for bad framing or content (count).
    pub decode_errors: u64,
    /// Messages dropped for lack of queue space (count).
    pub dropped: u64,
    /// Of `decode_errors`, frames dropped for their framing (count; 0 in recordings made
    /// before it was recorded).
    #[serde(default)]
    pub framing_errors: u64,
    /// Serial: bytes of dropped frames; CAN: malformed adapter input (count).
    #[serde(default)]
    pub garbage_units: u64,
    /// Serial: bytes received; CAN: frames received (count).
    #[serde(default)]
    pub rx_units: u64,
}

/// `/link/gap`: the link was lost, or came back after a loss.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LinkGap {
    /// Run time of the event, s.
    #[serde(deserialize_with = "f64_or_nan")]
    pub t_s: f64,
    /// `"lost"` or `"resumed"`.
    pub event: String,
    /// Why the link was lost (empty for resumed).
    pub reason: String,
    /// Run time of the last sample before the loss, s.
    #[serde(deserialize_with = "f64_or_nan")]
    pub t_lost_s: f64,
    /// Run time from the last sample before the loss to the restart edge, s.
    #[serde(deserialize_with = "f64_or_nan")]
    pub gap_s: f64,
    /// Host wall-clock time from the loss to the reconnection, s.
    #[serde(deserialize_with = "f64_or_nan")]
    pub wall_gap_s: f64,
    /// Connection attempts until the link came back.
    pub attempts: u32,
    /// The unit's clock restarted across the gap.
    pub unit_clock_reset: bool,
}

impl LinkGap {
    /// The `event` of a loss.
    pub const LOST: &'static str = "lost";
    /// The `event` of a reconnection.
    pub const RESUMED: &'static str = "resumed";
}

/// `/run/summary`: the outcome of the run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RunSummary {
    /// Host time since run start at the end, s.
    #[serde(deserialize_with = "f64_or_nan")]
    pub t_s: f64,
    /// Duration of the sequence, s.
    #[serde(deserialize_with = "f64_or_nan")]
    pub duration_s: f64,
    /// Whole pump cycles completed.
    pub cycles_completed: u64,
    /// How the run ended: `completed`, `cancelled`, `fault`, `error`.
    pub outcome: String,
    /// Average flow from the balance or given by hand, µL/s (omitted when unknown).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub q_av_measured_ul_s: Option<f64>,
    /// Average flow predicted by the model, µL/s (omitted when unknown).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub q_av_model_ul_s: Option<f64>,
}

/// `/cycle/qav`: Q_av over one completed steady cycle, measured and modelled (for drift
/// over hours: `plot --trend`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CycleQav {
    /// Run time of the cycle's end, s.
    #[serde(deserialize_with = "f64_or_nan")]
    pub t_s: f64,
    /// The cycle's index.
    pub cycle_index: u32,
    /// Run time of the cycle's start, s.
    #[serde(deserialize_with = "f64_or_nan")]
    pub t_start_s: f64,
    /// Run time of the cycle's end, s.
    #[serde(deserialize_with = "f64_or_nan")]
    pub t_end_s: f64,
    /// Samples in the cycle.
    pub samples: u64,
    /// Mean calibrated Q(t) over the cycle ÷ the mean factor, µL/s (omitted while
    /// uncalibrated).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub q_av_measured_ul_s: Option<f64>,
    /// The balance's Q_av so far (or the one given), µL/s (omitted while unknown).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub q_av_balance_ul_s: Option<f64>,
    /// The model's outlet volume over the cycle ÷ its duration, µL/s.
    #[serde(deserialize_with = "f64_or_nan")]
    pub q_av_model_ul_s: f64,
    /// Measured − model, µL/s (omitted with the measured one).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub residual_ul_s: Option<f64>,
}

/// `/plan/segment`: a segment of an experiment plan starts (`run --plan`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PlanSegment {
    /// Run time of the segment's warm-up edge, s.
    #[serde(deserialize_with = "f64_or_nan")]
    pub t_s: f64,
    /// Index in the plan, from 0.
    pub index: u32,
    /// Segments in the plan.
    pub count: u32,
    /// p0, kPa.
    #[serde(deserialize_with = "f64_or_nan")]
    pub p0_kpa: f64,
    /// f, Hz.
    #[serde(deserialize_with = "f64_or_nan")]
    pub f_hz: f64,
    /// Steps per cycle.
    pub steps: u32,
    /// Cycles left out of the averages after the warm-up period.
    pub settle_cycles: u32,
    /// Cycles averaged over.
    pub cycles: u32,
    /// The flow-rate setpoint, µL/s (omitted at a fixed f).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub target_q_ul_s: Option<f64>,
    /// Run time of the start, s.
    #[serde(deserialize_with = "f64_or_nan")]
    pub t_start_s: f64,
    /// Run time of the planned end, s.
    #[serde(deserialize_with = "f64_or_nan")]
    pub t_end_s: f64,
}

/// `/plan/result`: a segment's results at its end (also the summary's `segments` rows).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PlanResult {
    /// Run time of the end, s.
    #[serde(deserialize_with = "f64_or_nan")]
    pub t_s: f64,
    /// Index in the plan, from 0.
    pub index: u32,
    /// p0, kPa.
    #[serde(deserialize_with = "f64_or_nan")]
    pub p0_kpa: f64,
    /// f, Hz.
    #[serde(deserialize_with = "f64_or_nan")]
    pub f_hz: f64,
    /// Run time of the start, s.
    #[serde(deserialize_with = "f64_or_nan")]
    pub t_start_s: f64,
    /// Run time of the end (the last sample), s.
    #[serde(deserialize_with = "f64_or_nan")]
    pub t_end_s: f64,
    /// Run time from which the segment is steady, s.
    #[serde(deserialize_with = "f64_or_nan")]
    pub steady_from_s: f64,
    /// Steady whole cycles averaged over.
    pub cycles: u64,
    /// Steady whole cycles planned.
    pub cycles_planned: u32,
    /// Whether all the planned cycles ran.
    pub completed: bool,
    /// How the segment ended ([`SegmentStatus`]).
    #[serde(default)]
    pub status: SegmentStatus,
    /// Q_av from the balance over the steady part, µL/s.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub q_av_balance_ul_s: Option<f64>,
    /// Its standard error, µL/s.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub q_av_balance_stderr_ul_s: Option<f64>,
    /// Q_av measured over the steady whole cycles, µL/s.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub q_av_measured_ul_s: Option<f64>,
    /// Q_av of the live model over the same cycles, µL/s.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub q_av_model_ul_s: Option<f64>,
    /// RMS of measured − model, µL/s.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub q_rms_diff_ul_s: Option<f64>,
}

/// How a plan's segment ended (`/plan/result`'s and the summary's `status`). Derived from
/// the recorded inputs alone, so that `replay` gives the same.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum SegmentStatus {
    /// It ran every planned steady cycle.
    #[default]
    Completed,
    /// It ran its planned length, but fewer steady cycles than planned (a link gap left
    /// some out).
    Incomplete,
    /// The run ended while it ran, before its planned end (a signal, a lost link, an
    /// error).
    Interrupted,
    /// The run ended before it began (a row of the run's summary only, with no times and
    /// no Q_av).
    NotStarted,
    /// It is running (a summary taken during the run: the progress, the live page).
    Running,
}

impl SegmentStatus {
    /// Its name, as in the JSON.
    pub fn name(self) -> &'static str {
        match self {
            SegmentStatus::Completed => "completed",
            SegmentStatus::Incomplete => "incomplete",
            SegmentStatus::Interrupted => "interrupted",
            SegmentStatus::NotStarted => "not_started",
            SegmentStatus::Running => "running",
        }
    }
}

/// `/setpoint`: the setpoint's controller after a trim segment.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SetpointState {
    /// Run time, s.
    #[serde(deserialize_with = "f64_or_nan")]
    pub t_s: f64,
    /// The trim segment.
    pub index: u32,
    /// The setpoint, µL/s.
    #[serde(deserialize_with = "f64_or_nan")]
    pub target_q_ul_s: f64,
    /// f of the segment, Hz.
    #[serde(deserialize_with = "f64_or_nan")]
    pub f_hz: f64,
    /// The feed-forward f, Hz.
    #[serde(deserialize_with = "f64_or_nan")]
    pub f_ff_hz: f64,
    /// The balance's Q_av over the steady part, µL/s.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub q_av_ul_s: Option<f64>,
    /// Its standard error, µL/s.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub q_av_stderr_ul_s: Option<f64>,
    /// Target − Q_av, µL/s.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub error_ul_s: Option<f64>,
    /// Error ÷ target.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub error_fraction: Option<f64>,
    /// f of the next trim segment, Hz.
    #[serde(deserialize_with = "f64_or_nan")]
    pub next_f_hz: f64,
    /// Bounded or clamped.
    pub limited: bool,
    /// Within the tolerance.
    pub settled: bool,
}

/// The recording format written by this version (in the `versions` metadata as
/// `recording_format`). Raised whenever a topic's fields or the time base change;
/// 2: one time base (wall-clock log times, run time `t_s` on every topic), `/log`,
/// absent values omitted. 3: the core's inputs (steps, raw batches, balance readings, link
/// gaps) are logged on the recording's clock, strictly increasing in the order the core
/// took them; the time a message is about is its publish time (start + `t_s`), which is
/// its log time but for an input recorded after a later one (a balance reading, a batch
/// after a step event), logged 1 ns after it. A reader of a format-2 file keeps file order
/// for the core (its log times do not give it).
pub const RECORDING_FORMAT: u32 = 3;

/// A `foxglove.Log` time: seconds and nanoseconds since the Unix epoch.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct FoxgloveTime {
    /// Whole seconds.
    pub sec: u64,
    /// Nanoseconds, 0 ..= 999,999,999.
    pub nsec: u32,
}

impl FoxgloveTime {
    /// From Unix nanoseconds.
    pub fn from_unix_ns(ns: u64) -> Self {
        FoxgloveTime {
            sec: ns / 1_000_000_000,
            nsec: (ns % 1_000_000_000) as u32,
        }
    }

    /// As Unix nanoseconds (saturating).
    pub fn unix_ns(self) -> u64 {
        self.sec
            .saturating_mul(1_000_000_000)
            .saturating_add(u64::from(self.nsec))
    }
}

/// `/log`: one line the run printed, in Foxglove's `foxglove.Log` form.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct FoxgloveLog {
    /// Wall-clock time of the line (= the message's log time).
    pub timestamp: FoxgloveTime,
    /// 1 debug, 2 info, 3 warning, 4 error, 5 fatal.
    pub level: u8,
    /// The line.
    pub message: String,
    /// Who said it (`pumpbench.session`, `pumpbench.core`, …).
    pub name: String,
    /// Source file (empty: not recorded).
    pub file: String,
    /// Source line (0: not recorded).
    pub line: u32,
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A message of `schema` with every property present: numbers 1.25, integers their
    /// first enum value or minimum (else 1), strings their first enum value (else "x"),
    /// arrays of `minItems` (at least one) items.
    fn example_of(schema: &Value) -> Value {
        if let Some(first) = schema.get("enum").and_then(|e| e.get(0)) {
            return first.clone();
        }
        match schema.get("type").and_then(Value::as_str) {
            Some("object") => {
                let mut m = serde_json::Map::new();
                for (k, v) in schema["properties"].as_object().expect("properties") {
                    m.insert(k.clone(), example_of(v));
                }
                Value::Object(m)
            }
            Some("array") => {
                let n = schema
                    .get("minItems")
                    .and_then(Value::as_u64)
                    .unwrap_or(1)
                    .max(1);
                Value::Array((0..n).map(|_| example_of(&schema["items"])).collect())
            }
            Some("number") => json!(1.25),
            Some("integer") => json!(schema.get("minimum").and_then(Value::as_u64).unwrap_or(1)),
            Some("boolean") => json!(true),
            Some("string") => json!("x"),
            other => panic!("no example for a schema of type {other:?}: {schema}"),
        }
    }

    #[test]
    fn every_schema_matches_its_message_type() {
        for topic in Topic::ALL {
            let schema = topic.json_schema();
            let full = example_of(&schema);
            // Every property decodes into the type (which denies unknown fields) and comes
            // back unchanged: the schema has no property the type lacks, and no type that
            // the field refuses.
            let back = topic
                .reencode(full.clone())
                .unwrap_or_else(|e| panic!("{topic}: {e}: {full}"));
            assert_eq!(back, full, "{topic}");
            // A required property is always written by the type (it refuses a message
            // without it, or fills it in: old recordings lack some); an optional one may be
            // left out.
            let required: Vec<&str> = schema["required"]
                .as_array()
                .map(|r| r.iter().filter_map(Value::as_str).collect())
                .unwrap_or_default();
            for name in schema["properties"].as_object().unwrap().keys() {
                let mut without = full.clone();
                without.as_object_mut().unwrap().remove(name);
                let decoded = topic.reencode(without);
                if required.contains(&name.as_str()) {
                    let written = decoded.map(|v| v.get(name).is_some());
                    assert!(
                        !matches!(written, Ok(false)),
                        "{topic}: {name} is required by the schema, but the type may leave it out"
                    );
                } else {
                    assert!(
                        decoded.is_ok(),
                        "{topic}: {name} is optional in the schema only"
                    );
                }
            }
        }
    }

    #[test]
    fn a_type_field_missing_from_the_schema_is_caught() {
        // The check above sees a field the schema lacks: the example without it does not
        // decode (the field is required by the type), so the schema must list it.
        let mut schema = Topic::SignalDeltaP.json_schema();
        schema["properties"]
            .as_object_mut()
            .unwrap()
            .remove("p_b_pa");
        let example = example_of(&schema);
        assert!(Topic::SignalDeltaP.reencode(example).is_err());
    }

    /// Checks `value` against the subset of JSON Schema our schemas use.
    fn check(schema: &Value, value: &Value, path: &str) -> Result<(), String> {
        let types: Vec<&str> = match schema.get("type") {
            Some(Value::String(t)) => vec![t.as_str()],
            Some(Value::Array(ts)) => ts.iter().filter_map(Value::as_str).collect(),
            _ => return Err(format!("{path}: schema without type")),
        };
        let ok = types.iter().any(|t| match *t {
            "number" => value.is_number(),
            "integer" => value.is_u64(),
            "boolean" => value.is_boolean(),
            "string" => value.is_string(),
            "null" => value.is_null(),
            "array" => value.is_array(),
            "object" => value.is_object(),
            _ => false,
        });
        if !ok {
            return Err(format!("{path}: {value} is not {types:?}"));
        }
        if let (Some(items), Some(arr)) = (schema.get("items"), value.as_array()) {
            for (i, v) in arr.iter().enumerate() {
                check(items, v, &format!("{path}[{i}]"))?;
            }
            if let Some(n) = schema.get("minItems").and_then(Value::as_u64) {
                if (arr.len() as u64) < n {
                    return Err(format!("{path}: fewer than {n} items"));
                }
            }
        }
        if let (Some(Value::Object(props)), Some(obj)) =
            (schema.get("properties"), value.as_object())
        {
            for (k, v) in obj {
                let sub = props
                    .get(k)
                    .ok_or_else(|| format!("{path}.{k}: not in schema"))?;
                check(sub, v, &format!("{path}.{k}"))?;
            }
            for r in schema["required"].as_array().into_iter().flatten() {
                if !obj.contains_key(r.as_str().unwrap_or_default()) {
                    return Err(format!("{path}.{r}: required"));
                }
            }
        }
        Ok(())
    }

    fn check_msg<M: TopicMessage + fmt::Debug + PartialEq>(msg: M) {
        let value = serde_json::to_value(&msg).unwrap();
        let schema = M::TOPIC.json_schema();
        check(&schema, &value, M::TOPIC.name()).unwrap();
        let back: M = serde_json::from_value(value).unwrap();
        assert_eq!(back, msg);
    }

    #[test]
    fn every_message_matches_its_schema_and_round_trips() {
        check_msg(RawBatch {
            t_s: -0.25,
            t0_us: 1_000_000,
            dt_us: 1000,
            sequence: 7,
            channel_count: 2,
            counts: vec![1, 4095, 2, 3],
        });
        check_msg(SignalVolts {
            t_s: 0.5,
            volts: vec![0.5, 4.5, 1.25],
        });
        check_msg(DeltaP {
            t_s: 0.5,
            p_a_pa: 100.0,
            p_b_pa: -3.5,
            delta_p_pa: 103.5,
        });
        check_msg(QMeasured {
            t_s: 1.0,
            q_ul_s: Some(0.25),
            calibrated: true,
        });
        check_msg(QMeasured {
            t_s: -1.0,
            q_ul_s: None,
            calibrated: false,
        });
        check_msg(ModelQ {
            t_s: 1.0,
            q_out_ul_s: 1.0,
            q_in_ul_s: -0.5,
            q_v1_ul_s: 0.1,
            q_c_ul_s: 0.2,
            q_v2_ul_s: 0.3,
        });
        check_msg(LinePressures {
            t_s: 2.0,
            measured_kpa: Some([1.0, 2.0, 3.0]),
            model_kpa: [-1.0, 0.0, 1.0],
        });
        check_msg(LinePressures {
            t_s: 2.0,
            measured_kpa: None,
            model_kpa: [-1.0, 0.0, 1.0],
        });
        check_msg(UnitStep {
            t_s: 0.0,
            t_unit_us: 5,
            step_index: 3,
            cycle_index: 9,
            lines: LineCodes::from(LineStates::VENTED),
        });
        check_msg(BalanceReading {
            t_s: 3.0,
            mass_g: 12.345,
            stable: false,
            raw_line: "   12.345 g  ?".into(),
        });
        check_msg(UnitStatus::new(1.0, 2, RunState::Running, 3, 4));
        check_msg(UnitFault::new(1.0, 2, FaultCode::OverPressure, 1));
        check_msg(LinkStats {
            t_s: 1.0,
            messages: 10,
            crc_errors: 1,
            decode_errors: 2,
            dropped: 3,
            framing_errors: 1,
            garbage_units: 17,
            rx_units: 4096,
        });
        check_msg(RunSummary {
            t_s: 60.0,
            duration_s: 59.0,
            cycles_completed: 12,
            outcome: "completed".into(),
            q_av_measured_ul_s: Some(0.1),
            q_av_model_ul_s: None,
        });
        check_msg(LinkGap {
            t_s: 4.5,
            event: LinkGap::RESUMED.into(),
            reason: String::new(),
            t_lost_s: 2.0,
            gap_s: 2.5,
            wall_gap_s: 2.4,
            attempts: 3,
            unit_clock_reset: true,
        });
        check_msg(CycleQav {
            t_s: 7.2,
            cycle_index: 4,
            t_start_s: 6.0,
            t_end_s: 7.2,
            samples: 1200,
            q_av_measured_ul_s: Some(0.31),
            q_av_balance_ul_s: Some(0.3),
            q_av_model_ul_s: 0.29,
            residual_ul_s: Some(0.02),
        });
        check_msg(CycleQav {
            t_s: 2.4,
            cycle_index: 1,
            t_start_s: 1.2,
            t_end_s: 2.4,
            samples: 1200,
            q_av_measured_ul_s: None,
            q_av_balance_ul_s: None,
            q_av_model_ul_s: 0.29,
            residual_ul_s: None,
        });
        check_msg(PlanSegment {
            t_s: 12.0,
            index: 3,
            count: 15,
            p0_kpa: 30.0,
            f_hz: 2.0,
            steps: 6,
            settle_cycles: 2,
            cycles: 8,
            target_q_ul_s: Some(0.5),
            t_start_s: 12.0,
            t_end_s: 45.0,
        });
        check_msg(PlanResult {
            t_s: 45.0,
            index: 3,
            p0_kpa: 30.0,
            f_hz: 2.0,
            t_start_s: 12.0,
            t_end_s: 45.0,
            steady_from_s: 21.0,
            cycles: 8,
            cycles_planned: 8,
            completed: true,
            status: SegmentStatus::Completed,
            q_av_balance_ul_s: Some(0.4),
            q_av_balance_stderr_ul_s: Some(0.001),
            q_av_measured_ul_s: Some(0.41),
            q_av_model_ul_s: Some(0.39),
            q_rms_diff_ul_s: Some(0.05),
        });
        check_msg(PlanResult {
            t_s: 45.0,
            index: 0,
            p0_kpa: 30.0,
            f_hz: 2.0,
            t_start_s: 12.0,
            t_end_s: 14.0,
            steady_from_s: 21.0,
            cycles: 0,
            cycles_planned: 8,
            completed: false,
            status: SegmentStatus::Interrupted,
            q_av_balance_ul_s: None,
            q_av_balance_stderr_ul_s: None,
            q_av_measured_ul_s: None,
            q_av_model_ul_s: None,
            q_rms_diff_ul_s: None,
        });
        check_msg(SetpointState {
            t_s: 30.0,
            index: 1,
            target_q_ul_s: 0.5,
            f_hz: 6.0,
            f_ff_hz: 5.5,
            q_av_ul_s: Some(0.49),
            q_av_stderr_ul_s: Some(0.002),
            error_ul_s: Some(0.01),
            error_fraction: Some(0.02),
            next_f_hz: 6.1,
            limited: false,
            settled: true,
        });
        check_msg(SetpointState {
            t_s: 30.0,
            index: 0,
            target_q_ul_s: 0.5,
            f_hz: 6.0,
            f_ff_hz: 6.0,
            q_av_ul_s: None,
            q_av_stderr_ul_s: None,
            error_ul_s: None,
            error_fraction: None,
            next_f_hz: 6.0,
            limited: false,
            settled: false,
        });
        check_msg(FoxgloveLog {
            timestamp: FoxgloveTime::from_unix_ns(1_765_800_000_123_456_789),
            level: 3,
            message: "link lost".into(),
            name: "pumpbench.session".into(),
            file: String::new(),
            line: 0,
        });
    }

    #[test]
    fn no_schema_uses_a_type_array_or_null() {
        fn walk(v: &Value, path: &str) {
            match v {
                Value::Object(m) => {
                    if let Some(t) = m.get("type") {
                        assert!(t.is_string(), "{path}: type {t} is not one string");
                        assert_ne!(t, "null", "{path}");
                    }
                    assert!(!m.contains_key(OPTIONAL), "{path}: marker left in");
                    for (k, sub) in m {
                        walk(sub, &format!("{path}.{k}"));
                    }
                }
                Value::Array(a) => a.iter().for_each(|x| walk(x, path)),
                _ => {}
            }
        }
        for t in Topic::ALL {
            walk(&t.json_schema(), t.name());
        }
    }

    #[test]
    fn absent_values_are_omitted_and_old_nulls_read_as_nan() {
        let msg = QMeasured {
            t_s: 1.0,
            q_ul_s: None,
            calibrated: false,
        };
        let text = serde_json::to_string(&msg).unwrap();
        assert!(!text.contains("null") && !text.contains("q_ul_s"), "{text}");
        let back: LinePressures =
            serde_json::from_str(r#"{"t_s":1.0,"model_kpa":[null,1.0,2.0]}"#).unwrap();
        assert!(back.model_kpa[0].is_nan() && back.measured_kpa.is_none());
    }

    #[test]
    fn topic_names_are_unique_and_resolve() {
        for (i, t) in Topic::ALL.into_iter().enumerate() {
            assert_eq!(t.index(), i);
            assert_eq!(Topic::from_name(t.name()), Some(t));
            assert!(t.json_schema()["properties"].is_object());
        }
        assert_eq!(Topic::from_name("/nope"), None);
    }

    #[test]
    fn line_codes_round_trip_protocol_states() {
        let lines = LineStates {
            v1: LineState::Low,
            c: LineState::High,
            v2: LineState::Vented,
        };
        let codes = LineCodes::from(lines);
        assert_eq!((codes.v1_state, codes.c_state, codes.v2_state), (0, 1, 2));
        assert_eq!(codes.to_line_states(), Some(lines));
        let bad = LineCodes {
            v1_state: 3,
            ..codes
        };
        assert_eq!(bad.to_line_states(), None);
    }
}
