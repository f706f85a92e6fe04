//! A recording's inputs to the host core, decoded once: `replay` feeds them to one core,
//! `fit` to one core per trial parameter set.

use crate::{
    reader::RecordedMessage,
    salvage::{salvage_bytes, Damage, ReadLimits},
    stream::{peek_metadata, RunStream},
    METADATA_RUN_CONFIG, METADATA_SPLIT,
};
use firmware_protocol::{SampleBatch, SampleCounts, UnitMicros};
use pumpbench_host_core::{
    core::{CoreConfig, CoreError, HostCore, MAX_SAMPLE_PERIOD_US, TIME_JUMP_REASON},
    events::{At, EventSink, LogLevel, LogLine, RunEvent},
    topics::{
        BalanceReading, DeltaP, FoxgloveLog, LinkGap, ModelQ, QMeasured, RawBatch, Topic, UnitStep,
    },
};
use serde::Serialize;
use std::{
    collections::BTreeMap,
    path::{Path, PathBuf},
};

/// One input of the host core, decoded from a recording.
#[derive(Debug, Clone)]
pub enum CoreInput {
    /// A step event (`/unit/step`).
    Step {
        /// Table step (≥ the table's length: a commanded edge).
        step_index: u8,
        /// Cycle counter.
        cycle_index: u32,
        /// Unit time of the edge, µs.
        t_unit_us: u64,
        /// The line states.
        lines: firmware_protocol::LineStates,
    },
    /// A batch of raw samples (`/unit/raw_batch`).
    Batch(Box<SampleBatch>),
    /// A balance reading: run time, s, and mass, kg (into the Q_av fit only).
    Balance(f64, f64),
    /// A recorded balance reading (`/balance/reading`): re-emitted and into the Q_av fit.
    Reading(BalanceReading),
    /// A recorded event passed through unchanged (`/log`, `/link/stats`).
    Passthrough(Box<RunEvent>),
    /// The link was lost (`/link/gap`, event "lost").
    Lost(String),
    /// The link came back (`/link/gap`, event "resumed"): host wall-clock gap, s, attempts.
    Restored(f64, u32),
}

/// Feeds decoded inputs to a core, in order. An input the core cannot process is an error
/// that names it (its kind, its unit or run time and its place in the inputs).
pub fn feed(
    core: &mut HostCore,
    inputs: &[CoreInput],
    sink: &mut impl EventSink,
) -> Result<(), CoreError> {
    for (i, input) in inputs.iter().enumerate() {
        feed_one(core, input, sink).map_err(|e| CoreError::At {
            input: describe(i, input),
            source: Box::new(e),
        })?;
    }
    Ok(())
}

/// How an input is named in an error: its place, kind and time.
pub fn describe(i: usize, input: &CoreInput) -> String {
    match input {
        CoreInput::Step {
            step_index,
            cycle_index,
            t_unit_us,
            ..
        } => format!(
            "input {i} (/unit/step cycle {cycle_index} step {step_index} at unit time {t_unit_us} µs)"
        ),
        CoreInput::Batch(b) => format!(
            "input {i} (/unit/raw_batch sequence {} at unit time {} µs)",
            b.sequence, b.t_first_us.0
        ),
        CoreInput::Balance(t, _) => format!("input {i} (balance reading at {t} s)"),
        CoreInput::Reading(r) => format!("input {i} (/balance/reading at {} s)", r.t_s),
        CoreInput::Passthrough(ev) => format!("input {i} (recorded event at {} s)", ev.t_s()),
        CoreInput::Lost(_) => format!("input {i} (/link/gap lost)"),
        CoreInput::Restored(..) => format!("input {i} (/link/gap resumed)"),
    }
}

