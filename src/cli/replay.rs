//! `pumpbench replay FILE.mcap`: re-runs the signal chain and the model over a recording's
//! raw samples, step events and balance readings, reports the same summary as `run`, and
//! checks the recomputed channels against the recorded ones.

use crate::record::topics::{DeltaP, ModelQ, QMeasured};
use crate::record::{Recorder, RecorderOptions, RunMetadata, Topic};
use crate::service::core::{HostCore, Summary};
use crate::service::events::{Collected, Collector, EventBus, RunEvent};
use crate::service::inputs::{feed, load_inputs};
use crate::service::recording::RecorderSubscriber;
use anyhow::{bail, Context, Result};
use clap::Args;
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
) -> Result<(ReplayReport, Vec<QMeasured>, Vec<ModelQ>)> {
    let data = load_inputs(path)?;
    if let Some(w) = &data.warning {
        eprintln!("warning: {w}");
    }
    let mut core = HostCore::new(data.cfg.clone()).context("rebuilding the signal chain")?;
    let out = match output {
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
        rc.insert("replayed_from".into(), path.display().to_string());
        bus.subscribe(Box::new(RecorderSubscriber::new(r.sender(), rc, true)));
    }
    let got = Collected::default();
    bus.subscribe(Box::new(Collector::new(got.clone(), |e| {
        matches!(
            e,
            RunEvent::QMeasured(_) | RunEvent::ModelQ(_) | RunEvent::DeltaP(_)
        )
    })));
    feed(&mut core, &data.inputs, &mut bus)?;
    let (rec_q, rec_model, rec_dp) = data.recorded;
    let (crc_errors, link_dropped) = (data.crc_errors, data.link_dropped);
    let mut summary = core.emit_summary("Replayed", &mut bus);
    let (time_jumps, refused_inputs) = (core.time_jumps(), core.refused_inputs());
    if time_jumps > 0 || refused_inputs > 0 {
        eprintln!(
            "warning: {}: {time_jumps} timestamp jumps marked as gaps, {refused_inputs} inputs refused (see /log)",
            path.display()
        );
    }
    bus.finish();
    drop(bus);
    summary.output = path.display().to_string();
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
    if let Some(r) = out {
        r.close()?;
    }
    Ok((
        ReplayReport {
            summary,
            recomputed_max_abs_diff: diff,
            compared,
            damage: data.damage,
            time_jumps,
            refused_inputs,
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
    let outputs = [
        ("--output", a.output.as_deref()),
        ("--csv", a.csv.as_deref()),
    ];
    super::paths::refuse_clashes(&[("FILE", a.file.as_path())], &outputs)?;
    if a.live.live.is_some() || a.live.foxglove.is_some() || a.live.live_control {
        return super::live::replay_live(&a.file, &a.live);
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
                a.t_s,
                a.q_ul_s.map_or(String::new(), |q| q.to_string()),
                a.calibrated,
                b.q_out_ul_s,
                b.q_in_ul_s,
                b.q_c_ul_s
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
