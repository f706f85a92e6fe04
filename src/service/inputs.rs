//! A recording's inputs to the host core, decoded once: `replay` feeds them to one core,
//! `fit` to one core per trial parameter set.

use super::core::{CoreConfig, CoreError, HostCore};
use super::events::{At, EventSink, LogLevel, LogLine, RunEvent};
use crate::record::reader::{read_tolerant, RecordedMessage, StreamEnd};
use crate::record::topics::{
    BalanceReading, DeltaP, FoxgloveLog, LinkGap, LinkStats, ModelQ, QMeasured, RawBatch, Topic,
    UnitStep,
};
use crate::record::{Recording, METADATA_RUN_CONFIG, METADATA_SPLIT};
use firmware_protocol::{SampleBatch, SampleCounts, UnitMicros};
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

/// Feeds decoded inputs to a core, in order.
pub fn feed(
    core: &mut HostCore,
    inputs: &[CoreInput],
    sink: &mut impl EventSink,
) -> Result<(), CoreError> {
    for input in inputs {
        match input {
            CoreInput::Step {
                step_index,
                cycle_index,
                t_unit_us,
                lines,
            } => core.on_step(*step_index, *cycle_index, *t_unit_us, *lines, sink)?,
            CoreInput::Batch(b) => core.on_batch(b, sink)?,
            CoreInput::Balance(t_s, mass_kg) => core.on_balance(*t_s, *mass_kg)?,
            CoreInput::Reading(r) => {
                sink.emit(At::Run(r.t_s), RunEvent::Balance(r.clone()));
                core.on_balance(r.t_s, r.mass_g * 1e-3)?;
            }
            CoreInput::Passthrough(ev) => sink.emit(At::Run(ev.t_s()), (**ev).clone()),
            CoreInput::Lost(reason) => core.on_link_lost(reason, sink)?,
            CoreInput::Restored(wall_gap_s, attempts) => {
                core.on_link_restored(*wall_gap_s, *attempts)
            }
        }
    }
    Ok(())
}

/// Why a recording cannot be replayed.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum LoadError {
    /// The file could not be read, or a message did not decode.
    #[error(transparent)]
    Read(#[from] crate::record::ReadError),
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
    /// Said when the file was unfinished (read up to its last whole chunk).
    pub warning: Option<String>,
}

/// Metadata records by name.
pub type Metadata = BTreeMap<String, BTreeMap<String, String>>;

/// The metadata and messages of a recording. An unfinished file (the recorder was killed,
/// or the disk filled up) is read up to its last whole chunk, with a warning.
fn load(path: &Path) -> Result<(Metadata, Vec<RecordedMessage>, Option<String>), LoadError> {
    let rec = Recording::open(path)?;
    let whole = rec.metadata().and_then(|m| Ok((m, rec.messages()?)));
    let err = match whole {
        Ok((m, msgs)) => return Ok((m, msgs, None)),
        Err(e) => e,
    };
    let partial = match read_tolerant(path) {
        Ok(t) if !t.end.is_complete() && t.metadata.contains_key(METADATA_RUN_CONFIG) => t,
        _ => return Err(err.into()),
    };
    let at = match &partial.end {
        StreamEnd::Truncated { bytes_read, error } => format!("after {bytes_read} bytes: {error}"),
        StreamEnd::Io { bytes_read, error } => format!("after {bytes_read} bytes: {error}"),
        StreamEnd::Complete => String::new(),
    };
    let warning = format!(
        "{} is unfinished (it ends {at}); replaying the {} messages before that",
        path.display(),
        partial.messages.len()
    );
    Ok((partial.metadata, partial.messages, Some(warning)))
}

