//! Export of recorded topics to CSV, row by row, as a stream (one file or the parts of a
//! split set, read chunk by chunk in log-time order: memory does not grow with the
//! recording), at the recorded rate: one row per message, except `/unit/raw_batch`, which
//! becomes one row per sample time with a column per channel.
//!
//! Messages are read as generic JSON, so absent fields (e.g. `q_ul_s` of an uncalibrated
//! sample) give empty cells and topics this version does not know are exported by
//! flattening their fields. Every topic's first column is `t_run_s`, the run time, s: the
//! message's own `t_s` (per sample of a `/unit/raw_batch`: its `t_s` + k · `dt_us`), or,
//! for a message without one (`/log`, the zero reading's steps), its log time less the
//! run's start. Run times print rounded to the nanosecond (`1.209`, not
//! `1.2089999999999999`); every other number as recorded, in its shortest form that reads
//! back to the same f64. With several topics, the first column is `topic` and the others
//! are the union of the topics' columns (empty where a topic has no such column).
//!
//! Two formats: CSV ([`export_csv_set`]) and Parquet ([`export_parquet_set`]), whose
//! columns are typed (f64, i64, boolean, string; nullable), so that pandas, polars, DuckDB
//! or Spark read a folder of exports as one table.

use pumpbench_record::{salvage::ReadLimits, stream::RunStream, ReadError, Topic};
use serde_json::Value;
use std::{io::Write, path::Path};

/// The columns of a known topic: (CSV header, JSON pointer into the message).
fn known_columns(topic: &str) -> Option<Vec<(&'static str, &'static str)>> {
    let t = Topic::from_name(topic)?;
    Some(match t {
        Topic::SignalDeltaP => vec![
            ("t_s", "/t_s"),
            ("p_a_pa", "/p_a_pa"),
            ("p_b_pa", "/p_b_pa"),
            ("delta_p_pa", "/delta_p_pa"),
        ],
        Topic::SignalQMeasured => vec![
            ("t_s", "/t_s"),
            ("q_ul_s", "/q_ul_s"),
            ("calibrated", "/calibrated"),
        ],
        Topic::ModelQ => vec![
            ("t_s", "/t_s"),
            ("q_out_ul_s", "/q_out_ul_s"),
            ("q_in_ul_s", "/q_in_ul_s"),
            ("q_v1_ul_s", "/q_v1_ul_s"),
            ("q_c_ul_s", "/q_c_ul_s"),
            ("q_v2_ul_s", "/q_v2_ul_s"),
        ],
        Topic::LinesPressure => vec![
            ("t_s", "/t_s"),
            ("measured_v1_kpa", "/measured_kpa/0"),
            ("measured_c_kpa", "/measured_kpa/1"),
            ("measured_v2_kpa", "/measured_kpa/2"),
            ("model_v1_kpa", "/model_kpa/0"),
            ("model_c_kpa", "/model_kpa/1"),
            ("model_v2_kpa", "/model_kpa/2"),
        ],
        Topic::UnitStep => vec![
            ("t_s", "/t_s"),
            ("t_unit_us", "/t_unit_us"),
            ("step_index", "/step_index"),
            ("cycle_index", "/cycle_index"),
            ("v1_state", "/lines/v1_state"),
            ("c_state", "/lines/c_state"),
            ("v2_state", "/lines/v2_state"),
        ],
        Topic::BalanceReading => vec![
            ("t_s", "/t_s"),
            ("mass_g", "/mass_g"),
            ("stable", "/stable"),
            ("raw_line", "/raw_line"),
        ],
        // Optional fields have their columns even where the first records omit them.
        Topic::CycleQav => vec![
            ("t_s", "/t_s"),
            ("cycle_index", "/cycle_index"),
            ("t_start_s", "/t_start_s"),
            ("t_end_s", "/t_end_s"),
            ("samples", "/samples"),
            ("q_av_measured_ul_s", "/q_av_measured_ul_s"),
            ("q_av_balance_ul_s", "/q_av_balance_ul_s"),
            ("q_av_model_ul_s", "/q_av_model_ul_s"),
            ("residual_ul_s", "/residual_ul_s"),
        ],
        _ => return None,
    })
}

