//! `pumpbench replay FILE.mcap`: re-runs the signal chain and the model over a recording's
//! raw samples, step events and balance readings, reports the same summary as `run`, and
//! checks the recomputed channels against the recorded ones.

use crate::record::reader::{read_tolerant, RecordedMessage, StreamEnd};
use crate::record::topics::{
    BalanceReading, DeltaP, LinkGap, LinkStats, ModelQ, QMeasured, RawBatch, UnitStep,
};
use crate::record::{
    Nanos, Recorder, RecorderOptions, Recording, RunMetadata, Topic, TopicMessage,
};
use crate::service::core::{CoreConfig, HostCore, Sink, Summary};
use crate::service::inputs::{feed, CoreInput};
use anyhow::{bail, Context, Result};
use clap::Args;
use firmware_protocol::{SampleBatch, SampleCounts, UnitMicros};
use serde::Serialize;
use std::collections::BTreeMap;
use std::io::Write;
use std::path::{Path, PathBuf};

/// Arguments of `pumpbench replay`.
#[derive(Debug, Args)]
pub struct ReplayArgs {
    /// The recording.
    pub file: PathBuf,
    /// Print the summary as JSON (the same object as `run --json`, plus the comparison).
    #[arg(long)]
    pub json: bool,
    /// Write the recomputed channels to a new MCAP file.
    #[arg(long)]
    pub output: Option<PathBuf>,
    /// Export the recomputed decimated samples as CSV.
    #[arg(long)]
    pub csv: Option<PathBuf>,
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
}

/// Collects recomputed messages (and forwards them to a new recording if asked).
struct Collect {
    q: Vec<QMeasured>,
    model: Vec<ModelQ>,
    dp: Vec<DeltaP>,
    out: Option<crate::record::RecordSender>,
}

impl Sink for Collect {
    fn put<M: TopicMessage>(&mut self, log_time: Nanos, msg: &M) {
        if let Some(o) = &self.out {
            let _ = o.try_record(log_time, msg);
        }
        match M::TOPIC {
            Topic::SignalQMeasured | Topic::ModelQ | Topic::SignalDeltaP => {
                if let Ok(v) = serde_json::to_value(msg) {
                    match M::TOPIC {
                        Topic::SignalQMeasured => {
                            self.q.extend(serde_json::from_value::<QMeasured>(v).ok())
                        }
                        Topic::ModelQ => {
                            self.model.extend(serde_json::from_value::<ModelQ>(v).ok())
                        }
                        _ => self.dp.extend(serde_json::from_value::<DeltaP>(v).ok()),
                    }
                }
            }
            _ => {}
        }
    }
}

/// The metadata and messages of a recording. An unfinished file (the recorder was killed,
/// or the disk filled up) is read up to its last whole chunk, with a warning on stderr.
fn load(path: &Path) -> Result<(Metadata, Vec<RecordedMessage>)> {
    let rec = Recording::open(path).with_context(|| format!("opening {}", path.display()))?;
    let whole = rec.metadata().and_then(|m| Ok((m, rec.messages()?)));
    let err = match whole {
        Ok(pair) => return Ok(pair),
        Err(e) => e,
    };
    let partial = match read_tolerant(path) {
        Ok(t) if !t.end.is_complete() && t.metadata.contains_key("run_config") => t,
        _ => return Err(err).with_context(|| format!("reading {}", path.display())),
    };
    let at = match &partial.end {
        StreamEnd::Truncated { bytes_read, error } => format!("after {bytes_read} bytes: {error}"),
        StreamEnd::Io { bytes_read, error } => format!("after {bytes_read} bytes: {error}"),
        StreamEnd::Complete => String::new(),
    };
    eprintln!(
        "warning: {} is unfinished (it ends {at}); replaying the {} messages before that",
        path.display(),
        partial.messages.len()
    );
    Ok((partial.metadata, partial.messages))
}

type Metadata = BTreeMap<String, BTreeMap<String, String>>;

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
    pub recorded: (Vec<QMeasured>, Vec<ModelQ>, Vec<DeltaP>),
    /// The last `/link/stats`: CRC errors and link drops.
    pub crc_errors: u64,
    /// Messages the link dropped.
    pub link_dropped: u64,
}

