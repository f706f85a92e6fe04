//! Disk space for long runs: before the run, the bytes a recording needs (an estimate from
//! the configuration) against the free space where it goes, refusing a run that cannot
//! fit its duration and warning when less than a margin would be left; during the run,
//! the free space checked every [`CHECK_EVERY_S`] of run time, with a warning on `/log`
//! (and so on the status line) while less than the margin is left. The free space comes
//! from a [`FreeSpaceSource`], so tests give it by hand. The recorder's own stop on a full
//! disk (the first write error) stays as it is.

use pumpbench_host_core::{
    events::{LogLevel, LogLine, RunEvent, Subscriber},
    Nanos,
};
use std::path::{Path, PathBuf};

/// Run time between free-space checks during a run, s.
pub const CHECK_EVERY_S: f64 = 10.0;

/// Bytes per second of recording per sample per second per channel (the raw batches as
/// zstd-compressed JSON), measured on `--sim` recordings: 31 kB/s at 1 kHz, 84 kB/s at
/// 10 kHz (5 channels).
const BYTES_PER_CHANNEL_SAMPLE: f64 = 1.2;
/// Bytes per second of the decimated topics (100 rows/s), the unit's status, the balance
/// and the log, measured likewise.
const BYTES_PER_S_FIXED: f64 = 25_000.0;
/// Safety factor on the estimate (real sensor noise compresses less well than the
/// simulated one).
const ESTIMATE_MARGIN: f64 = 1.25;

/// Where the free space comes from.
#[derive(Debug, Clone, PartialEq, Default)]
pub enum FreeSpaceSource {
    /// The file system's (statvfs: blocks available to an unprivileged user).
    #[default]
    System,
    /// A fixed figure, bytes (tests).
    Fixed(u64),
    /// A figure that falls as the run records: `start` bytes − the recorder's bytes
    /// written (tests of the warning during a run).
    Draining {
        /// Free bytes before the run.
        start: u64,
    },
}

impl FreeSpaceSource {
    /// Free bytes where `dir` is; `written` bytes recorded so far.
    pub fn free_bytes(&self, dir: &Path, written: u64) -> Result<u64, DiskError> {
        match self {
            FreeSpaceSource::System => {
                let s = nix::sys::statvfs::statvfs(dir).map_err(|e| DiskError::Statvfs {
                    dir: dir.to_path_buf(),
                    reason: e.to_string(),
                })?;
                #[allow(clippy::useless_conversion)] // u32 or u64 depending on the platform
                let (avail, frag) = (
                    u64::from(s.blocks_available()),
                    u64::from(s.fragment_size()),
                );
                Ok(avail.saturating_mul(frag))
            }
            FreeSpaceSource::Fixed(b) => Ok(*b),
            FreeSpaceSource::Draining { start } => Ok(start.saturating_sub(written)),
        }
    }
}

/// The disk-space settings of a run.
#[derive(Debug, Clone, PartialEq)]
pub struct DiskPlan {
    /// Estimated recording rate, bytes/s ([`estimate_bytes_per_s`]).
    pub bytes_per_s: f64,
    /// Warn when less than this would be left, bytes.
    pub margin_bytes: u64,
    /// Where the free space comes from.
    pub source: FreeSpaceSource,
}

/// Estimated recording rate, bytes/s, of `channels` channels at `sample_rate_hz`
/// (with a 25 % margin).
pub fn estimate_bytes_per_s(channels: u32, sample_rate_hz: u32) -> f64 {
    ESTIMATE_MARGIN
        * (BYTES_PER_CHANNEL_SAMPLE * f64::from(channels) * f64::from(sample_rate_hz)
            + BYTES_PER_S_FIXED)
}

/// A run the disk cannot hold.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum DiskError {
    /// Less free space than the run needs.
    #[error(
        "{dir} has {free_mb:.0} MB free; {duration_h:.2} h of recording at about {mb_per_h:.0} MB/h (estimated from the sample rate and channels) needs {need_mb:.0} MB: free some space, write elsewhere (--output), shorten --duration or lower --sample-rate-hz"
    )]
    TooLittleSpace {
        /// The folder.
        dir: PathBuf,
        /// Free, MB.
        free_mb: f64,
        /// Needed, MB.
        need_mb: f64,
        /// The run's duration, h.
        duration_h: f64,
        /// The estimated rate, MB/h.
        mb_per_h: f64,
    },
    /// The free space could not be read.
    #[error("reading the free space of {dir}: {reason}")]
    Statvfs {
        /// The folder.
        dir: PathBuf,
        /// Why.
        reason: String,
    },
}