/// The run-time column every topic has, first.
pub const T_RUN: &str = "t_run_s";

/// Whether a column holds a run time (printed rounded to the nanosecond).
fn is_time(header: &str) -> bool {
    matches!(header, "t_s" | "t_start_s" | "t_end_s" | T_RUN)
}

/// A run time rounded to the nanosecond: the clock's float noise (`1.2089999999999999`)
/// goes, the value reads back within 0.5 ns.
pub fn round_ns(t_s: f64) -> f64 {
    if t_s.is_finite() && t_s.abs() < 9.0e6 {
        (t_s * 1e9).round() / 1e9
    } else {
        t_s
    }
}

/// The type of a column (Parquet's; CSV writes them as text).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Kind {
    /// f64.
    Float,
    /// i64.
    Int,
    /// Boolean.
    Bool,
    /// UTF-8 text.
    Text,
}

impl Kind {
    fn of(v: Option<&Value>) -> Kind {
        match v {
            Some(Value::Bool(_)) => Kind::Bool,
            Some(Value::String(_)) => Kind::Text,
            Some(Value::Number(n)) if n.is_i64() || n.is_u64() => Kind::Int,
            Some(Value::Array(_) | Value::Object(_)) => Kind::Text,
            // Numbers, and fields the first message leaves out (optional numbers).
            _ => Kind::Float,
        }
    }

    /// Both kinds in one column (topics that share it): numbers widen to f64, anything
    /// else to text.
    fn join(self, o: Kind) -> Kind {
        match (self, o) {
            (a, b) if a == b => a,
            (Kind::Int | Kind::Float, Kind::Int | Kind::Float) => Kind::Float,
            _ => Kind::Text,
        }
    }
}

/// How one topic becomes columns.
#[derive(Debug, Clone, PartialEq)]
enum Layout {
    /// One row per message: (header, JSON pointer).
    Fields(Vec<(String, String)>),
    /// `/unit/raw_batch`: t_unit_us, sequence, ch0_counts … per sample.
    Raw { channels: usize },
    /// `/signal/volts`: t_s, ch0_v … (one per enabled channel).
    Volts { channels: usize },
}

impl Layout {
    fn headers(&self) -> Vec<String> {
        std::iter::once(T_RUN.to_string())
            .chain(self.own_headers())
            .collect()
    }

    fn own_headers(&self) -> Vec<String> {
        match self {
            Layout::Fields(f) => f.iter().map(|(h, _)| h.clone()).collect(),
            Layout::Raw { channels } => ["t_unit_us".to_string(), "sequence".to_string()]
                .into_iter()
                .chain((0..*channels).map(|c| format!("ch{c}_counts")))
                .collect(),
            Layout::Volts { channels } => std::iter::once("t_s".to_string())
                .chain((0..*channels).map(|c| format!("ch{c}_v")))
                .collect(),
        }
    }
}

/// Flattens an unknown message into (header, pointer) pairs: nested keys joined by `_`,
/// array elements suffixed with their index.
fn flatten(prefix: &str, pointer: &str, v: &Value, out: &mut Vec<(String, String)>) {
    match v {
        Value::Object(m) => {
            for (k, x) in m {
                let name = if prefix.is_empty() {
                    k.clone()
                } else {
                    format!("{prefix}_{k}")
                };
                flatten(&name, &format!("{pointer}/{k}"), x, out);
            }
        }
        Value::Array(a) => {
            for (i, x) in a.iter().enumerate() {
                flatten(&format!("{prefix}_{i}"), &format!("{pointer}/{i}"), x, out);
            }
        }
        _ => out.push((prefix.to_string(), pointer.to_string())),
    }
}

