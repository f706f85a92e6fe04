//! Replay-and-compare: a recording's inputs fed through the host core again, the recomputed
//! measured flow, model flow and ΔP compared with what the recording holds, and optionally
//! the recomputed stream written to a new recording (`pumpbench replay`).
use pumpbench_host_core::{
    core::{CoreError, HostCore, Summary},
    events::{Collected, Collector, EventBus, RunEvent},
    topics::{ModelQ, QMeasured},
};
use pumpbench_record::{
    inputs::{describe, feed_one, InputStream, LoadError, StreamItem},
    recording::RecorderSubscriber,
    RecordError, Recorder, RecorderOptions, RunMetadata, Topic,
};
use serde::Serialize;
use std::{
    collections::{BTreeMap, VecDeque},
    io::Write,
    path::{Path, PathBuf},
};

/// Why a replay failed.
#[derive(Debug, thiserror::Error)]
pub enum ReplayError {
    /// The recording could not be read or decoded.
    #[error(transparent)]
    Load(#[from] LoadError),
    /// The recording's configuration does not rebuild a signal chain, or the core refused.
    #[error("rebuilding the signal chain: {0}")]
    Chain(#[source] CoreError),
    /// The new recording could not be created.
    #[error("creating the replayed recording: {0}")]
    Create(#[from] RecordError),
    /// The new recording could not be finished.
    #[error("writing {}: {source}", path.display())]
    Write {
        /// The output.
        path: PathBuf,
        /// The recorder's error.
        #[source]
        source: RecordError,
    },
    /// Writing the CSV of the recomputed samples failed.
    #[error("writing the CSV: {0}")]
    Csv(#[source] std::io::Error),
    /// The finished temporary file could not be renamed into place.
    #[error("writing {}: {source}", path.display())]
    Rename {
        /// The output.
        path: PathBuf,
        /// The OS's reason.
        #[source]
        source: std::io::Error,
    },
}

/// The replay's result.
#[derive(Debug, Clone, Serialize)]
pub struct ReplayReport {
    /// The summary, as `run` reports it.
    #[serde(flatten)]
    pub summary: Summary,
    /// Largest |recomputed − recorded| per channel field (µL/s or Pa), over the samples both have.
    pub recomputed_max_abs_diff: BTreeMap<String, f64>,
    /// Messages compared per topic.
    pub compared: BTreeMap<String, u64>,
    /// What was wrong with the file (null when intact): chunks and messages skipped, the
    /// run-time ranges lost.
    pub damage: Option<pumpbench_record::inputs::DamageReport>,
    /// Timestamp jumps in the recording, bridged as gaps (also counted in `gaps`).
    pub time_jumps: u64,
    /// Batches and step events the core refused (values out of range), logged.
    pub refused_inputs: u64,
    /// Warnings for the user (a damaged or unfinished file, timestamp jumps); not in the JSON.
    #[serde(skip)]
    pub warnings: Vec<String>,
}

/// Largest difference of pairs, paired in order as they come (recomputed and recorded
/// arrive interleaved; a side that runs ahead waits in a bounded queue).
#[derive(Default)]
struct Pairing {
    a: VecDeque<f64>,
    b: VecDeque<f64>,
    max: f64,
    pairs: u64,
    total_a: u64,
    total_b: u64,
}

/// Values one side of a [`Pairing`] may run ahead of the other (8 MiB each; beyond it the
/// oldest are dropped unpaired, and the counts differ in the report).
const PAIRING_QUEUE: usize = 1 << 20;

impl Pairing {
    fn push(&mut self, first: bool, v: f64) {
        let q = if first {
            self.total_a += 1;
            &mut self.a
        } else {
            self.total_b += 1;
            &mut self.b
        };
        if q.len() >= PAIRING_QUEUE {
            q.pop_front();
        }
        q.push_back(v);
        while let (Some(&x), Some(&y)) = (self.a.front(), self.b.front()) {
            self.a.pop_front();
            self.b.pop_front();
            self.pairs += 1;
            if x.is_nan() && y.is_nan() {
                continue;
            }
            self.max = self.max.max((x - y).abs());
            if x.is_nan() != y.is_nan() {
                self.max = f64::INFINITY;
            }
        }
    }
}

/// The recomputed `/signal/q_measured` and `/model/q`, paired for `--csv`.
#[derive(Default)]
struct CsvRows {
    q: VecDeque<QMeasured>,
    model: VecDeque<ModelQ>,
}

impl CsvRows {
    fn write(&mut self, w: &mut dyn Write) -> std::io::Result<()> {
        while let (Some(a), Some(b)) = (self.q.front(), self.model.front()) {
            writeln!(
                w,
                "{},{},{},{},{},{}",
                a.t_s,
                a.q_ul_s.map_or(String::new(), |q| q.to_string()),
                a.calibrated,
                b.q_out_ul_s,
                b.q_in_ul_s,
                b.q_c_ul_s
            )?;
            self.q.pop_front();
            self.model.pop_front();
        }
        if self.q.len() > PAIRING_QUEUE {
            self.q.pop_front();
        }
        if self.model.len() > PAIRING_QUEUE {
            self.model.pop_front();
        }
        Ok(())
    }
}

/// Replays `path`; the recomputed stream goes to `output` when given: the core's topics
/// recomputed, the unit status and faults, balance readings, log lines and link
/// statistics passed through, and a new `/run/summary`. Returns the recomputed
/// `/signal/q_measured` and `/model/q` too (held in memory: for tests and short files;
/// [`replay_stream`] holds nothing that grows with the recording).
pub fn replay_file(
    path: &Path,
    output: Option<&Path>,
) -> Result<(ReplayReport, Vec<QMeasured>, Vec<ModelQ>), ReplayError> {
    replay_files(&[path.to_path_buf()], output)
}

/// Replays one run recorded in `paths` (one file, or the parts of a split recording) as
/// [`replay_file`] does one file.
pub fn replay_files(
    paths: &[PathBuf],
    output: Option<&Path>,
) -> Result<(ReplayReport, Vec<QMeasured>, Vec<ModelQ>), ReplayError> {
    let mut kept = (Vec::new(), Vec::new());
    let report = replay_stream(paths, output, None, Some(&mut kept))?;
    Ok((report, kept.0, kept.1))
}

/// The recomputed samples a replay keeps for its caller.
pub type Kept = (Vec<QMeasured>, Vec<ModelQ>);

/// The header of `replay --csv`.
pub const CSV_HEADER: &str =
    "t_s,q_measured_ul_s,calibrated,q_model_out_ul_s,q_model_in_ul_s,q_model_c_ul_s";

/// Replays one run as a stream: the recording is read chunk by chunk (one file, or every
/// part of a split set in log-time order), every input fed to the core as it comes, the
/// recomputed channels compared with the recorded ones in order (and written to `csv`, with
/// [`CSV_HEADER`], as they come); memory does not grow with the recording unless `keep`
/// asks for the recomputed samples.
pub fn replay_stream(
    paths: &[PathBuf],
    output: Option<&Path>,
    csv: Option<&mut dyn Write>,
    keep: Option<&mut Kept>,
) -> Result<ReplayReport, ReplayError> {
    replay_stream_observed(paths, output, csv, keep, &mut |_| {})
}

/// As [`replay_stream`], telling `parts_read` how far the read has got whenever a part
/// of a split set has been read to its end: (parts read, parts).
pub fn replay_stream_observed(
    paths: &[PathBuf],
    output: Option<&Path>,
    mut csv: Option<&mut dyn Write>,
    mut keep: Option<&mut Kept>,
    parts_read: &mut dyn FnMut((usize, usize)),
) -> Result<ReplayReport, ReplayError> {
    let mut data = InputStream::open(paths)?;
    let mut read = data.parts_read();
    parts_read(read);
    let mut warnings: Vec<String> = Vec::new();
    let mut core = HostCore::new(data.cfg.clone()).map_err(ReplayError::Chain)?;
    // The new recording is written under a temporary name beside it and renamed into
    // place once complete (the caller has applied the --overwrite rule).
    let temp = output.map(|o| pumpbench_record::output::temp_beside(o, "tmp"));
    let out = match &temp {
        Some(o) => Some(Recorder::create_with(
            o,
            &RunMetadata::default(),
            &RecorderOptions {
                overwrite: true,
                create_dirs: true,
                ..RecorderOptions::default()
            },
        )?),
        None => None,
    };
    let start = (data.start_unix_ns > 0).then_some(data.start_unix_ns);
    let mut bus = EventBus::new(data.start_unix_ns, Some(start.unwrap_or(0)));
    if let Some(r) = &out {
        let mut rc = data.run_config.clone();
        rc.insert(
            "replayed_from".into(),
            paths
                .iter()
                .map(|p| p.display().to_string())
                .collect::<Vec<_>>()
                .join(" "),
        );
        bus.subscribe(Box::new(RecorderSubscriber::new(r.sender(), rc, true)));
    }
    let got = Collected::default();
    bus.subscribe(Box::new(Collector::new(got.clone(), |e| {
        matches!(
            e,
            RunEvent::QMeasured(_) | RunEvent::ModelQ(_) | RunEvent::DeltaP(_)
        )
    })));
    let (mut pq, mut pm, mut pd) = (Pairing::default(), Pairing::default(), Pairing::default());
    let mut rows = CsvRows::default();
    let mut i = 0usize;
    let drain = |pq: &mut Pairing,
                 pm: &mut Pairing,
                 pd: &mut Pairing,
                 rows: &mut CsvRows,
                 keep: &mut Option<&mut Kept>,
                 csv: &mut Option<&mut dyn Write>|
     -> std::io::Result<()> {
        for (_, e) in got.take() {
            match e {
                RunEvent::QMeasured(q) => {
                    pq.push(true, q.q_ul_s.unwrap_or(f64::NAN));
                    if let Some(k) = keep.as_deref_mut() {
                        k.0.push(q);
                    }
                    if csv.is_some() {
                        rows.q.push_back(q);
                    }
                }
                RunEvent::ModelQ(m) => {
                    pm.push(true, m.q_out_ul_s);
                    if let Some(k) = keep.as_deref_mut() {
                        k.1.push(m);
                    }
                    if csv.is_some() {
                        rows.model.push_back(m);
                    }
                }
                RunEvent::DeltaP(d) => pd.push(true, d.delta_p_pa),
                _ => {}
            }
        }
        if let Some(w) = csv.as_deref_mut() {
            rows.write(w)?;
        }
        Ok(())
    };
    if let Some(w) = csv.as_deref_mut() {
        writeln!(w, "{CSV_HEADER}").map_err(ReplayError::Csv)?;
    }
    while let Some(item) = data.next_item()? {
        match item {
            StreamItem::Input(input) => {
                feed_one(&mut core, &input, &mut bus)
                    .map_err(|e| CoreError::At {
                        input: describe(i, &input),
                        source: Box::new(e),
                    })
                    .map_err(ReplayError::Chain)?;
                i += 1;
                drain(&mut pq, &mut pm, &mut pd, &mut rows, &mut keep, &mut csv)
                    .map_err(ReplayError::Csv)?;
            }
            StreamItem::Q(q) => pq.push(false, q.q_ul_s.unwrap_or(f64::NAN)),
            StreamItem::Model(m) => pm.push(false, m.q_out_ul_s),
            StreamItem::DeltaP(d) => pd.push(false, d.delta_p_pa),
        }
        if data.parts_read() != read {
            read = data.parts_read();
            parts_read(read);
        }
    }
    let (warning, damage) = data.finish();
    warnings.extend(warning);
    let (crc_errors, link_dropped) = (data.crc_errors, data.link_dropped);
    let mut summary = core.emit_summary("Replayed", &mut bus);
    drain(&mut pq, &mut pm, &mut pd, &mut rows, &mut keep, &mut csv).map_err(ReplayError::Csv)?;
    if summary.q_av_source.as_deref() == Some("given")
        && data.run_config.contains_key("imported_from")
    {
        summary.q_av_source = Some("imported".into());
    }
    let (time_jumps, refused_inputs) = (core.time_jumps(), core.refused_inputs());
    if time_jumps > 0 || refused_inputs > 0 {
        warnings.push(format!(
            "{}: {time_jumps} timestamp jumps marked as gaps, {refused_inputs} inputs refused (see /log)",
            paths.first().map_or(String::new(), |p| p.display().to_string())
        ));
    }
    bus.finish();
    drop(bus);
    summary.output = paths
        .first()
        .map_or(String::new(), |p| p.display().to_string());
    summary.crc_errors = crc_errors;
    summary.dropped += link_dropped;
    let mut diff = BTreeMap::new();
    let mut compared = BTreeMap::new();
    diff.insert("q_measured_ul_s".to_string(), pq.max);
    diff.insert("q_model_out_ul_s".to_string(), pm.max);
    diff.insert("delta_p_pa".to_string(), pd.max);
    compared.insert(Topic::SignalQMeasured.name().to_string(), pq.pairs);
    compared.insert(Topic::ModelQ.name().to_string(), pm.pairs);
    compared.insert(Topic::SignalDeltaP.name().to_string(), pd.pairs);
    if pq.total_a != pq.total_b || pm.total_a != pm.total_b {
        diff.insert(
            "message_count_mismatch".into(),
            (pq.total_a as f64 - pq.total_b as f64).abs(),
        );
    }
    if let Some(w) = csv {
        w.flush().map_err(ReplayError::Csv)?;
    }
    if let (Some(r), Some(temp), Some(target)) = (out, &temp, output) {
        let closed = r.close();
        if let Err(source) = closed {
            let _ = std::fs::remove_file(temp);
            return Err(ReplayError::Write {
                path: target.to_path_buf(),
                source,
            });
        }
        std::fs::rename(temp, target).map_err(|source| ReplayError::Rename {
            path: target.to_path_buf(),
            source,
        })?;
    }
    Ok(ReplayReport {
        summary,
        recomputed_max_abs_diff: diff,
        compared,
        damage,
        time_jumps,
        refused_inputs,
        warnings,
    })
}
