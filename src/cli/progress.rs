//! Progress of long work on stderr: a bar (indicatif) on a terminal; plain lines when
//! stderr is not one (a log file, a pipe, CI): one at the start, one every
//! [`PLAIN_EVERY_S`] seconds and one at the end, each a whole line (no carriage returns);
//! nothing with `--quiet`. Results stay on stdout.

use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};
use std::{
    io::{IsTerminal, Write},
    sync::{
        atomic::{AtomicU64, Ordering},
        mpsc::{sync_channel, RecvTimeoutError, SyncSender},
        Arc, Mutex,
    },
    time::Duration,
};

/// Plain progress lines (stderr not a terminal): one every this many seconds.
pub const PLAIN_EVERY_S: u64 = 5;

/// Where the progress goes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Mode {
    /// Nothing (`--quiet`).
    Hidden,
    /// A bar redrawn in place (stderr is a terminal).
    Bar,
    /// Whole lines (stderr is not a terminal).
    Plain,
}

impl Mode {
    /// The mode for this process's stderr.
    pub fn detect(quiet: bool) -> Mode {
        if quiet {
            Mode::Hidden
        } else if std::io::stderr().is_terminal() {
            Mode::Bar
        } else {
            Mode::Plain
        }
    }
}

struct Shared {
    label: String,
    unit: String,
    total: Option<u64>,
    pos: AtomicU64,
    message: Mutex<String>,
    #[allow(clippy::disallowed_methods)] // the wall time of the work, for the person only
    started: std::time::Instant,
}

impl Shared {
    fn line(&self) -> String {
        let pos = self.pos.load(Ordering::Relaxed);
        let mut s = format!("{}: ", self.label);
        match self.total {
            Some(t) => s.push_str(&format!("{pos}/{t} {}", self.unit)),
            None if self.unit.is_empty() => s.push_str("working"),
            None => s.push_str(&format!("{pos} {}", self.unit)),
        }
        let msg = self.message.lock().map(|m| m.clone()).unwrap_or_default();
        if !msg.is_empty() {
            s.push_str(" | ");
            s.push_str(&msg);
        }
        s.push_str(&format!(" | {:.0} s", self.started.elapsed().as_secs_f64()));
        s
    }
}

/// The progress of one piece of work.
pub struct Progress {
    mode: Mode,
    shared: Arc<Shared>,
    bar: Option<ProgressBar>,
    ticker: Option<(SyncSender<()>, std::thread::JoinHandle<()>)>,
    finished: bool,
}

impl Progress {
    /// Starts showing `label` (e.g. "fit"), `total` steps of `unit` (e.g. "evaluations";
    /// `None`: a spinner with the elapsed time).
    pub fn start(mode: Mode, label: &str, total: Option<u64>, unit: &str) -> Progress {
        #[allow(clippy::disallowed_methods)] // the wall time of the work, for the person only
        let started = std::time::Instant::now();
        let shared = Arc::new(Shared {
            label: label.to_string(),
            unit: unit.to_string(),
            total,
            pos: AtomicU64::new(0),
            message: Mutex::new(String::new()),
            started,
        });
        let mut p = Progress {
            mode,
            shared,
            bar: None,
            ticker: None,
            finished: false,
        };
        match mode {
            Mode::Hidden => {}
            Mode::Bar => {
                let bar = match total {
                    Some(t) => ProgressBar::with_draw_target(Some(t), ProgressDrawTarget::stderr())
                        .with_style(
                            ProgressStyle::with_template(&format!(
                                "{{prefix}} [{{bar:30}}] {{pos}}/{{len}} {unit} | {{msg}} | {{elapsed}}"
                            ))
                            .unwrap_or_else(|_| ProgressStyle::default_bar())
                            .progress_chars("=> "),
                        ),
                    None => ProgressBar::with_draw_target(None, ProgressDrawTarget::stderr())
                        .with_style(
                            ProgressStyle::with_template("{prefix} {spinner} {msg} {elapsed}")
                                .unwrap_or_else(|_| ProgressStyle::default_spinner()),
                        ),
                };
                bar.set_prefix(label.to_string());
                bar.enable_steady_tick(Duration::from_millis(200));
                p.bar = Some(bar);
            }
            Mode::Plain => {
                eprintln!("{}: started", label);
                let (tx, rx) = sync_channel::<()>(1);
                let shared = p.shared.clone();
                let thread = std::thread::Builder::new()
                    .name("pumpbench-progress".into())
                    .spawn(move || loop {
                        match rx.recv_timeout(Duration::from_secs(PLAIN_EVERY_S)) {
                            Err(RecvTimeoutError::Timeout) => {
                                let mut err = std::io::stderr().lock();
                                let _ = writeln!(err, "{}", shared.line());
                            }
                            _ => return,
                        }
                    });
                if let Ok(thread) = thread {
                    p.ticker = Some((tx, thread));
                }
            }
        }
        p
    }