/// Feeds one input to a core.
pub fn feed_one(
    core: &mut HostCore,
    input: &CoreInput,
    sink: &mut impl EventSink,
) -> Result<(), CoreError> {
    match input {
        CoreInput::Step {
            step_index,
            cycle_index,
            t_unit_us,
            lines,
        } => core.on_step(*step_index, *cycle_index, *t_unit_us, *lines, sink)?,
        CoreInput::Batch(b) => core.on_batch(b, sink)?,
        CoreInput::Balance(t_s, mass_kg) => core.on_balance(*t_s, *mass_kg, true)?,
        CoreInput::Reading(r) => {
            sink.emit(At::Run(r.t_s), RunEvent::Balance(r.clone()));
            core.on_balance(r.t_s, r.mass_g * 1e-3, r.stable)?;
        }
        CoreInput::Passthrough(ev) => sink.emit(At::Run(ev.t_s()), (**ev).clone()),
        CoreInput::Lost(reason) => core.on_link_lost(reason, sink)?,
        CoreInput::Restored(wall_gap_s, attempts) => core.on_link_restored(*wall_gap_s, *attempts),
    }
    Ok(())
}

/// Why a recording cannot be replayed.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum LoadError {
    /// The file could not be read, or a message did not decode.
    #[error(transparent)]
    Read(#[from] crate::ReadError),
    /// The core could not take an input (or could not be built).
    #[error(transparent)]
    Core(#[from] CoreError),
    /// No `run_config` metadata, or no `core_config` in it.
    #[error("{path}: no {what} (not a recording of pumpbench run?)")]
    Missing {
        /// The file.
        path: String,
        /// What is missing.
        what: &'static str,
    },
    /// `core_config` does not parse.
    #[error("{path}: bad core_config: {source}")]
    BadCoreConfig {
        /// The file.
        path: String,
        /// Why.
        source: serde_json::Error,
    },
    /// Files given as one run that are not the parts of one split recording.
    #[error("{path}: {reason}")]
    NotOneRun {
        /// The file.
        path: String,
        /// Why.
        reason: String,
    },
    /// More inputs than the memory budget allows.
    #[error("{path}: {what} exceeds the limit of {limit}")]
    Limit {
        /// The file.
        path: String,
        /// What was counted.
        what: &'static str,
        /// The limit.
        limit: u64,
    },
    /// A message holds a value the core cannot take.
    #[error("{path}: {topic} message {sequence}: {reason}")]
    BadMessage {
        /// The file.
        path: String,
        /// The topic.
        topic: &'static str,
        /// Its sequence number.
        sequence: u32,
        /// What is wrong.
        reason: &'static str,
    },
}

/// Most sample batches decoded from one recording (about 2 GiB decoded; 44 hours at
/// 1 kHz in batches of 40).
pub const MAX_BATCHES: u64 = 4 << 20;
/// Largest unit time taken from a recording, µs (2^53: exact as a double; 285 years).
pub const MAX_UNIT_TIME_US: u64 = 1 << 53;

/// A lost stretch of a damaged recording, in seconds of run time.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct LostSpan {
    /// From (null: from the start).
    pub from_s: Option<f64>,
    /// To (null: to the end).
    pub to_s: Option<f64>,
    /// Chunks skipped in it.
    pub chunks: u64,
    /// Messages skipped in it (from the file's message indexes, where they survive; 0 in a
    /// recording without message indexes, which pumpbench no longer writes).
    pub messages: u64,
}

/// What was wrong with a recording and what was left out (`replay --json`: `damage`).
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct DamageReport {
    /// The file stops early (an unfinished recording): where and why.
    pub unfinished: Option<String>,
    /// Chunks skipped (failed to decompress, CRC mismatch, did not parse).
    pub chunks_skipped: u64,
    /// Messages skipped with those chunks, or on a channel the file does not define.
    pub messages_skipped: u64,
    /// Messages that did not decode or held values out of range (left out).
    pub messages_refused: u64,
    /// Bytes of the file skipped.
    pub bytes_skipped: u64,
    /// The run-time ranges lost.
    pub lost: Vec<LostSpan>,
    /// The first problems met.
    pub problems: Vec<String>,
}

impl DamageReport {
    /// The report of `d`, with log times mapped to run time by the run's start.
    pub fn from_damage(d: &crate::salvage::Damage, start_unix_ns: u64) -> Self {
        let s = |n: pumpbench_host_core::Nanos| (n.0 as f64 - start_unix_ns as f64) * 1e-9;
        DamageReport {
            unfinished: d.truncated.clone(),
            chunks_skipped: d.chunks_skipped,
            messages_skipped: d.messages_skipped,
            messages_refused: 0,
            bytes_skipped: d.bytes_skipped,
            lost: d
                .lost
                .iter()
                .map(|l| LostSpan {
                    from_s: l.from.map(s),
                    to_s: l.to.map(s),
                    chunks: l.chunks,
                    messages: l.messages,
                })
                .collect(),
            problems: d.problems.clone(),
        }
    }