/// Reads and decodes a recording (an unfinished one up to its last whole chunk).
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
pub fn load_set(
    paths: &[PathBuf],
) -> Result<(Metadata, Vec<RecordedMessage>, Option<String>), LoadError> {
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
        let (meta, msgs, warning) = load(p)?;
        let index = part_index(&meta).ok_or_else(|| LoadError::NotOneRun {
            path: p.display().to_string(),
            reason: format!(
                "not a part of a split recording (no `{METADATA_SPLIT}` metadata); give one plain recording, or every part of one split run"
            ),
        })?;
        parts.push((index, p, meta, msgs, warning));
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
    let mut warnings = Vec::new();
    let mut messages = Vec::new();
    let mut meta0 = None;
    for (_, _, meta, msgs, warning) in parts {
        meta0.get_or_insert(meta);
        messages.extend(msgs);
        warnings.extend(warning);
    }
    let warning = (!warnings.is_empty()).then(|| warnings.join("; "));
    Ok((meta0.unwrap_or_default(), messages, warning))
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
    let (meta, messages, warning) = load_set(paths)?;
    let path: &Path = paths.first().map_or(Path::new(""), |p| p.as_path());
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
    let bad = |topic: Topic, sequence: u32, reason: &'static str| LoadError::BadMessage {
        path: name(),
        topic: topic.name(),
        sequence,
        reason,
    };
    for m in &messages {
        let Some(topic) = m.topic() else { continue };
        match topic {
            Topic::UnitStep => {
                let s: UnitStep = m.decode(path)?;
                let lines = s
                    .lines
                    .to_line_states()
                    .ok_or_else(|| bad(topic, m.sequence, "a line code is not 0, 1 or 2"))?;
                inputs.push(CoreInput::Step {
                    step_index: s.step_index,
                    cycle_index: s.cycle_index,
                    t_unit_us: s.t_unit_us,
                    lines,
                });
            }
            Topic::UnitRawBatch => {
                let b: RawBatch = m.decode(path)?;
                let counts = SampleCounts::from_slice(&b.counts)
                    .map_err(|_| bad(topic, m.sequence, "more counts than a batch holds"))?;
                inputs.push(CoreInput::Batch(Box::new(SampleBatch {
                    t_first_us: UnitMicros(b.t0_us),
                    sample_period_us: b.dt_us,
                    sequence: b.sequence,
                    channel_count: b.channel_count,
                    counts,
                })));
            }
            Topic::LinkGap => {
                let g: LinkGap = m.decode(path)?;
                if g.event == LinkGap::LOST {
                    inputs.push(CoreInput::Lost(g.reason));
                } else if g.event == LinkGap::RESUMED {
                    inputs.push(CoreInput::Restored(g.wall_gap_s, g.attempts));
                }
            }
            Topic::BalanceReading => inputs.push(CoreInput::Reading(m.decode(path)?)),
            Topic::SignalQMeasured => rec_q.push(m.decode::<QMeasured>(path)?),
            Topic::ModelQ => rec_model.push(m.decode::<ModelQ>(path)?),
            Topic::SignalDeltaP => rec_dp.push(m.decode::<DeltaP>(path)?),
            Topic::LinkStats => {
                let s: LinkStats = m.decode(path)?;
                crc_errors = s.crc_errors;
                link_dropped = s.dropped;
                inputs.push(CoreInput::Passthrough(Box::new(RunEvent::LinkStats(s))));
            }
            Topic::UnitStatus => inputs.push(CoreInput::Passthrough(Box::new(RunEvent::Status(
                m.decode(path)?,
            )))),
            Topic::UnitFault => inputs.push(CoreInput::Passthrough(Box::new(RunEvent::Fault(
                m.decode(path)?,
            )))),
            Topic::Log => {
                let l: FoxgloveLog = m.decode(path)?;
                let t_s = (l.timestamp.unix_ns() as f64 - start_unix_ns as f64) * 1e-9;
                inputs.push(CoreInput::Passthrough(Box::new(RunEvent::Log(LogLine {
                    t_s,
                    level: LogLevel::from_foxglove(l.level),
                    message: l.message,
                    name: l.name,
                }))));
            }
            // Recomputed by the replay.
            Topic::LinesPressure | Topic::SignalVolts | Topic::RunSummary => {}
        }
    }
    Ok(CoreInputs {
        run_config,
        cfg,
        inputs,
        recorded: (rec_q, rec_model, rec_dp),
        crc_errors,
        link_dropped,
        start_unix_ns,
        warning,
    })
}
