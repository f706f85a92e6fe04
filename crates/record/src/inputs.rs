//! A recording's inputs to the host core, decoded once: `replay` feeds them to one core,
//! `fit` to one core per trial parameter set.

use crate::reader::RecordedMessage;
use crate::salvage::salvage_bytes;
use crate::salvage::salvage_file;
use crate::salvage::Damage;
use crate::salvage::ReadLimits;
use crate::salvage::Salvaged;
use crate::Recording;
use crate::METADATA_RUN_CONFIG;
use crate::METADATA_SPLIT;
use firmware_protocol::{SampleBatch, SampleCounts, UnitMicros};
use pumpbench_host_core::core::CoreConfig;
use pumpbench_host_core::core::CoreError;
use pumpbench_host_core::core::HostCore;
use pumpbench_host_core::core::MAX_SAMPLE_PERIOD_US;
use pumpbench_host_core::core::TIME_JUMP_REASON;
use pumpbench_host_core::events::At;
use pumpbench_host_core::events::EventSink;
use pumpbench_host_core::events::LogLevel;
use pumpbench_host_core::events::LogLine;
use pumpbench_host_core::events::RunEvent;
use pumpbench_host_core::topics::BalanceReading;
use pumpbench_host_core::topics::DeltaP;
use pumpbench_host_core::topics::FoxgloveLog;
use pumpbench_host_core::topics::LinkGap;
use pumpbench_host_core::topics::ModelQ;
use pumpbench_host_core::topics::QMeasured;
use pumpbench_host_core::topics::RawBatch;
use pumpbench_host_core::topics::Topic;
use pumpbench_host_core::topics::UnitStep;
use serde::Serialize;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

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