    /// The ranges as text: `12.400–12.900 s`, `from 30.000 s to the end`.
    pub fn ranges_text(&self) -> String {
        let one = |l: &LostSpan| match (l.from_s, l.to_s) {
            (Some(a), Some(b)) => format!("{a:.3}–{b:.3} s"),
            (Some(a), None) => format!("from {a:.3} s to the end"),
            (None, Some(b)) => format!("from the start to {b:.3} s"),
            (None, None) => "all of it".to_string(),
        };
        self.lost.iter().map(one).collect::<Vec<_>>().join(", ")
    }

    /// The warning to print for `file`, with `kept` messages used.
    pub fn warning(&self, file: &str, kept: usize) -> String {
        let mut parts = Vec::new();
        if (self.chunks_skipped > 0 || self.bytes_skipped > 0) && self.messages_skipped == 0 {
            // No message index counted them (recordings write none since the chunk-index
            // change of docs/BENCHMARKS.md §"Runs that last a day").
            parts.push(format!(
                "{} chunks ({} bytes) could not be read and were skipped",
                self.chunks_skipped, self.bytes_skipped
            ));
        } else if self.chunks_skipped > 0 || self.bytes_skipped > 0 {
            parts.push(format!(
                "{} chunks ({} messages, {} bytes) could not be read and were skipped",
                self.chunks_skipped, self.messages_skipped, self.bytes_skipped
            ));
        } else if self.messages_skipped > 0 {
            parts.push(format!("{} messages were skipped", self.messages_skipped));
        }
        if self.messages_refused > 0 {
            parts.push(format!(
                "{} messages did not decode or were out of range and were left out",
                self.messages_refused
            ));
        }
        if !self.lost.is_empty() {
            parts.push(format!("run time lost: {}", self.ranges_text()));
        }
        if let Some(p) = self.problems.first() {
            parts.push(format!("first problem: {p}"));
        }
        let what = match &self.unfinished {
            Some(at) => format!("{file} is unfinished (it ends {at})"),
            None => format!("{file} is damaged"),
        };
        format!(
            "{what}; {}; using the {kept} messages that were intact",
            parts.join("; ")
        )
    }
}

/// Recorded channels to compare a replay with: `/signal/q_measured`, `/model/q`,
/// `/signal/delta_p`.
pub type Recorded = (Vec<QMeasured>, Vec<ModelQ>, Vec<DeltaP>);

/// A recording decoded once: the core's configuration, its inputs in file order, and the
/// channels the run recorded (to compare with).
pub struct CoreInputs {
    /// `run_config` metadata.
    pub run_config: BTreeMap<String, String>,
    /// The core configuration the run used.
    pub cfg: CoreConfig,
    /// Inputs in file order.
    pub inputs: Vec<CoreInput>,
    /// Recorded `/signal/q_measured`, `/model/q`, `/signal/delta_p`.
    pub recorded: Recorded,
    /// The last `/link/stats`: CRC errors.
    pub crc_errors: u64,
    /// The last `/link/stats`: records dropped.
    pub link_dropped: u64,
    /// The run's start on the wall clock, Unix ns (0 for a format-1 file).
    pub start_unix_ns: u64,
    /// Said when the file was unfinished or damaged (what was skipped, the time lost).
    pub warning: Option<String>,
    /// What was wrong with the file (None: intact).
    pub damage: Option<DamageReport>,
}

/// Metadata records by name.
pub type Metadata = BTreeMap<String, BTreeMap<String, String>>;

/// The metadata, messages and damage of one run recorded in `paths`: one file, or every
/// part of a split recording (in any order; see [`RunStream::open`] for what is refused),
/// the messages in log-time order. For tests and small files: the messages are held in
/// memory (commands read a run as a stream, [`InputStream`]).
pub fn load_set(paths: &[PathBuf]) -> Result<(Metadata, Vec<RecordedMessage>, Damage), LoadError> {
    let mut stream = RunStream::open(paths, &ReadLimits::default())?;
    let messages = crate::stream::collect(&mut stream)?;
    Ok((stream.metadata().clone(), messages, stream.damage()))
}

