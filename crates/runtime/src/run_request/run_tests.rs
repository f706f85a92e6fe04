//! The disk-space check of a planned run (issue 13), with the free space given by hand
//! ([`FreeSpaceSource`]): a run that cannot fit its duration is refused with the figures
//! before anything is written; a run whose free space falls below the margin gets a
//! warning on `/log` while it runs.
#![allow(
    clippy::field_reassign_with_default,
    reason = "requests are built as a caller outside the crate must: the type is non_exhaustive"
)]

use super::{plan_run, RunRequest};
use crate::{
    disk::{DiskError, FreeSpaceSource},
    plan::{execute, ClockKind, PlanError, RunPlan},
};
use pumpbench_host_core::events::{Collected, Collector, RunEvent};
use pumpbench_record::Recording;
use std::{path::PathBuf, time::Duration};
use tokio_util::sync::CancellationToken;

fn temp(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("pumpbench-disk-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    dir.join(name)
}

/// A simulated run on the virtual clock into `out` (replaced if it exists), as changed.
fn planned(out: &std::path::Path, change: impl FnOnce(&mut RunRequest)) -> RunPlan {
    let mut r = RunRequest::default();
    r.clock = ClockKind::Virtual;
    r.overwrite = true;
    r.output = Some(out.to_path_buf());
    change(&mut r);
    plan_run(&r).unwrap().plan
}

#[test]
fn a_run_that_cannot_fit_is_refused_with_the_figures() {
    let out = temp("refused.mcap");
    let mut p = planned(&out, |r| r.duration = Some(Duration::from_secs(3600)));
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
    let mut p = planned(&out, |r| r.duration = Some(Duration::from_secs(40)));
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

/// A day in one file is read back as a stream: `run` no longer warns about its span.
#[test]
fn a_day_in_one_file_is_not_warned_about() {
    let out = temp("warned-split.mcap");
    let mut p = planned(&out, |r| {
        r.sample_rate_hz = 10_000;
        r.duration = Some(Duration::from_secs(86_400));
    });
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
    assert!(!logs.is_empty(), "the run's start is on /log");
    assert!(
        !logs.iter().any(|l| l.contains("--split-every")),
        "{logs:#?}"
    );
    let _ = std::fs::remove_file(&out);
}