fn describe(i: usize, input: &CoreInput) -> String {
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

fn feed_one(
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

/// The metadata, messages and damage of a recording: every intact chunk of a damaged or
/// unfinished one, within the default [`ReadLimits`].
fn load(path: &Path) -> Result<(Metadata, Vec<RecordedMessage>, Damage), LoadError> {
    let s = salvage_file(path, &ReadLimits::default())?;
    Ok((s.metadata, s.messages, s.damage))
}

/// Reads and decodes a recording: every intact chunk of a damaged or unfinished one (with
/// a warning saying what was lost), within the default [`ReadLimits`].
pub fn load_inputs(path: &Path) -> Result<CoreInputs, LoadError> {
    load_inputs_set(&[path.to_path_buf()])
}

/// The index of a split recording's part (`split` metadata), None for a plain file.
fn part_index(meta: &Metadata) -> Option<u32> {
    meta.get(METADATA_SPLIT)?.get("index")?.parse().ok()
}

/// The metadata and messages of one run recorded in `paths`: one file, or every part of
/// a split recording (in any order: they are put in the order of their `split` index,
/// which must run 0, 1, … without a gap, all with the same start time). The messages are
/// concatenated; the metadata are part 0's.
/// The damage is that of the first damaged part.
pub fn load_set(paths: &[PathBuf]) -> Result<(Metadata, Vec<RecordedMessage>, Damage), LoadError> {
    let Some(first) = paths.first() else {
        return Err(LoadError::NotOneRun {
            path: String::new(),
            reason: "no recording given".into(),
        });
    };
    if paths.len() == 1 {
        return load(first);
    }
    let mut parts = Vec::with_capacity(paths.len());
    for p in paths {
        let (meta, msgs, damage) = load(p)?;
        let index = part_index(&meta).ok_or_else(|| LoadError::NotOneRun {
            path: p.display().to_string(),
            reason: format!(
                "not a part of a split recording (no `{METADATA_SPLIT}` metadata); give one plain recording, or every part of one split run"
            ),
        })?;
        parts.push((index, p, meta, msgs, damage));
    }
    parts.sort_by_key(|p| p.0);
    let start = |m: &Metadata| {
        m.get(METADATA_RUN_CONFIG)
            .and_then(|rc| rc.get("start_time_unix_ns"))
            .cloned()
    };
    let start0 = start(&parts[0].2);
    for (k, (index, p, meta, _, _)) in parts.iter().enumerate() {
        if *index as usize != k {
            return Err(LoadError::NotOneRun {
                path: p.display().to_string(),
                reason: format!(
                    "is part {index} of its split recording; part {k} is missing (the parts given: {})",
                    parts.iter().map(|p| p.0.to_string()).collect::<Vec<_>>().join(", ")
                ),
            });
        }
        if start(meta) != start0 {
            return Err(LoadError::NotOneRun {
                path: p.display().to_string(),
                reason: format!(
                    "starts at {:?} (run_config.start_time_unix_ns), part 0 at {start0:?}: not the same run",
                    start(meta)
                ),
            });
        }
    }
    let mut damage: Option<Damage> = None;
    let mut messages = Vec::new();
    let mut meta0 = None;
    for (_, _, meta, msgs, d) in parts {
        meta0.get_or_insert(meta);
        messages.extend(msgs);
        if damage.is_none() && !d.is_intact() {
            damage = Some(d);
        }
    }
    let damage = damage.unwrap_or(Damage {
        finished: true,
        ..Damage::default()
    });
    Ok((meta0.unwrap_or_default(), messages, damage))
}

/// Groups recordings into runs: the parts of one split recording (same `split.first_file`
/// and start time) form one run, in the order of their part index; every other file is a
/// run of its own. Runs keep the order of their first file in `paths`. A file whose
/// metadata cannot be read is a run of its own (loading it reports why).
pub fn group_runs(paths: &[PathBuf]) -> Vec<Vec<PathBuf>> {
    // (first file, start time) of a split set, or None; the parts with their index.
    type Run = (Option<(String, String)>, Vec<(u32, PathBuf)>);
    let mut runs: Vec<Run> = Vec::new();
    for p in paths {
        let meta = Recording::open(p).and_then(|r| r.metadata()).ok();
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

/// Reads and decodes one run from `paths` (one file, or the parts of a split recording;
/// see [`load_set`]).
pub fn load_inputs_set(paths: &[PathBuf]) -> Result<CoreInputs, LoadError> {
    let (meta, messages, damage) = load_set(paths)?;
    let path: &Path = paths.first().map_or(Path::new(""), |p| p.as_path());
    inputs_from_parts(path, meta, messages, damage)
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
    inputs_from(name, salvaged)
}

fn inputs_from(path: &Path, salvaged: Salvaged) -> Result<CoreInputs, LoadError> {
    inputs_from_parts(path, salvaged.metadata, salvaged.messages, salvaged.damage)
}

fn inputs_from_parts(
    path: &Path,
    meta: Metadata,
    messages: Vec<RecordedMessage>,
    damage: Damage,
) -> Result<CoreInputs, LoadError> {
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
    let (mut rec_q, mut rec_model, mut rec_dp) = (Vec::new(), Vec::new(), Vec::new());
    let (mut crc_errors, mut link_dropped) = (0, 0);
    let mut inputs = Vec::new();
    let mut refused = 0u64;
    let mut problems: Vec<String> = Vec::new();
    let mut batches = 0u64;
    let channels =
        pumpbench_host_core::signal::chain::ChannelLayout::from_mask_bits(cfg.channel_mask)
            .map(|l| l.channel_count())
            .unwrap_or(0);
    for m in &messages {
        let Some(topic) = m.topic() else { continue };
        match decode_input(m, topic, path, start_unix_ns, channels) {
            Ok(Decoded::Input(i)) => {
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
                if let CoreInput::Passthrough(ev) = &i {
                    if let RunEvent::LinkStats(s) = &**ev {
                        crc_errors = s.crc_errors;
                        link_dropped = s.dropped;
                    }
                }
                inputs.push(i);
            }
            Ok(Decoded::Q(q)) => rec_q.push(q),
            Ok(Decoded::Model(q)) => rec_model.push(q),
            Ok(Decoded::DeltaP(d)) => rec_dp.push(d),
            Ok(Decoded::Nothing) => {}
            Err(why) => {
                refused += 1;
                if problems.len() < 4 {
                    let t = (m.log_time.0 as f64 - start_unix_ns as f64) * 1e-9;
                    problems.push(format!(
                        "{} message {} at {t:.3} s: {why}",
                        m.topic, m.sequence
                    ));
                }
            }
        }
    }
    let mut report = DamageReport::from_damage(&damage, start_unix_ns);
    report.messages_refused = refused;
    report.problems.extend(problems);
    let intact = damage.is_intact() && refused == 0;
    let warning = (!intact).then(|| report.warning(&name(), messages.len()));
    let damage = (!intact).then_some(report);
    Ok(CoreInputs {
        run_config,
        cfg,
        inputs,
        recorded: (rec_q, rec_model, rec_dp),
        crc_errors,
        link_dropped,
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
            let t_s = (l.timestamp.unix_ns() as f64 - start_unix_ns as f64) * 1e-9;
            CoreInput::Passthrough(Box::new(RunEvent::Log(LogLine {
                t_s,
                level: LogLevel::from_foxglove(l.level),
                message: l.message,
                name: l.name,
            })))
        }
        // Recomputed by the replay.
        Topic::LinesPressure | Topic::SignalVolts | Topic::RunSummary | Topic::CycleQav => {
            return Ok(Decoded::Nothing)
        }
    };
    Ok(Decoded::Input(input))
}