/// Reads and decodes a recording: every intact chunk of a damaged or unfinished one (with
/// a warning saying what was lost), into memory.
pub fn load_inputs(path: &Path) -> Result<CoreInputs, LoadError> {
    load_inputs_set(&[path.to_path_buf()])
}

/// Groups recordings into runs: the parts of one split recording (same `split.first_file`
/// and start time) form one run, in the order of their part index; every other file is a
/// run of its own. Runs keep the order of their first file in `paths`. A file whose
/// metadata cannot be read is a run of its own (loading it reports why). Reads each
/// file's beginning only.
pub fn group_runs(paths: &[PathBuf]) -> Vec<Vec<PathBuf>> {
    // (first file, start time) of a split set, or None; the parts with their index.
    type Run = (Option<(String, String)>, Vec<(u32, PathBuf)>);
    let mut runs: Vec<Run> = Vec::new();
    for p in paths {
        let meta = peek_metadata(p, &ReadLimits::default()).ok();
        let key = meta.as_ref().and_then(|m| {
            let split = m.get(METADATA_SPLIT)?;
            let index: u32 = split.get("index")?.parse().ok()?;
            let start = m
                .get(METADATA_RUN_CONFIG)
                .and_then(|rc| rc.get("start_time_unix_ns"))
                .cloned()
                .unwrap_or_default();
            Some((
                (split.get("first_file").cloned().unwrap_or_default(), start),
                index,
            ))
        });
        match key {
            Some((k, index)) => match runs.iter_mut().find(|r| r.0.as_ref() == Some(&k)) {
                Some(run) => run.1.push((index, p.clone())),
                None => runs.push((Some(k), vec![(index, p.clone())])),
            },
            None => runs.push((None, vec![(0, p.clone())])),
        }
    }
    runs.into_iter()
        .map(|(_, mut parts)| {
            parts.sort_by_key(|p| p.0);
            parts.into_iter().map(|p| p.1).collect()
        })
        .collect()
}

/// Reads and decodes one run from `paths` (one file, or the parts of a split recording)
/// into memory; at most [`MAX_BATCHES`] sample batches (a run longer than that is read
/// as a stream, [`InputStream`]).
pub fn load_inputs_set(paths: &[PathBuf]) -> Result<CoreInputs, LoadError> {
    let mut s = InputStream::open(paths)?;
    let mut inputs = Vec::new();
    let (mut rec_q, mut rec_model, mut rec_dp) = (Vec::new(), Vec::new(), Vec::new());
    let mut batches = 0u64;
    while let Some(item) = s.next_item()? {
        match item {
            StreamItem::Input(i) => {
                if matches!(i, CoreInput::Batch(_)) {
                    batches += 1;
                    if batches > MAX_BATCHES {
                        return Err(LoadError::Limit {
                            path: s.name(),
                            what: "the number of /unit/raw_batch messages read into memory",
                            limit: MAX_BATCHES,
                        });
                    }
                }
                inputs.push(i);
            }
            StreamItem::Q(q) => rec_q.push(q),
            StreamItem::Model(m) => rec_model.push(m),
            StreamItem::DeltaP(d) => rec_dp.push(d),
        }
    }
    let (warning, damage) = s.finish();
    Ok(CoreInputs {
        run_config: s.run_config.clone(),
        cfg: s.cfg.clone(),
        inputs,
        recorded: (rec_q, rec_model, rec_dp),
        crc_errors: s.crc_errors,
        link_dropped: s.link_dropped,
        start_unix_ns: s.start_unix_ns,
        warning,
        damage,
    })
}

/// As [`load_inputs`], from a recording in memory (`name` for the messages).
pub fn load_inputs_from_bytes(
    bytes: &[u8],
    name: &Path,
    limits: &ReadLimits,
) -> Result<CoreInputs, LoadError> {
    let salvaged = salvage_bytes(bytes, limits).map_err(|source| crate::ReadError::Limit {
        path: name.to_path_buf(),
        source,
    })?;
    inputs_from_parts(name, salvaged.metadata, salvaged.messages, salvaged.damage)
}