/// Reads and decodes a recording (an unfinished one up to its last whole chunk).
pub fn load_inputs(path: &Path) -> Result<CoreInputs> {
    let (meta, messages) = load(path)?;
    let run_config = meta
        .get("run_config")
        .with_context(|| format!("{}: no run_config metadata", path.display()))?
        .clone();
    let core_json = run_config
        .get("core_config")
        .with_context(|| format!("{}: run_config has no core_config", path.display()))?;
    let cfg: CoreConfig = serde_json::from_str(core_json)
        .with_context(|| format!("{}: bad core_config", path.display()))?;
    let (mut rec_q, mut rec_model, mut rec_dp) = (Vec::new(), Vec::new(), Vec::new());
    let (mut crc_errors, mut link_dropped) = (0, 0);
    let mut inputs = Vec::new();
    for m in &messages {
        match m.topic() {
            Some(Topic::UnitStep) => {
                let s: UnitStep = m.decode(path)?;
                let lines = s.lines.to_line_states().with_context(|| {
                    format!(
                        "{}: bad line code in /unit/step {}",
                        path.display(),
                        m.sequence
                    )
                })?;
                inputs.push(CoreInput::Step {
                    step_index: s.step_index,
                    cycle_index: s.cycle_index,
                    t_unit_us: s.t_unit_us,
                    lines,
                });
            }
            Some(Topic::UnitRawBatch) => {
                let b: RawBatch = m.decode(path)?;
                let counts = SampleCounts::from_slice(&b.counts).map_err(|_| {
                    anyhow::anyhow!(
                        "{}: raw batch {} holds too many counts",
                        path.display(),
                        m.sequence
                    )
                })?;
                inputs.push(CoreInput::Batch(Box::new(SampleBatch {
                    t_first_us: UnitMicros(b.t0_us),
                    sample_period_us: b.dt_us,
                    sequence: b.sequence,
                    channel_count: b.channel_count,
                    counts,
                })));
            }
            Some(Topic::LinkGap) => {
                let g: LinkGap = m.decode(path)?;
                if g.event == LinkGap::LOST {
                    inputs.push(CoreInput::Lost(g.reason));
                } else if g.event == LinkGap::RESUMED {
                    inputs.push(CoreInput::Restored(g.wall_gap_s, g.attempts));
                }
            }
            Some(Topic::BalanceReading) => {
                let r: BalanceReading = m.decode(path)?;
                inputs.push(CoreInput::Balance(r.t_s, r.mass_g * 1e-3));
            }
            Some(Topic::SignalQMeasured) => rec_q.push(m.decode::<QMeasured>(path)?),
            Some(Topic::ModelQ) => rec_model.push(m.decode::<ModelQ>(path)?),
            Some(Topic::SignalDeltaP) => rec_dp.push(m.decode::<DeltaP>(path)?),
            Some(Topic::LinkStats) => {
                let s: LinkStats = m.decode(path)?;
                crc_errors = s.crc_errors;
                link_dropped = s.dropped;
            }
            _ => {}
        }
    }
    Ok(CoreInputs {
        run_config,
        cfg,
        inputs,
        recorded: (rec_q, rec_model, rec_dp),
        crc_errors,
        link_dropped,
    })
}

/// Replays `path`; the recomputed channels go to `output` when given.
pub fn replay_file(
    path: &Path,
    output: Option<&Path>,
) -> Result<(ReplayReport, Vec<QMeasured>, Vec<ModelQ>)> {
    let data = load_inputs(path)?;
    let mut core = HostCore::new(data.cfg.clone()).context("rebuilding the signal chain")?;
    let out = match output {
        Some(o) => {
            let mut m = RunMetadata {
                run_config: data.run_config.clone(),
                ..RunMetadata::default()
            };
            m.run_config
                .insert("replayed_from".into(), path.display().to_string());
            Some(Recorder::create_with(
                o,
                &m,
                &RecorderOptions {
                    overwrite: true,
                    create_dirs: true,
                    ..RecorderOptions::default()
                },
            )?)
        }
        None => None,
    };
    let mut sink = Collect {
        q: Vec::new(),
        model: Vec::new(),
        dp: Vec::new(),
        out: out.as_ref().map(|r| r.sender()),
    };
    feed(&mut core, &data.inputs, &mut sink)?;
    let (rec_q, rec_model, rec_dp) = data.recorded;
    let (crc_errors, link_dropped) = (data.crc_errors, data.link_dropped);
    let mut summary = core.summary();
    summary.output = path.display().to_string();
    summary.crc_errors = crc_errors;
    summary.dropped += link_dropped;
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
            .map(|(a, b)| (a.q_ul_s, b.q_ul_s)),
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
    if let Some(r) = out {
        r.close()?;
    }
    Ok((
        ReplayReport {
            summary,
            recomputed_max_abs_diff: diff,
            compared,
        },
        q,
        model,
    ))
}

/// Runs `pumpbench replay`.
pub fn run(a: ReplayArgs) -> Result<u8> {
    if !a.file.exists() {
        bail!("{}: no such file", a.file.display());
    }
    let (report, q, model) = replay_file(&a.file, a.output.as_deref())?;
    if let Some(path) = &a.csv {
        let mut w = std::io::BufWriter::new(
            std::fs::File::create(path).with_context(|| format!("creating {}", path.display()))?,
        );
        writeln!(
            w,
            "t_s,q_measured_ul_s,calibrated,q_model_out_ul_s,q_model_in_ul_s,q_model_c_ul_s"
        )?;
        for (a, b) in q.iter().zip(model.iter()) {
            writeln!(
                w,
                "{},{},{},{},{},{}",
                a.t_s, a.q_ul_s, a.calibrated, b.q_out_ul_s, b.q_in_ul_s, b.q_c_ul_s
            )?;
        }
        w.flush()?;
    }
    if a.json {
        println!("{}", serde_json::to_string(&report)?);
    } else {
        super::run::print_summary(&report.summary);
        for (k, v) in &report.recomputed_max_abs_diff {
            println!("recomputed vs recorded, max |Δ| {k}: {v:.3e}");
        }
    }
    Ok(0)
}