/// The kinds of a topic's columns (as [`Layout::headers`]), from its first message.
fn kinds_from(layout: &Layout, first: &Value) -> Vec<Kind> {
    let mut k = vec![Kind::Float];
    match layout {
        Layout::Fields(f) => {
            for (h, p) in f {
                k.push(if is_time(h) {
                    Kind::Float
                } else {
                    Kind::of(first.pointer(p))
                });
            }
        }
        Layout::Raw { channels } => k.extend(std::iter::repeat_n(Kind::Int, 2 + channels)),
        Layout::Volts { channels } => k.extend(std::iter::repeat_n(Kind::Float, 1 + channels)),
    }
    k
}

fn layout_from(topic: &str, first: &Value) -> Layout {
    match topic {
        "/unit/raw_batch" => Layout::Raw {
            channels: first
                .get("channel_count")
                .and_then(Value::as_u64)
                .unwrap_or(0) as usize,
        },
        "/signal/volts" => Layout::Volts {
            channels: first
                .get("volts")
                .and_then(Value::as_array)
                .map_or(0, Vec::len),
        },
        _ => match known_columns(topic) {
            Some(c) => Layout::Fields(
                c.into_iter()
                    .map(|(h, p)| (h.to_string(), p.to_string()))
                    .collect(),
            ),
            None => {
                let mut out = Vec::new();
                flatten("", "", first, &mut out);
                Layout::Fields(out)
            }
        },
    }
}

/// What an export did.
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize)]
pub struct ExportReport {
    /// Rows written (after the header).
    pub rows: u64,
    /// Messages read per exported topic.
    pub messages: std::collections::BTreeMap<String, u64>,
    /// The file was unfinished: it ended here (bytes read, error); rows up to there were
    /// written.
    pub truncated: Option<String>,
    /// Messages that were not valid JSON objects (skipped).
    pub undecodable: u64,
    /// What was wrong with the file (None: intact): chunks skipped, run time lost.
    pub damage: Option<pumpbench_record::inputs::DamageReport>,
    /// The warning of each damaged or unfinished part (of a set), in part order.
    pub damaged_parts: Vec<String>,
}

/// Why an export failed.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum ExportError {
    /// The recording could not be opened.
    #[error(transparent)]
    Read(#[from] ReadError),
    /// None of the topics is in the recording.
    #[error("topic {topic} is not in the recording; it has: {}", have.join(", "))]
    NoSuchTopic {
        /// The topic asked for.
        topic: String,
        /// The recording's topics.
        have: Vec<String>,
    },
    /// Writing the output failed.
    #[error("writing the export: {0}")]
    Write(#[from] std::io::Error),
    /// The Parquet writer failed.
    #[error("writing the Parquet file: {0}")]
    Parquet(String),
}

fn cell(v: Option<&Value>, out: &mut String) {
    match v {
        None | Some(Value::Null) => {}
        Some(Value::Bool(b)) => out.push_str(if *b { "true" } else { "false" }),
        Some(Value::Number(n)) => out.push_str(&n.to_string()),
        Some(Value::String(s)) => {
            if s.contains([',', '"', '\n', '\r']) {
                out.push('"');
                out.push_str(&s.replace('"', "\"\""));
                out.push('"');
            } else {
                out.push_str(s);
            }
        }
        Some(other) => {
            let s = other.to_string();
            out.push('"');
            out.push_str(&s.replace('"', "\"\""));
            out.push('"');
        }
    }
}

/// Where the rows go: a CSV or a Parquet writer.
pub(crate) trait RowSink {
    /// The columns (after `topic` with several topics) and their kinds.
    fn start(&mut self, multi: bool, header: &[String], kinds: &[Kind]) -> Result<(), ExportError>;
    /// One row: its topic (with several), a value per column (None: empty).
    fn row(&mut self, topic: Option<&str>, cells: &[Option<Value>]) -> Result<(), ExportError>;
    /// After the last row.
    fn finish(&mut self) -> Result<(), ExportError>;
}

struct CsvSink<'a, W: Write> {
    out: &'a mut W,
    line: String,
}