/// One item of a recording's stream: an input of the core, or a recorded channel to
/// compare with.
#[derive(Debug, Clone)]
pub enum StreamItem {
    /// An input of the host core.
    Input(CoreInput),
    /// A recorded `/signal/q_measured`.
    Q(QMeasured),
    /// A recorded `/model/q`.
    Model(ModelQ),
    /// A recorded `/signal/delta_p`.
    DeltaP(DeltaP),
}

/// Decodes a run's messages one at a time (range-checked; the refused are counted).
struct Decoder {
    path: PathBuf,
    start_unix_ns: u64,
    channels: usize,
    refused: u64,
    problems: Vec<String>,
    crc_errors: u64,
    link_dropped: u64,
}

impl Decoder {
    fn decode(&mut self, m: &RecordedMessage) -> Option<StreamItem> {
        let topic = m.topic()?;
        match decode_input(m, topic, &self.path, self.start_unix_ns, self.channels) {
            Ok(Decoded::Input(i)) => {
                if let CoreInput::Passthrough(ev) = &i {
                    if let RunEvent::LinkStats(s) = &**ev {
                        self.crc_errors = s.crc_errors;
                        self.link_dropped = s.dropped;
                    }
                }
                Some(StreamItem::Input(i))
            }
            Ok(Decoded::Q(q)) => Some(StreamItem::Q(q)),
            Ok(Decoded::Model(q)) => Some(StreamItem::Model(q)),
            Ok(Decoded::DeltaP(d)) => Some(StreamItem::DeltaP(d)),
            Ok(Decoded::Nothing) => None,
            Err(why) => {
                self.refused += 1;
                if self.problems.len() < 4 {
                    let t = (m.log_time.0 as f64 - self.start_unix_ns as f64) * 1e-9;
                    self.problems.push(format!(
                        "{} message {} at {t:.3} s: {why}",
                        m.topic, m.sequence
                    ));
                }
                None
            }
        }
    }
}

/// The run configuration of a recording's metadata: (`run_config`, the core's
/// configuration, the start time in Unix ns).
fn run_config_of(
    path: &Path,
    meta: &Metadata,
) -> Result<(BTreeMap<String, String>, CoreConfig, u64), LoadError> {
    let name = || path.display().to_string();
    let run_config = meta
        .get(METADATA_RUN_CONFIG)
        .ok_or_else(|| LoadError::Missing {
            path: name(),
            what: "run_config metadata",
        })?
        .clone();
    let core_json = run_config
        .get("core_config")
        .ok_or_else(|| LoadError::Missing {
            path: name(),
            what: "core_config in run_config",
        })?;
    let cfg: CoreConfig =
        serde_json::from_str(core_json).map_err(|source| LoadError::BadCoreConfig {
            path: name(),
            source,
        })?;
    let start_unix_ns = run_config
        .get("start_time_unix_ns")
        .and_then(|s| s.parse().ok())
        .unwrap_or(0u64);
    Ok((run_config, cfg, start_unix_ns))
}

fn channel_count(cfg: &CoreConfig) -> usize {
    pumpbench_host_core::signal::chain::ChannelLayout::from_mask_bits(cfg.channel_mask)
        .map(|l| l.channel_count())
        .unwrap_or(0)
}

/// Whether a recording's inputs go to the core in file order rather than by log time: a
/// recording pumpbench wrote in format 2 or before (`versions.recording_format`), whose
/// log times are the times the messages are about (a balance reading's can be earlier
/// than a batch's recorded before it) and whose file order is the order its core took
/// them in. Every other file (format 3 on, another program's) goes by log time.
pub fn feeds_in_file_order(meta: &Metadata) -> bool {
    let Some(v) = meta.get(crate::METADATA_VERSIONS) else {
        return false;
    };
    v.contains_key("pumpbench")
        && v.get("recording_format")
            .and_then(|f| f.parse::<u32>().ok())
            .is_some_and(|f| f <= 2)
}

