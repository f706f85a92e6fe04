//! The disk-space check of a run (issue 13), with the free space given by hand
//! ([`FreeSpaceSource`]): a run that cannot fit its duration is refused with the figures
//! before anything is written; a run whose free space falls below the margin gets a
//! warning on `/log` while it runs. (A unit test of the binary while the run plan is built
//! from the flags here.)

use crate::cli::run::plan;
use crate::cli::run::RunArgs;
use clap::Parser;
use pumpbench_host_core::events::Collected;
use pumpbench_host_core::events::Collector;
use pumpbench_host_core::events::RunEvent;
use pumpbench_record::Recording;
use pumpbench_runtime::disk::DiskError;
use pumpbench_runtime::disk::FreeSpaceSource;
use pumpbench_runtime::plan::execute;
use pumpbench_runtime::plan::PlanError;
use std::path::PathBuf;
use tokio_util::sync::CancellationToken;

#[derive(Parser)]
struct Cli {
    #[command(flatten)]
    run: RunArgs,
}

fn temp(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("pumpbench-disk-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    dir.join(name)
}

fn args(out: &std::path::Path, duration: &str) -> RunArgs {
    let out = out.display().to_string();
    Cli::parse_from([
        "run",
        "--sim",
        "--sim-clock",
        "virtual",
        "--duration",
        duration,
        "--quiet",
        "--overwrite",
        "--output",
        &out,
    ])
    .run
}

#[test]
fn a_run_that_cannot_fit_is_refused_with_the_figures() {
    let out = temp("refused.mcap");
    let mut p = plan(&args(&out, "3600")).unwrap();
    p.disk.as_mut().unwrap().source = FreeSpaceSource::Fixed(50_000_000);
    let err = execute(p, Vec::new(), CancellationToken::new()).unwrap_err();
    let PlanError::Disk(DiskError::TooLittleSpace {
        free_mb, need_mb, ..
    }) = &err
    else {
        panic!("{err}");
    };
    assert_eq!(*free_mb, 50.0);
    assert!(*need_mb > 100.0, "{err}");
    let text = err.to_string();
    assert!(
        text.contains("50 MB free") && text.contains("MB/h"),
        "{text}"
    );
    assert!(!out.exists(), "nothing is written before the refusal");
}

#[test]
fn low_free_space_during_the_run_is_a_warning_on_log() {
    let out = temp("warned.mcap");
    let mut p = plan(&args(&out, "40")).unwrap();
    {
        let d = p.disk.as_mut().unwrap();
        // Enough before the run (1 kB/s estimated for 40 s, 1.5 MB free, 1 MB margin): no
        // warning then; the real recording (~30 kB/s) drains it below the margin.
        d.bytes_per_s = 1000.0;
        d.margin_bytes = 1_000_000;
        d.source = FreeSpaceSource::Draining { start: 1_500_000 };
    }
    let logs = Collected::default();
    let sub = Collector::new(logs.clone(), |e| matches!(e, RunEvent::Log(_)));
    let report = execute(p, vec![Box::new(sub)], CancellationToken::new()).unwrap();
    report.closed.unwrap();
    let warnings: Vec<(f64, String)> = logs
        .take()
        .into_iter()
        .filter_map(|(_, e)| match e {
            RunEvent::Log(l) if l.name == "pumpbench.disk" => Some((l.t_s, l.message)),
            _ => None,
        })
        .collect();
    assert!(!warnings.is_empty(), "no disk warning");
    assert!(
        warnings[0].0 > 0.0,
        "during the run, not before: {warnings:?}"
    );
    assert!(warnings[0].1.contains("disk space low"), "{warnings:?}");
    // On /log in the recording too.
    let rec = Recording::open(&out).unwrap();
    let n = rec
        .messages()
        .unwrap()
        .into_iter()
        .filter(|m| {
            m.topic == "/log" && String::from_utf8_lossy(&m.data).contains("disk space low")
        })
        .count();
    assert_eq!(n, warnings.len());
    let _ = std::fs::remove_file(&out);
}

fn args_with(out: &std::path::Path, extra: &[&str]) -> RunArgs {
    let out = out.display().to_string();
    let mut argv = vec![
        "run",
        "--sim",
        "--sim-clock",
        "virtual",
        "--quiet",
        "--overwrite",
        "--output",
        &out,
    ];
    argv.extend_from_slice(extra);
    Cli::parse_from(argv).run
}

#[test]
fn a_file_longer_than_replay_and_fit_read_is_warned_about_with_the_split_that_fits() {
    use pumpbench_runtime::plan::readable_span_s;
    use pumpbench_runtime::plan::readable_span_warning;
    let out = temp("long.mcap");
    // 10 kHz × 5 channels: about 0.36 MB/s of JSON payload, so the reader's 2 GiB of
    // message payloads per file are about 1.6 h, the tightest of the per-file limits.
    let day = plan(&args_with(
        &out,
        &["--sample-rate-hz", "10000", "--duration", "24h"],
    ))
    .unwrap();
    let span_h = readable_span_s(&day) / 3600.0;
    assert!((1.5..1.8).contains(&span_h), "{span_h} h");
    let w = readable_span_warning(&day).expect("a warning for 24 h in one file");
    assert!(
        w.contains("24.0 h") && w.contains("--split-every 90min") && w.contains("10000 Hz"),
        "{w}"
    );
    // Split within the limit (by time or by size): no warning.
    for split in [
        ["--split-every", "1h"],
        ["--split-every", "90min"],
        ["--split-size", "500"],
    ] {
        let mut extra = vec!["--sample-rate-hz", "10000", "--duration", "24h"];
        extra.extend_from_slice(&split);
        let p = plan(&args_with(&out, &extra)).unwrap();
        assert_eq!(readable_span_warning(&p), None, "{split:?}");
    }
    // A split above the limit is warned about too.
    let p = plan(&args_with(
        &out,
        &[
            "--sample-rate-hz",
            "10000",
            "--duration",
            "24h",
            "--split-every",
            "4h",
        ],
    ))
    .unwrap();
    assert!(readable_span_warning(&p).unwrap().contains("4.0 h"));
    // The default rate (1 kHz): an hour is far inside; a day is not (about 0.1 MB/s of
    // payload: 2 GiB in about 6 h).
    let p = plan(&args_with(&out, &["--duration", "1h"])).unwrap();
    assert_eq!(readable_span_warning(&p), None);
    let p = plan(&args_with(&out, &["--duration", "24h"])).unwrap();
    let w = readable_span_warning(&p).unwrap();
    assert!(w.contains("--split-every 6h"), "{w}");
}

#[test]
fn the_split_warning_is_on_log_before_the_run() {
    let out = temp("warned-split.mcap");
    let mut p = plan(&args_with(
        &out,
        &["--sample-rate-hz", "10000", "--duration", "24h"],
    ))
    .unwrap();
    // Whatever this machine's free space: 1 TB (the disk check is another test's).
    p.disk.as_mut().unwrap().source = FreeSpaceSource::Fixed(1_000_000_000_000);
    let cancel = CancellationToken::new();
    cancel.cancel(); // the run stops at once, with a finished file
    let report = execute(p, Vec::new(), cancel).unwrap();
    report.closed.unwrap();
    let rec = Recording::open(&out).unwrap();
    let logs: Vec<String> = rec
        .messages()
        .unwrap()
        .into_iter()
        .filter(|m| m.topic == "/log")
        .map(|m| String::from_utf8_lossy(&m.data).into_owned())
        .collect();
    assert!(
        logs.iter()
            .any(|l| l.contains("pumpbench.recording") && l.contains("--split-every 90min")),
        "{logs:#?}"
    );
    let _ = std::fs::remove_file(&out);
}