impl<W: Write> RowSink for CsvSink<'_, W> {
    fn start(&mut self, multi: bool, header: &[String], _: &[Kind]) -> Result<(), ExportError> {
        self.line.clear();
        if multi {
            self.line.push_str("topic,");
        }
        self.line.push_str(&header.join(","));
        self.line.push('\n');
        Ok(self.out.write_all(self.line.as_bytes())?)
    }
    fn row(&mut self, topic: Option<&str>, cells: &[Option<Value>]) -> Result<(), ExportError> {
        self.line.clear();
        if let Some(t) = topic {
            self.line.push_str(t);
            self.line.push(',');
        }
        for (k, c) in cells.iter().enumerate() {
            if k > 0 {
                self.line.push(',');
            }
            cell(c.as_ref(), &mut self.line);
        }
        self.line.push('\n');
        Ok(self.out.write_all(self.line.as_bytes())?)
    }
    fn finish(&mut self) -> Result<(), ExportError> {
        Ok(self.out.flush()?)
    }
}

/// A number as f64 (None: not a number).
fn as_f64(v: Option<&Value>) -> Option<f64> {
    v.and_then(Value::as_f64)
}

/// Streams `topics` of the recording at `path` to `out` as CSV (see [`export_csv_set`]).
pub fn export_csv(
    path: &Path,
    topics: &[String],
    out: &mut impl Write,
) -> Result<ExportReport, ExportError> {
    export_csv_set(&[path.to_path_buf()], topics, out)
}

/// Streams `topics` of one run (one file, or every part of a split recording: the set is
/// checked first, see [`RunStream::open`]) to `out` as CSV: one header, then a row per
/// message in log-time order. Two passes: the first (which stops as soon as every topic
/// has been seen) fixes the columns. With several topics the first column is `topic`,
/// then every topic's columns once (a column both topics have, such as `t_s`, is shared);
/// every row has every column, empty where its topic has none.
pub fn export_csv_set(
    paths: &[std::path::PathBuf],
    topics: &[String],
    out: &mut impl Write,
) -> Result<ExportReport, ExportError> {
    let mut sink = CsvSink {
        out,
        line: String::new(),
    };
    export_set(paths, topics, &mut sink)
}

/// As [`export_csv_set`], to Parquet: the same columns, typed (f64, i64, boolean, UTF-8;
/// every column nullable), in row groups of [`crate::export_parquet::ROWS_PER_GROUP`]
/// rows, uncompressed.
pub fn export_parquet_set<W: Write + Send>(
    paths: &[std::path::PathBuf],
    topics: &[String],
    out: W,
) -> Result<ExportReport, ExportError> {
    let mut sink = crate::export_parquet::ParquetSink::new(out);
    export_set(paths, topics, &mut sink)
}