/// One run's decoded inputs and recorded channels, in the order the run's core took them
/// (by log time; file order for an older recording, [`feeds_in_file_order`]), read as a
/// stream: memory does not grow with the recording (see [`RunStream`]).
pub struct InputStream {
    stream: RunStream,
    decoder: Decoder,
    kept: u64,
    /// `run_config` metadata.
    pub run_config: BTreeMap<String, String>,
    /// The core configuration the run used.
    pub cfg: CoreConfig,
    /// Unix time of the run's start, ns.
    pub start_unix_ns: u64,
    /// The last `/link/stats`: CRC errors (final at the end of the stream).
    pub crc_errors: u64,
    /// The last `/link/stats`: records dropped (final at the end of the stream).
    pub link_dropped: u64,
}

impl InputStream {
    /// Opens one run (see [`RunStream::open`]: a set is checked first).
    pub fn open(paths: &[PathBuf]) -> Result<InputStream, LoadError> {
        let path = paths.first().cloned().unwrap_or_default();
        // By log time: the order the run's core took its inputs in for a recording of
        // format 3 on (its log times strictly increase in that order), whatever the order
        // of its channels and chunks in the file (another writer's copy, a merge). A
        // pumpbench recording of format 2 or before is read in file order, which is that
        // order there (see [`feeds_in_file_order`]).
        let limits = ReadLimits::default();
        let stream = if !paths.is_empty() && feeds_in_file_order(&peek_metadata(&path, &limits)?) {
            RunStream::open_in_file_order(paths, &limits)?
        } else {
            RunStream::open(paths, &limits)?
        };
        let (run_config, cfg, start_unix_ns) = run_config_of(&path, stream.metadata())?;
        let decoder = Decoder {
            path,
            start_unix_ns,
            channels: channel_count(&cfg),
            refused: 0,
            problems: Vec::new(),
            crc_errors: 0,
            link_dropped: 0,
        };
        Ok(InputStream {
            stream,
            decoder,
            kept: 0,
            run_config,
            cfg,
            start_unix_ns,
            crc_errors: 0,
            link_dropped: 0,
        })
    }

    /// How far the read has got: (parts read to their end, parts of the run).
    pub fn parts_read(&self) -> (usize, usize) {
        self.stream.parts_read()
    }

    /// The first file, as text.
    pub fn name(&self) -> String {
        self.decoder.path.display().to_string()
    }

    /// The next item, `None` at the end.
    pub fn next_item(&mut self) -> Result<Option<StreamItem>, LoadError> {
        loop {
            let Some(m) = self.stream.next_message()? else {
                return Ok(None);
            };
            self.kept += 1;
            if let Some(item) = self.decoder.decode(&m) {
                self.crc_errors = self.decoder.crc_errors;
                self.link_dropped = self.decoder.link_dropped;
                return Ok(Some(item));
            }
        }
    }

    /// The core's inputs only (the recorded channels are skipped), as an iterator.
    pub fn inputs(&mut self) -> impl Iterator<Item = Result<CoreInput, LoadError>> + '_ {
        std::iter::from_fn(move || loop {
            match self.next_item() {
                Err(e) => return Some(Err(e)),
                Ok(None) => return None,
                Ok(Some(StreamItem::Input(i))) => return Some(Ok(i)),
                Ok(Some(_)) => {}
            }
        })
    }

    /// Feeds every input to `core` (recorded channels go to `recorded`), in order, as
    /// [`feed`] does.
    pub fn feed_all(
        &mut self,
        core: &mut HostCore,
        sink: &mut impl EventSink,
        mut recorded: impl FnMut(StreamItem),
    ) -> Result<(), LoadError> {
        let mut i = 0usize;
        while let Some(item) = self.next_item()? {
            match item {
                StreamItem::Input(input) => {
                    feed_one(core, &input, sink).map_err(|e| CoreError::At {
                        input: describe(i, &input),
                        source: Box::new(e),
                    })?;
                    i += 1;
                }
                other => recorded(other),
            }
        }
        Ok(())
    }

    /// At the end: the warning to print (one line per damaged part; `None` when every
    /// part was intact and every message decoded) and the damage report.
    pub fn finish(&self) -> (Option<String>, Option<DamageReport>) {
        let damage = self.stream.damage();
        let mut report = DamageReport::from_damage(&damage, self.start_unix_ns);
        report.messages_refused = self.decoder.refused;
        report
            .problems
            .extend(self.decoder.problems.iter().cloned());
        if damage.is_intact() && self.decoder.refused == 0 {
            return (None, None);
        }
        let parts = self.stream.damaged_parts();
        let warning = if parts.len() <= 1 {
            let name = parts
                .first()
                .map_or_else(|| self.name(), |p| p.0.display().to_string());
            report.warning(&name, self.kept as usize)
        } else {
            parts
                .iter()
                .map(|(p, d, kept)| {
                    DamageReport::from_damage(d, self.start_unix_ns)
                        .warning(&p.display().to_string(), *kept as usize)
                })
                .collect::<Vec<_>>()
                .join("\nwarning: ")
        };
        (Some(warning), Some(report))
    }
}

