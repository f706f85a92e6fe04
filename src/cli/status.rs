//! The terminal: a status line on stderr and the run's log lines, as a subscriber of the
//! run's event stream. The subscriber only queues (bounded, drops counted); a thread of
//! its own writes, so a slow terminal never stalls acquisition.
//!
//! On a terminal the status line is redrawn in place (80 columns at most) once a second;
//! when stderr is not a terminal (a pipe, a log file, CI) a plain line is printed every
//! 5 s instead. Log lines at warning and above are always printed; info lines unless
//! `--quiet`, which also hides the status line.

use pumpbench_host_core::{
    events::{LogLevel, Phase, Progress, RunEvent, Subscriber},
    Nanos,
};
use std::{
    io::{IsTerminal, Write},
    sync::mpsc::{sync_channel, Receiver, SyncSender, TrySendError},
};

/// Width of the status line.
const COLUMNS: usize = 80;
/// Progress lines when stderr is not a terminal: one every this many progress events (s).
const PLAIN_EVERY: u64 = 5;

enum Line {
    Progress(Box<Progress>),
    Log(LogLevel, String),
    Phase(Phase),
}

/// The status-line subscriber.
pub struct StatusLine {
    tx: Option<SyncSender<Line>>,
    dropped: u64,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl StatusLine {
    /// Starts the writer thread (`quiet`: warnings and errors only).
    pub fn start(quiet: bool) -> Self {
        let (tx, rx) = sync_channel(256);
        let tty = std::io::stderr().is_terminal();
        let thread = std::thread::Builder::new()
            .name("pumpbench-status".into())
            .spawn(move || write_lines(&rx, quiet, tty))
            .ok();
        StatusLine {
            tx: Some(tx),
            dropped: 0,
            thread,
        }
    }

    fn offer(&mut self, line: Line) {
        if let Some(tx) = &self.tx {
            if let Err(TrySendError::Full(_)) = tx.try_send(line) {
                self.dropped += 1;
            }
        }
    }
}

impl Subscriber for StatusLine {
    fn early(&self) -> bool {
        true
    }
    fn on_event(&mut self, _log_time: Nanos, ev: &RunEvent) {
        match ev {
            RunEvent::Progress(p) => self.offer(Line::Progress(p.clone())),
            RunEvent::Log(l) => self.offer(Line::Log(l.level, l.message.clone())),
            RunEvent::Phase(p) => self.offer(Line::Phase(p.phase)),
            _ => {}
        }
    }

    fn on_finish(&mut self) {
        self.tx = None;
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
        if self.dropped > 0 {
            eprintln!(
                "(the terminal fell behind: {} status updates skipped)",
                self.dropped
            );
        }
    }
}

impl Drop for StatusLine {
    fn drop(&mut self) {
        self.on_finish();
    }
}

/// The status line's text, at most [`COLUMNS`] characters.
pub fn status_text(p: &Progress) -> String {
    let s = &p.summary;
    let phase = match (p.phase, p.duration_s) {
        (Phase::Running, Some(d)) => format!("running {:.1} / {d:.0} s", p.t_s.max(0.0)),
        (Phase::Running, None) => format!("running {:.1} s", p.t_s.max(0.0)),
        (ph, _) => ph.label().to_string(),
    };
    let q = match (s.q_av_balance_ul_s, s.q_av_model_ul_s) {
        (Some(b), Some(m)) => format!("Q_av bal {b:.3} model {m:.3} µL/s"),
        (Some(b), None) => format!("Q_av bal {b:.3} µL/s"),
        (None, Some(m)) => format!("Q_av model {m:.3} µL/s"),
        (None, None) => "Q_av —".to_string(),
    };
    let link = if !p.link_open {
        "link down".to_string()
    } else if s.dropped > 0 || s.gaps > 0 {
        format!("lost {} gaps {}", s.dropped, s.gaps)
    } else {
        "link ok".to_string()
    };
    let seg = s.segments_planned.map_or(String::new(), |n| {
        // The open segment is the summary's last row.
        format!("seg {}/{n} | ", s.segments.len().clamp(1, n as usize))
    });
    let text = format!(
        "{seg}{phase} | cyc {} | {} smp | {q} | {link}",
        s.cycles, s.samples
    );
    text.chars().take(COLUMNS - 1).collect()
}

fn write_lines(rx: &Receiver<Line>, quiet: bool, tty: bool) {
    let mut err = std::io::stderr();
    let mut shown = false;
    let mut count = 0u64;
    for line in rx.iter() {
        let clear = |err: &mut std::io::Stderr, shown: &mut bool| {
            if *shown {
                let _ = write!(err, "\r{:width$}\r", "", width = COLUMNS - 1);
                *shown = false;
            }
        };
        match line {
            Line::Log(level, text) => {
                if quiet && level < LogLevel::Warning {
                    continue;
                }
                clear(&mut err, &mut shown);
                let tag = match level {
                    LogLevel::Debug | LogLevel::Info => "",
                    LogLevel::Warning => "warning: ",
                    LogLevel::Error => "error: ",
                };
                let _ = writeln!(err, "{tag}{text}");
            }
            Line::Progress(p) => {
                if quiet {
                    continue;
                }
                count += 1;
                let text = status_text(&p);
                if tty {
                    let _ = write!(err, "\r{text:width$}", width = COLUMNS - 1);
                    shown = true;
                } else if count % PLAIN_EVERY == 1 {
                    let _ = writeln!(err, "{text}");
                }
            }
            Line::Phase(Phase::Done) => clear(&mut err, &mut shown),
            Line::Phase(_) => {}
        }
        let _ = err.flush();
    }
    if shown {
        let _ = writeln!(err);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use pumpbench_host_core::core::Summary;

    #[test]
    fn the_status_line_fits_80_columns_in_every_phase() {
        for phase in [
            Phase::Connecting,
            Phase::ZeroReading,
            Phase::WarmUp,
            Phase::Running,
            Phase::Reconnecting,
            Phase::Stopping,
        ] {
            let p = Progress {
                t_s: 123_456.7,
                phase,
                duration_s: Some(604_800.0),
                link_open: phase != Phase::Reconnecting,
                summary: Summary {
                    cycles: u64::MAX,
                    samples: u64::MAX,
                    dropped: 12,
                    gaps: 3,
                    q_av_balance_ul_s: Some(0.604_321),
                    q_av_model_ul_s: Some(0.601_9),
                    ..Summary::default()
                },
            };
            let text = status_text(&p);
            assert!(text.chars().count() < COLUMNS, "{text}");
            let short = status_text(&Progress {
                t_s: 12.0,
                duration_s: Some(30.0),
                summary: Summary {
                    cycles: 12,
                    samples: 30_000,
                    q_av_balance_ul_s: Some(0.537),
                    q_av_model_ul_s: Some(0.602),
                    ..Summary::default()
                },
                ..p.clone()
            });
            assert!(short.contains("Q_av bal 0.537 model 0.602 µL/s"), "{short}");
            assert!(short.chars().count() < COLUMNS, "{short}");
            if phase == Phase::Running {
                assert!(text.starts_with("running 123456.7 / 604800 s"), "{text}");
            }
            let plan = status_text(&Progress {
                summary: Summary {
                    segments_planned: Some(15),
                    ..p.summary.clone()
                },
                ..p.clone()
            });
            assert!(plan.starts_with("seg 1/15 | "), "{plan}");
            assert!(plan.chars().count() < COLUMNS, "{plan}");
        }
    }
}