    /// Sets the steps done.
    pub fn set_position(&self, pos: u64) {
        self.shared.pos.store(pos, Ordering::Relaxed);
        if let Some(b) = &self.bar {
            b.set_position(pos);
        }
    }

    /// Adds one step done.
    pub fn inc(&self) {
        let pos = self.shared.pos.fetch_add(1, Ordering::Relaxed) + 1;
        if let Some(b) = &self.bar {
            b.set_position(pos);
        }
    }

    /// Sets the detail after the count (e.g. the best objective so far).
    pub fn set_message(&self, msg: String) {
        if let Some(b) = &self.bar {
            b.set_message(msg.clone());
        }
        if let Ok(mut m) = self.shared.message.lock() {
            *m = msg;
        }
    }

    /// Ends the progress: the bar is cleared; plain mode prints a last line.
    pub fn finish(mut self) {
        self.end(true);
    }

    fn end(&mut self, done: bool) {
        if self.finished {
            return;
        }
        self.finished = true;
        if let Some((tx, thread)) = self.ticker.take() {
            drop(tx);
            let _ = thread.join();
        }
        if let Some(b) = self.bar.take() {
            b.finish_and_clear();
        }
        if self.mode == Mode::Plain {
            let word = if done { "done" } else { "stopped" };
            let line = self.shared.line();
            let rest = line
                .strip_prefix(&format!("{}: ", self.shared.label))
                .unwrap_or(&line);
            eprintln!("{}: {word}, {rest}", self.shared.label);
        }
    }
}

/// Where a read of a split set is, for a progress line: "part k of n" while part k is
/// being read (None for one file).
pub fn part_of((done, parts): (usize, usize)) -> Option<String> {
    (parts > 1).then(|| format!("part {} of {parts}", (done + 1).min(parts)))
}

impl Drop for Progress {
    fn drop(&mut self) {
        // An error path: the line is ended all the same.
        self.end(false);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn plain_lines_name_the_work_the_count_and_the_detail() {
        let p = Progress::start(Mode::Hidden, "fit", Some(300), "evaluations");
        p.set_position(12);
        p.set_message("best objective 0.001 (µL/s)²".into());
        let line = p.shared.line();
        assert!(
            line.starts_with("fit: 12/300 evaluations | best objective 0.001 (µL/s)² | "),
            "{line}"
        );
        assert!(!line.contains('\r'));
        p.inc();
        assert!(p.shared.line().starts_with("fit: 13/300"));
        let s = Progress::start(Mode::Hidden, "replay", None, "");
        assert!(s.shared.line().starts_with("replay: working | "));
        // A split set's reads say which part they are in; one file says nothing.
        assert_eq!(part_of((0, 1)), None);
        assert_eq!(part_of((0, 24)).as_deref(), Some("part 1 of 24"));
        assert_eq!(part_of((23, 24)).as_deref(), Some("part 24 of 24"));
        assert_eq!(part_of((24, 24)).as_deref(), Some("part 24 of 24"));
        s.set_message(part_of((6, 24)).unwrap());
        assert!(
            s.shared
                .line()
                .starts_with("replay: working | part 7 of 24 | "),
            "{}",
            s.shared.line()
        );
    }
}
