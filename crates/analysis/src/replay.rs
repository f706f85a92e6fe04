//! Replay-and-compare: a recording's inputs fed through the host core again, the recomputed
//! measured flow, model flow and ΔP compared with what the recording holds, and optionally
//! the recomputed stream written to a new recording (`pumpbench replay`).
use pumpbench_host_core::core::{CoreError, HostCore, Summary};
use pumpbench_host_core::events::{Collected, Collector, EventBus, RunEvent};
use pumpbench_host_core::topics::{DeltaP, ModelQ, QMeasured};
use pumpbench_record::inputs::{feed, load_inputs_set, LoadError};
use pumpbench_record::recording::RecorderSubscriber;
use pumpbench_record::{RecordError, Recorder, RecorderOptions, RunMetadata, Topic};
use serde::Serialize;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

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

/// The recomputed signals.
#[derive(Default)]
struct Collect {
    q: Vec<QMeasured>,
    model: Vec<ModelQ>,
    dp: Vec<DeltaP>,
}

/// Replays `path`; the recomputed stream goes to `output` when given: the core's topics
/// recomputed, the unit status and faults, balance readings, log lines and link
/// statistics passed through, and a new `/run/summary`.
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
    let data = load_inputs_set(paths)?;
    let mut warnings: Vec<String> = data.warning.iter().cloned().collect();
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
    feed(&mut core, &data.inputs, &mut bus).map_err(ReplayError::Chain)?;
    let (rec_q, rec_model, rec_dp) = data.recorded;
    let (crc_errors, link_dropped) = (data.crc_errors, data.link_dropped);
    let mut summary = core.emit_summary("Replayed", &mut bus);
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
    let mut sink = Collect::default();
    for (_, e) in got.take() {
        match e {
            RunEvent::QMeasured(q) => sink.q.push(q),
            RunEvent::ModelQ(m) => sink.model.push(m),
            RunEvent::DeltaP(d) => sink.dp.push(d),
            _ => {}
        }
    }
    let mut diff = BTreeMap::new();
    let mut compared = BTreeMap::new();
    let mut max = |name: &str, a: &mut dyn Iterator<Item = (f64, f64)>| {
        let mut m = 0.0_f64;
        let mut n = 0;
        for (x, y) in a {
            n += 1;
            if x.is_nan() && y.is_nan() {
                continue;
            }
            m = m.max((x - y).abs());
            if x.is_nan() != y.is_nan() {
                m = f64::INFINITY;
            }
        }
        diff.insert(name.to_string(), m);
        n
    };
    let nq = max(
        "q_measured_ul_s",
        &mut sink
            .q
            .iter()
            .zip(rec_q.iter())
            .map(|(a, b)| (a.q_ul_s.unwrap_or(f64::NAN), b.q_ul_s.unwrap_or(f64::NAN))),
    );
    let nm = max(
        "q_model_out_ul_s",
        &mut sink
            .model
            .iter()
            .zip(rec_model.iter())
            .map(|(a, b)| (a.q_out_ul_s, b.q_out_ul_s)),
    );
    let nd = max(
        "delta_p_pa",
        &mut sink
            .dp
            .iter()
            .zip(rec_dp.iter())
            .map(|(a, b)| (a.delta_p_pa, b.delta_p_pa)),
    );
    compared.insert(Topic::SignalQMeasured.name().to_string(), nq);
    compared.insert(Topic::ModelQ.name().to_string(), nm);
    compared.insert(Topic::SignalDeltaP.name().to_string(), nd);
    if sink.q.len() != rec_q.len() || sink.model.len() != rec_model.len() {
        diff.insert(
            "message_count_mismatch".into(),
            (sink.q.len() as f64 - rec_q.len() as f64).abs(),
        );
    }
    let (q, model) = (std::mem::take(&mut sink.q), std::mem::take(&mut sink.model));
    drop(sink);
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
    Ok((
        ReplayReport {
            summary,
            recomputed_max_abs_diff: diff,
            compared,
            damage: data.damage,
            time_jumps,
            refused_inputs,
            warnings,
        },
        q,
        model,
    ))
}
