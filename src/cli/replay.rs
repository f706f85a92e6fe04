//! `pumpbench replay FILE.mcap`: re-runs the signal chain and the model over a recording's
//! raw samples, step events and balance readings, reports the same summary as `run`, and
//! checks the recomputed channels against the recorded ones.

use crate::record::topics::{ModelQ, QMeasured};
use crate::record::{Recorder, RecorderOptions, RunMetadata, Topic};
use crate::service::core::{CoreError, HostCore, Summary};
use crate::service::events::{Collected, Collector, EventBus, RunEvent};
use crate::service::inputs::{describe, feed_one, InputStream, StreamItem};
use crate::service::recording::RecorderSubscriber;
use anyhow::{bail, Context, Result};
use clap::Args;
use serde::Serialize;
use std::collections::{BTreeMap, VecDeque};
use std::io::Write;
use std::path::{Path, PathBuf};

/// Arguments of `pumpbench replay`.
#[derive(Debug, Args)]
pub struct ReplayArgs {
    /// The recording: one file, the parts of a split recording (`run-0000.mcap
    /// run-0001.mcap …`, in any order) or a folder holding them, replayed as one run.
    #[arg(required = true, value_name = "FILE")]
    pub files: Vec<PathBuf>,
    /// Print the summary as JSON (the same object as `run --json`, plus the comparison).
    #[arg(long)]
    pub json: bool,
    /// Write the recomputed channels to a new MCAP file.
    #[arg(long)]
    pub output: Option<PathBuf>,
    /// Export the recomputed decimated samples as CSV.
    #[arg(long)]
    pub csv: Option<PathBuf>,
    /// Replace --output or --csv if it exists.
    #[arg(long)]
    pub overwrite: bool,
    /// Play the recording on the live page (`--live [ADDR]`; pause, speed, seek).
    #[command(flatten)]
    pub live: super::live::LiveArgs,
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
    pub damage: Option<crate::service::inputs::DamageReport>,
    /// Timestamp jumps in the recording, bridged as gaps (also counted in `gaps`).
    pub time_jumps: u64,
    /// Batches and step events the core refused (values out of range), logged.
    pub refused_inputs: u64,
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
/// `replay` itself holds nothing that grows with the recording).
pub fn replay_file(
    path: &Path,
    output: Option<&Path>,
) -> Result<(ReplayReport, Vec<QMeasured>, Vec<ModelQ>)> {
    let mut kept = (Vec::new(), Vec::new());
    let report = replay_stream(&[path.to_path_buf()], output, None, Some(&mut kept))?;
    Ok((report, kept.0, kept.1))
}

/// Replays one run recorded in `paths` (one file, or the parts of a split recording) as
/// [`replay_file`] does one file.
pub fn replay_files(
    paths: &[PathBuf],
    output: Option<&Path>,
) -> Result<(ReplayReport, Vec<QMeasured>, Vec<ModelQ>)> {
    let mut kept = (Vec::new(), Vec::new());
    let report = replay_stream(paths, output, None, Some(&mut kept))?;
    Ok((report, kept.0, kept.1))
}

/// The recomputed samples a replay keeps for its caller.
type Kept = (Vec<QMeasured>, Vec<ModelQ>);

/// Replays one run as a stream: the recording is read chunk by chunk, every input fed to
/// the core as it comes, the recomputed channels compared with the recorded ones in order
/// (and written to `csv` as they come); memory does not grow with the recording unless
/// `keep` asks for the recomputed samples.
pub fn replay_stream(
    paths: &[PathBuf],
    output: Option<&Path>,
    mut csv: Option<&mut dyn Write>,
    mut keep: Option<&mut Kept>,
) -> Result<ReplayReport> {
    let mut data = InputStream::open(paths)?;
    let mut core = HostCore::new(data.cfg.clone()).context("rebuilding the signal chain")?;
    // The new recording is written under a temporary name beside it and renamed into
    // place once complete (the caller has applied the --overwrite rule).
    let temp = output.map(|o| crate::analysis::output::temp_beside(o, "tmp"));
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
    let (mut pq, mut pm, mut pd) = (
        Pairing::default(),
        Pairing::default(),
        Pairing::default(),
    );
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
                        k.0.push(q.clone());
                    }
                    if csv.is_some() {
                        rows.q.push_back(q);
                    }
                }
                RunEvent::ModelQ(m) => {
                    pm.push(true, m.q_out_ul_s);
                    if let Some(k) = keep.as_deref_mut() {
                        k.1.push(m.clone());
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
        writeln!(
            w,
            "t_s,q_measured_ul_s,calibrated,q_model_out_ul_s,q_model_in_ul_s,q_model_c_ul_s"
        )?;
    }
    while let Some(item) = data.next_item()? {
        match item {
            StreamItem::Input(input) => {
                feed_one(&mut core, &input, &mut bus).map_err(|e| CoreError::At {
                    input: describe(i, &input),
                    source: Box::new(e),
                })?;
                i += 1;
                drain(&mut pq, &mut pm, &mut pd, &mut rows, &mut keep, &mut csv)?;
            }
            StreamItem::Q(q) => pq.push(false, q.q_ul_s.unwrap_or(f64::NAN)),
            StreamItem::Model(m) => pm.push(false, m.q_out_ul_s),
            StreamItem::DeltaP(d) => pd.push(false, d.delta_p_pa),
        }
    }
    let (warning, damage) = data.finish();
    if let Some(w) = &warning {
        eprintln!("warning: {w}");
    }
    let (crc_errors, link_dropped) = (data.crc_errors, data.link_dropped);
    let mut summary = core.emit_summary("Replayed", &mut bus);
    drain(&mut pq, &mut pm, &mut pd, &mut rows, &mut keep, &mut csv)?;
    let (time_jumps, refused_inputs) = (core.time_jumps(), core.refused_inputs());
    if time_jumps > 0 || refused_inputs > 0 {
        eprintln!(
            "warning: {}: {time_jumps} timestamp jumps marked as gaps, {refused_inputs} inputs refused (see /log)",
            paths.first().map_or(String::new(), |p| p.display().to_string())
        );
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
        w.flush()?;
    }
    if let (Some(r), Some(temp), Some(target)) = (out, &temp, output) {
        let closed = r.close();
        if let Err(e) = closed {
            let _ = std::fs::remove_file(temp);
            return Err(e).with_context(|| format!("writing {}", target.display()));
        }
        std::fs::rename(temp, target).with_context(|| format!("writing {}", target.display()))?;
    }
    Ok(ReplayReport {
        summary,
        recomputed_max_abs_diff: diff,
        compared,
        damage,
        time_jumps,
        refused_inputs,
    })
}