/// The folder a recording goes into (its parent, or `.`).
pub fn recording_dir(output: &Path) -> PathBuf {
    match output.parent() {
        Some(p) if !p.as_os_str().is_empty() => {
            // The folder may not exist yet (it is created): its nearest existing ancestor.
            let mut d = p.to_path_buf();
            while !d.exists() {
                match d.parent() {
                    Some(up) if !up.as_os_str().is_empty() => d = up.to_path_buf(),
                    _ => return PathBuf::from("."),
                }
            }
            d
        }
        _ => PathBuf::from("."),
    }
}

/// Before the run: refuses a run of `duration_s` that cannot fit in the free space at
/// `dir`; returns a warning when less than the margin would be left (or, without a
/// duration, how long the free space lasts).
pub fn check_before_run(
    plan: &DiskPlan,
    dir: &Path,
    duration_s: Option<f64>,
) -> Result<Option<String>, DiskError> {
    let free = plan.source.free_bytes(dir, 0)?;
    let mb = |b: f64| b / 1e6;
    let mb_per_h = mb(plan.bytes_per_s * 3600.0);
    let lasts_h = free as f64 / plan.bytes_per_s / 3600.0;
    let Some(d) = duration_s else {
        return Ok(
            (free < plan.margin_bytes.saturating_mul(2)).then(|| {
                format!(
                    "{} has {:.0} MB free: about {lasts_h:.1} h of recording at about {mb_per_h:.0} MB/h",
                    dir.display(),
                    mb(free as f64)
                )
            }),
        );
    };
    let need = plan.bytes_per_s * d;
    if (free as f64) < need {
        return Err(DiskError::TooLittleSpace {
            dir: dir.to_path_buf(),
            free_mb: mb(free as f64),
            need_mb: mb(need),
            duration_h: d / 3600.0,
            mb_per_h,
        });
    }
    let left = free as f64 - need;
    Ok((left < plan.margin_bytes as f64).then(|| {
        format!(
            "{} has {:.0} MB free; the run needs about {:.0} MB ({mb_per_h:.0} MB/h), leaving {:.0} MB, less than the {:.0} MB margin (--disk-margin-mb)",
            dir.display(),
            mb(free as f64),
            mb(need),
            mb(left),
            mb(plan.margin_bytes as f64)
        )
    }))
}

/// During the run: checks the free space every [`CHECK_EVERY_S`] of run time and, while
/// less than the margin is left, puts a warning on `/log` (first when it falls below the
/// margin, then each time it halves). Reads the recorder's bytes written through `written`.
pub struct DiskWatch {
    plan: DiskPlan,
    dir: PathBuf,
    written: Box<dyn Fn() -> u64 + Send>,
    next_check_s: f64,
    /// The free space at the last warning, bytes.
    warned_at: Option<u64>,
    pending: Option<RunEvent>,
}

impl DiskWatch {
    /// A watch of `dir` (`written`: the recorder's bytes written so far).
    pub fn new(plan: DiskPlan, dir: PathBuf, written: Box<dyn Fn() -> u64 + Send>) -> Self {
        DiskWatch {
            plan,
            dir,
            written,
            next_check_s: 0.0,
            warned_at: None,
            pending: None,
        }
    }

    fn check(&mut self, t_s: f64) {
        let free = match self.plan.source.free_bytes(&self.dir, (self.written)()) {
            Ok(f) => f,
            Err(_) => return, // the recorder's own write error stops a run on a full disk
        };
        if free >= self.plan.margin_bytes {
            self.warned_at = None;
            return;
        }
        // Again only once it has halved (and once at 0).
        if self.warned_at.is_some_and(|w| free > w / 2 || free == w) {
            return;
        }
        self.warned_at = Some(free);
        let minutes = free as f64 / self.plan.bytes_per_s / 60.0;
        self.pending = Some(RunEvent::Log(LogLine {
            t_s,
            level: LogLevel::Warning,
            message: format!(
                "disk space low: {:.0} MB free on {}, about {minutes:.0} min of recording left (margin {:.0} MB); the run stops when the disk is full",
                free as f64 / 1e6,
                self.dir.display(),
                self.plan.margin_bytes as f64 / 1e6
            ),
            name: "pumpbench.disk".into(),
        }));
    }
}