fn inputs_from_parts(
    path: &Path,
    meta: Metadata,
    messages: Vec<RecordedMessage>,
    damage: Damage,
) -> Result<CoreInputs, LoadError> {
    let name = || path.display().to_string();
    let (run_config, cfg, start_unix_ns) = run_config_of(path, &meta)?;
    let mut decoder = Decoder {
        path: path.to_path_buf(),
        start_unix_ns,
        channels: channel_count(&cfg),
        refused: 0,
        problems: Vec::new(),
        crc_errors: 0,
        link_dropped: 0,
    };
    let (mut rec_q, mut rec_model, mut rec_dp) = (Vec::new(), Vec::new(), Vec::new());
    let mut inputs = Vec::new();
    let mut batches = 0u64;
    for m in &messages {
        match decoder.decode(m) {
            Some(StreamItem::Input(i)) => {
                if matches!(i, CoreInput::Batch(_)) {
                    batches += 1;
                    if batches > MAX_BATCHES {
                        return Err(LoadError::Limit {
                            path: name(),
                            what: "the number of /unit/raw_batch messages",
                            limit: MAX_BATCHES,
                        });
                    }
                }
                inputs.push(i);
            }
            Some(StreamItem::Q(q)) => rec_q.push(q),
            Some(StreamItem::Model(q)) => rec_model.push(q),
            Some(StreamItem::DeltaP(d)) => rec_dp.push(d),
            None => {}
        }
    }
    let refused = decoder.refused;
    let mut report = DamageReport::from_damage(&damage, start_unix_ns);
    report.messages_refused = refused;
    report.problems.extend(decoder.problems);
    let intact = damage.is_intact() && refused == 0;
    let warning = (!intact).then(|| report.warning(&name(), messages.len()));
    let damage = (!intact).then_some(report);
    Ok(CoreInputs {
        run_config,
        cfg,
        inputs,
        recorded: (rec_q, rec_model, rec_dp),
        crc_errors: decoder.crc_errors,
        link_dropped: decoder.link_dropped,
        start_unix_ns,
        warning,
        damage,
    })
}

/// One message, decoded and range-checked.
enum Decoded {
    Input(CoreInput),
    Q(QMeasured),
    Model(ModelQ),
    DeltaP(DeltaP),
    Nothing,
}

