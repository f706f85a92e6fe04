//! `pumpbench replay FILE.mcap`: re-runs the signal chain and the model over a recording's
//! raw samples, step events and balance readings, reports the same summary as `run`, and
//! checks the recomputed channels against the recorded ones.

use crate::record::topics::{DeltaP, ModelQ, QMeasured};
use crate::record::{Recorder, RecorderOptions, RunMetadata, Topic};
use crate::service::core::{HostCore, Summary};
use crate::service::events::{Collected, Collector, EventBus, RunEvent};
use crate::service::inputs::{feed, load_inputs_set};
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
    replay_files(&[path.to_path_buf()], output)
}

/// Replays one run recorded in `paths` (one file, or the parts of a split recording) as
/// [`replay_file`] does one file.
pub fn replay_files(
    paths: &[PathBuf],
    output: Option<&Path>,
) -> Result<(ReplayReport, Vec<QMeasured>, Vec<ModelQ>)> {
    let data = load_inputs_set(paths)?;
    if let Some(w) = &data.warning {
        eprintln!("warning: {w}");
    }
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
    feed(&mut core, &data.inputs, &mut bus)?;
    let (rec_q, rec_model, rec_dp) = data.recorded;
    let (crc_errors, link_dropped) = (data.crc_errors, data.link_dropped);
    let mut summary = core.emit_summary("Replayed", &mut bus);
    if summary.q_av_source.as_deref() == Some("given") && data.run_config.contains_key("imported_from") {
        summary.q_av_source = Some("imported".into());
    }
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
        if let Err(e) = closed {
            let _ = std::fs::remove_file(temp);
            return Err(e).with_context(|| format!("writing {}", target.display()));
        }
        std::fs::rename(temp, target).with_context(|| format!("writing {}", target.display()))?;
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
        let [file] = files.as_slice() else {
            bail!(
                "--live and --foxglove replay one file; {} were given",
                files.len()
            );
        };
        return super::live::replay_live(file, &a.live);
    }
    let (report, q, model) = replay_files(files, a.output.as_deref())?;
    if let Some(path) = &a.csv {
        let mut w = crate::analysis::output::AtomicFile::create(path, a.overwrite)?;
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
        w.commit()?;
    }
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