impl Subscriber for DiskWatch {
    fn on_event(&mut self, _log_time: Nanos, ev: &RunEvent) {
        let t = ev.t_s();
        if matches!(ev, RunEvent::Log(_)) || !t.is_finite() || t < self.next_check_s {
            return;
        }
        self.next_check_s = t + CHECK_EVERY_S;
        self.check(t);
    }

    fn poll_injected(&mut self) -> Option<RunEvent> {
        self.pending.take()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn plan(free: u64) -> DiskPlan {
        DiskPlan {
            bytes_per_s: 100_000.0,
            margin_bytes: 1_000_000_000,
            source: FreeSpaceSource::Fixed(free),
        }
    }

    #[test]
    fn refuses_a_run_that_does_not_fit_with_the_figures() {
        // 1 h at 100 kB/s = 360 MB; 300 MB free.
        let e = check_before_run(&plan(300_000_000), Path::new("/data"), Some(3600.0))
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("300 MB free") && e.contains("needs 360 MB"),
            "{e}"
        );
        assert!(e.contains("360 MB/h") && e.contains("1.00 h"), "{e}");
    }

    #[test]
    fn warns_below_the_margin_and_not_above() {
        let w = check_before_run(&plan(1_200_000_000), Path::new("/d"), Some(3600.0)).unwrap();
        let w = w.expect("840 MB would be left, below the 1000 MB margin");
        assert!(
            w.contains("leaving 840 MB") && w.contains("--disk-margin-mb"),
            "{w}"
        );
        assert_eq!(
            check_before_run(&plan(2_000_000_000), Path::new("/d"), Some(3600.0)).unwrap(),
            None
        );
        // Without a duration: how long it lasts.
        let w = check_before_run(&plan(720_000_000), Path::new("/d"), None).unwrap();
        assert!(w.unwrap().contains("about 2.0 h"));
    }

    #[test]
    fn the_estimate_follows_rate_and_channels() {
        let a = estimate_bytes_per_s(5, 1000);
        let b = estimate_bytes_per_s(5, 10_000);
        // The measured rates (31 and 84 kB/s) are inside the estimate, within its margin.
        assert!(a > 31_000.0 && a < 1.3 * 31_000.0, "{a}");
        assert!(b > 84_000.0 && b < 1.3 * 84_000.0, "{b}");
    }

    #[test]
    fn warns_during_the_run_when_the_free_space_falls_below_the_margin() {
        let mut p = plan(0);
        p.source = FreeSpaceSource::Draining {
            start: 1_100_000_000,
        };
        let written = std::sync::Arc::new(std::sync::atomic::AtomicU64::new(0));
        let w = written.clone();
        let mut watch = DiskWatch::new(
            p,
            "/d".into(),
            Box::new(move || w.load(std::sync::atomic::Ordering::Relaxed)),
        );
        let ev = |t: f64| {
            RunEvent::Log(LogLine {
                t_s: t,
                level: LogLevel::Info,
                message: String::new(),
                name: String::new(),
            })
        };
        let step = |t: f64| {
            RunEvent::Step(pumpbench_host_core::topics::UnitStep {
                t_s: t,
                t_unit_us: 0,
                step_index: 0,
                cycle_index: 0,
                lines: pumpbench_host_core::topics::LineCodes {
                    v1_state: 0,
                    c_state: 0,
                    v2_state: 0,
                },
            })
        };
        let mut warnings = Vec::new();
        for k in 0..100u64 {
            let t = k as f64;
            written.store(k * 20_000_000, std::sync::atomic::Ordering::Relaxed);
            watch.on_event(Nanos(0), &step(t));
            watch.on_event(Nanos(0), &ev(t)); // log lines are not checked
            if let Some(RunEvent::Log(l)) = watch.poll_injected() {
                warnings.push((t, l.message));
            }
        }
        // Below 1000 MB from 100 MB written (t = 5 s; checked at t = 10 s: 900 MB), then at
        // 450 MB or less (t = 40 s: 300 MB), 150 MB or less (t = 50 s: 100 MB), 0 (t = 60 s).
        let at: Vec<f64> = warnings.iter().map(|w| w.0).collect();
        assert_eq!(at, vec![10.0, 40.0, 50.0, 60.0], "{warnings:?}");
        assert!(warnings[0].1.contains("900 MB free"), "{}", warnings[0].1);
        assert!(warnings[0].1.contains("about 150 min"), "{}", warnings[0].1);
    }
}