fn export_set(
    paths: &[std::path::PathBuf],
    topics: &[String],
    sink: &mut dyn RowSink,
) -> Result<ExportReport, ExportError> {
    // Pass 1: the first message of every topic.
    let mut layouts: Vec<Option<(Layout, Vec<Kind>)>> = vec![None; topics.len()];
    let mut seen_topics = std::collections::BTreeSet::new();
    let limits = ReadLimits::default();
    let mut first = RunStream::open(paths, &limits)?;
    for c in first.channels() {
        seen_topics.insert(c.topic);
    }
    while let Some(m) = first.next_message()? {
        seen_topics.insert(m.topic.clone());
        if let Some(i) = topics.iter().position(|t| *t == m.topic) {
            if layouts[i].is_none() {
                if let Ok(v) = serde_json::from_slice::<Value>(&m.data) {
                    let l = layout_from(&m.topic, &v);
                    let k = kinds_from(&l, &v);
                    layouts[i] = Some((l, k));
                }
            }
        }
        if layouts.iter().all(Option::is_some) {
            break;
        }
    }
    for c in first.channels() {
        seen_topics.insert(c.topic);
    }
    drop(first);
    for (i, t) in topics.iter().enumerate() {
        if layouts[i].is_none() && !seen_topics.contains(t) {
            return Err(ExportError::NoSuchTopic {
                topic: t.clone(),
                have: seen_topics.into_iter().collect(),
            });
        }
    }
    // A topic with a channel but no message: its known columns (or none).
    let layouts: Vec<(Layout, Vec<Kind>)> = layouts
        .into_iter()
        .zip(topics)
        .map(|(l, t)| {
            l.unwrap_or_else(|| {
                let l = layout_from(t, &Value::Null);
                let k = kinds_from(&l, &Value::Null);
                (l, k)
            })
        })
        .collect();
    let multi = topics.len() > 1;
    // The union of headers, in topic order; each topic's columns mapped into it.
    let mut header: Vec<String> = Vec::new();
    let mut kinds: Vec<Kind> = Vec::new();
    let mut maps: Vec<Vec<usize>> = Vec::new();
    for (l, k) in &layouts {
        let mut m = Vec::new();
        for (h, kind) in l.headers().into_iter().zip(k) {
            let at = match header.iter().position(|x| *x == h) {
                Some(at) => {
                    kinds[at] = kinds[at].join(*kind);
                    at
                }
                None => {
                    header.push(h.clone());
                    kinds.push(*kind);
                    header.len() - 1
                }
            };
            m.push(at);
        }
        maps.push(m);
    }
    let times: Vec<bool> = header.iter().map(|h| is_time(h)).collect();
    sink.start(multi, &header, &kinds)?;
    let mut report = ExportReport::default();
    let mut walk = RunStream::open(paths, &limits)?;
    // The run's start (Unix ns): run time of the messages without a `t_s` of their own.
    let start_ns: Option<i128> = walk
        .metadata()
        .get(pumpbench_record::METADATA_RUN_CONFIG)
        .and_then(|rc| rc.get("start_time_unix_ns"))
        .and_then(|s| s.parse::<i128>().ok());
    let mut cells: Vec<Option<Value>> = vec![None; header.len()];
    let time_value =
        |t: f64| -> Option<Value> { serde_json::Number::from_f64(round_ns(t)).map(Value::Number) };
    while let Some(m) = walk.next_message()? {
        let Some(i) = topics.iter().position(|t| *t == m.topic) else {
            continue;
        };
        *report.messages.entry(m.topic.clone()).or_default() += 1;
        let Ok(v) = serde_json::from_slice::<Value>(&m.data) else {
            report.undecodable += 1;
            continue;
        };
        let topic = multi.then_some(m.topic.as_str());
        let own_t = as_f64(v.get("t_s")).filter(|t| t.is_finite());
        let log_t = start_ns.map(|s| (i128::from(m.log_time.0) - s) as f64 * 1e-9);
        let t_run = own_t.or(log_t);
        let map = &maps[i];
        let mut emit = |cells: &mut Vec<Option<Value>>| -> Result<(), ExportError> {
            for (c, time) in cells.iter_mut().zip(&times) {
                // Run times to the nanosecond, wherever they are.
                if *time {
                    if let Some(t) = as_f64(c.as_ref()) {
                        *c = time_value(t);
                    }
                }
            }
            report.rows += 1;
            let r = sink.row(topic, cells);
            cells.iter_mut().for_each(|c| *c = None);
            r
        };
        match &layouts[i].0 {
            Layout::Fields(f) => {
                cells[map[0]] = t_run.and_then(time_value);
                for ((_, p), &col) in f.iter().zip(&map[1..]) {
                    cells[col] = v.pointer(p).cloned();
                }
                emit(&mut cells)?;
            }
            Layout::Volts { channels } => {
                cells[map[0]] = t_run.and_then(time_value);
                cells[map[1]] = v.get("t_s").cloned();
                for c in 0..*channels {
                    cells[map[2 + c]] = v.pointer(&format!("/volts/{c}")).cloned();
                }
                emit(&mut cells)?;
            }
            Layout::Raw { channels } => {
                let cc = v.get("channel_count").and_then(Value::as_u64).unwrap_or(0) as usize;
                let (Some(t0), Some(dt), Some(counts)) = (
                    v.get("t0_us").and_then(Value::as_u64),
                    v.get("dt_us").and_then(Value::as_u64),
                    v.get("counts").and_then(Value::as_array),
                ) else {
                    report.undecodable += 1;
                    continue;
                };
                if cc == 0 {
                    continue;
                }
                for (k, sample) in counts.chunks(cc).enumerate() {
                    let dt_s = (k as u64 * dt) as f64 * 1e-6;
                    cells[map[0]] = t_run.map(|t| t + dt_s).and_then(time_value);
                    cells[map[1]] = Some(Value::from(t0 + k as u64 * dt));
                    cells[map[2]] = v.get("sequence").cloned();
                    for c in 0..(*channels).min(sample.len()) {
                        cells[map[3 + c]] = Some(sample[c].clone());
                    }
                    emit(&mut cells)?;
                }
            }
        }
    }
    let damage = walk.damage();
    if !damage.is_intact() {
        let start = walk
            .metadata()
            .get(pumpbench_record::METADATA_RUN_CONFIG)
            .and_then(|rc| rc.get("start_time_unix_ns"))
            .and_then(|s| s.parse().ok())
            .unwrap_or(0u64);
        report.truncated = damage.truncated.clone();
        report.damage = Some(pumpbench_record::inputs::DamageReport::from_damage(
            &damage, start,
        ));
        report.damaged_parts = walk
            .damaged_parts()
            .into_iter()
            .map(|(p, d, kept)| {
                pumpbench_record::inputs::DamageReport::from_damage(&d, start)
                    .warning(&p.display().to_string(), kept as usize)
            })
            .collect();
    }
    sink.finish()?;
    Ok(report)
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde_json::json;

    #[test]
    fn unknown_messages_are_flattened_with_their_paths() {
        let v = json!({"t_s": 1.0, "a": {"b_kpa": 2}, "arr": [1, 2]});
        let mut out = Vec::new();
        flatten("", "", &v, &mut out);
        let names: Vec<&str> = out.iter().map(|(h, _)| h.as_str()).collect();
        assert_eq!(names, ["a_b_kpa", "arr_0", "arr_1", "t_s"]);
        assert_eq!(v.pointer(&out[2].1), Some(&json!(2)));
    }

    #[test]
    fn cells_quote_what_csv_needs_and_leave_absent_values_empty() {
        let mut s = String::new();
        cell(Some(&json!("a,\"b\"")), &mut s);
        assert_eq!(s, "\"a,\"\"b\"\"\"");
        s.clear();
        cell(None, &mut s);
        cell(Some(&Value::Null), &mut s);
        assert_eq!(s, "");
        cell(Some(&json!(true)), &mut s);
        assert_eq!(s, "true");
    }

    #[test]
    fn run_times_round_to_the_nanosecond_and_kinds_widen() {
        assert_eq!(round_ns(1.2089999999999999).to_string(), "1.209");
        assert_eq!(round_ns(-0.499_999_999_999_999_9), -0.5);
        assert_eq!(round_ns(7_199.123_456_789_4), 7_199.123_456_789);
        assert!(round_ns(f64::NAN).is_nan());
        assert_eq!(Kind::of(Some(&json!(3))), Kind::Int);
        assert_eq!(Kind::of(Some(&json!(3.5))), Kind::Float);
        assert_eq!(Kind::of(None), Kind::Float);
        assert_eq!(Kind::of(Some(&json!(true))), Kind::Bool);
        assert_eq!(Kind::Int.join(Kind::Float), Kind::Float);
        assert_eq!(Kind::Bool.join(Kind::Float), Kind::Text);
        assert_eq!(Kind::Bool.join(Kind::Bool), Kind::Bool);
    }
}