fn decode_input(
    m: &RecordedMessage,
    topic: Topic,
    path: &Path,
    start_unix_ns: u64,
    channels: usize,
) -> Result<Decoded, String> {
    fn dec<M: crate::TopicMessage>(m: &RecordedMessage, path: &Path) -> Result<M, String> {
        m.decode(path).map_err(|e| match e {
            crate::ReadError::Decode { source, .. } => format!("does not decode: {source}"),
            other => other.to_string(),
        })
    }
    let finite = |what: &str, v: f64| {
        if v.is_finite() {
            Ok(v)
        } else {
            Err(format!("{what} = {v} is not finite"))
        }
    };
    let input = match topic {
        Topic::UnitStep => {
            let s: UnitStep = dec(m, path)?;
            let lines = s
                .lines
                .to_line_states()
                .ok_or("a line code is not 0, 1 or 2")?;
            if s.t_unit_us > MAX_UNIT_TIME_US {
                return Err(format!(
                    "t_unit_us = {} exceeds the limit of {MAX_UNIT_TIME_US}",
                    s.t_unit_us
                ));
            }
            CoreInput::Step {
                step_index: s.step_index,
                cycle_index: s.cycle_index,
                t_unit_us: s.t_unit_us,
                lines,
            }
        }
        Topic::UnitRawBatch => {
            let b: RawBatch = dec(m, path)?;
            let cc = usize::from(b.channel_count);
            if cc == 0 || cc != channels {
                return Err(format!(
                    "channel_count = {cc}; the recording's channel mask has {channels}"
                ));
            }
            if b.counts.len() % cc != 0 {
                return Err(format!(
                    "{} counts are not a whole number of samples of {cc} channels",
                    b.counts.len()
                ));
            }
            let counts = SampleCounts::from_slice(&b.counts).map_err(|_| {
                format!(
                    "{} counts exceed the limit of {}",
                    b.counts.len(),
                    firmware_protocol::MAX_BATCH_COUNTS
                )
            })?;
            if b.dt_us == 0 || b.dt_us > MAX_SAMPLE_PERIOD_US {
                return Err(format!(
                    "dt_us = {} is out of range; allowed 1 ..= {MAX_SAMPLE_PERIOD_US}",
                    b.dt_us
                ));
            }
            let span = (b.counts.len() / cc) as u64 * u64::from(b.dt_us);
            if b.t0_us.saturating_add(span) > MAX_UNIT_TIME_US {
                return Err(format!(
                    "t0_us = {} exceeds the limit of {MAX_UNIT_TIME_US}",
                    b.t0_us
                ));
            }
            CoreInput::Batch(Box::new(SampleBatch {
                t_first_us: UnitMicros(b.t0_us),
                sample_period_us: b.dt_us,
                sequence: b.sequence,
                channel_count: b.channel_count,
                counts,
            }))
        }
        Topic::LinkGap => {
            let g: LinkGap = dec(m, path)?;
            if g.reason.starts_with(TIME_JUMP_REASON) {
                // A timestamp jump the run's core marked: the replay's core marks it again.
                return Ok(Decoded::Nothing);
            }
            if g.event == LinkGap::LOST {
                CoreInput::Lost(g.reason)
            } else if g.event == LinkGap::RESUMED {
                let wall = if g.wall_gap_s.is_finite() && g.wall_gap_s >= 0.0 {
                    g.wall_gap_s
                } else {
                    return Err(format!("wall_gap_s = {} is out of range", g.wall_gap_s));
                };
                CoreInput::Restored(wall, g.attempts)
            } else {
                return Ok(Decoded::Nothing);
            }
        }
        Topic::BalanceReading => {
            let r: BalanceReading = dec(m, path)?;
            finite("t_s", r.t_s)?;
            finite("mass_g", r.mass_g)?;
            CoreInput::Reading(r)
        }
        Topic::SignalQMeasured => return Ok(Decoded::Q(dec(m, path)?)),
        Topic::ModelQ => return Ok(Decoded::Model(dec(m, path)?)),
        Topic::SignalDeltaP => return Ok(Decoded::DeltaP(dec(m, path)?)),
        Topic::LinkStats => CoreInput::Passthrough(Box::new(RunEvent::LinkStats(dec(m, path)?))),
        Topic::UnitStatus => CoreInput::Passthrough(Box::new(RunEvent::Status(dec(m, path)?))),
        Topic::UnitFault => CoreInput::Passthrough(Box::new(RunEvent::Fault(dec(m, path)?))),
        Topic::Log => {
            let l: FoxgloveLog = dec(m, path)?;
            if l.name == pumpbench_host_core::core::CORE_LOG_NAME {
                // The core's own lines: the replay's core says them again.
                return Ok(Decoded::Nothing);
            }
            let t_s = (l.timestamp.unix_ns() as f64 - start_unix_ns as f64) * 1e-9;
            CoreInput::Passthrough(Box::new(RunEvent::Log(LogLine {
                t_s,
                level: LogLevel::from_foxglove(l.level),
                message: l.message,
                name: l.name,
            })))
        }
        // Recomputed by the replay.
        Topic::LinesPressure
        | Topic::SignalVolts
        | Topic::RunSummary
        | Topic::CycleQav
        | Topic::PlanSegment
        | Topic::PlanResult
        | Topic::Setpoint => return Ok(Decoded::Nothing),
    };
    Ok(Decoded::Input(input))
}