/// Runs `pumpbench replay`.
pub fn run(a: ReplayArgs) -> Result<u8> {
    let files = super::fit::expand_recordings(&a.files)?;
    let runs = crate::service::inputs::group_runs(&files);
    let [files] = runs.as_slice() else {
        bail!(
            "{} runs given ({}): replay takes one run, a file or the parts of one split recording",
            runs.len(),
            runs.iter()
                .map(|r| r[0].display().to_string())
                .collect::<Vec<_>>()
                .join(", ")
        );
    };
    let outputs = [
        ("--output", a.output.as_deref()),
        ("--csv", a.csv.as_deref()),
    ];
    let inputs: Vec<(&str, &Path)> = files.iter().map(|f| ("FILE", f.as_path())).collect();
    super::paths::refuse_clashes(&inputs, &outputs)?;
    for (flag, path) in outputs {
        if let Some(p) = path.filter(|p| p.exists() && !a.overwrite) {
            bail!(
                "{flag} {} already exists (give --overwrite to replace it)",
                p.display()
            );
        }
    }
    if a.live.live.is_some() || a.live.foxglove.is_some() || a.live.live_control {
        return super::live::replay_live(files, &a.live);
    }
    let report = match &a.csv {
        Some(path) => {
            let mut w = crate::analysis::output::AtomicFile::create(path, a.overwrite)?;
            let r = replay_stream(files, a.output.as_deref(), Some(&mut w), None)?;
            w.commit()?;
            r
        }
        None => replay_stream(files, a.output.as_deref(), None, None)?,
    };
    if a.json {
        outln!("{}", serde_json::to_string(&report)?);
    } else {
        super::run::print_summary(&report.summary)?;
        for (k, v) in &report.recomputed_max_abs_diff {
            outln!("recomputed vs recorded, max |Δ| {k}: {v:.3e}");
        }
    }
    Ok(0)
}
