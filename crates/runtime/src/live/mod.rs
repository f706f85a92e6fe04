//! The live view: a page in the browser (and, with `--foxglove`, a Foxglove WebSocket)
//! fed by the run's event stream.
//!
//! ```text
//!  EventBus ──on_event──▶ LiveSubscriber ──bounded queue (drops counted)──▶ feed task
//!  (the run's thread)     (try_send, never blocks)                          │ LiveState:
//!                                                                           │ decimate, window,
//!                                                                           │ cycles, figures, log
//!                              every 100 ms a `points` frame; status, log,  ▼
//!                              cycle frames as they come ──▶ broadcast (64 frames) ──▶ viewer tasks
//!                                                            a lagging viewer is resynced with a
//!                                                            snapshot, its lost frames counted
//! ```
//!
//! The server runs on a thread and a tokio runtime of its own (so the run's clock, real or
//! virtual, is not involved). A viewer that connects gets a snapshot (the settings, the
//! last window, the cycle overlay, the figures, the log), then the frames as they come.
//! Control (`--live-control`) needs the token printed at start; `replay --live` plays a
//! recording through the same page ([`player`]).

pub mod foxglove;
pub mod guard;
pub mod net;
pub mod player;
pub mod server;
pub mod state;

pub use server::{LiveOptions, LiveServer, LiveStats};
pub use state::{LiveState, ViewSettings};

use pumpbench_host_core::{
    events::{RunEvent, Subscriber},
    Nanos,
};
use std::{
    collections::VecDeque,
    sync::{
        atomic::{AtomicU64, Ordering},
        Arc, Mutex,
    },
};

/// Events queued between the run and the live view's feed task.
pub const FEED_QUEUE: usize = 8192;

/// Wall clock now, ms since 1970.
pub fn unix_ms_now() -> f64 {
    Nanos::now_unix().0 as f64 * 1e-6
}

/// Notes from the page, waiting to be put on the run's `/log`.
#[derive(Debug, Clone, Default)]
pub struct NoteInbox(Arc<Mutex<VecDeque<String>>>);

/// Notes waiting at most (more are refused).
pub const NOTES_PENDING: usize = 64;

impl NoteInbox {
    /// Queues a note; false when too many wait.
    pub fn push(&self, text: String) -> bool {
        let mut q = self.0.lock().unwrap_or_else(|p| p.into_inner());
        if q.len() >= NOTES_PENDING {
            return false;
        }
        q.push_back(text);
        true
    }
    /// The oldest waiting note.
    pub fn pop(&self) -> Option<String> {
        self.0.lock().unwrap_or_else(|p| p.into_inner()).pop_front()
    }
}

/// What the live view needs from the stream: not the full-rate raw batches, volts, unit
/// status (10 Hz) or balance readings.
pub fn wanted(ev: &RunEvent) -> bool {
    !matches!(
        ev,
        RunEvent::RawBatch(_) | RunEvent::Volts(_) | RunEvent::Status(_) | RunEvent::Balance(_)
    )
}

/// The live view as a subscriber of the run's bus: queues what it wants into a bounded
/// channel (a full one drops and counts), and hands the page's notes back to the bus.
pub struct LiveSubscriber {
    tx: tokio::sync::mpsc::Sender<(RunEvent, f64)>,
    dropped: Arc<AtomicU64>,
    notes: NoteInbox,
}

impl Subscriber for LiveSubscriber {
    fn on_event(&mut self, _log_time: Nanos, ev: &RunEvent) {
        if wanted(ev) && self.tx.try_send((ev.clone(), unix_ms_now())).is_err() {
            self.dropped.fetch_add(1, Ordering::Relaxed);
        }
    }

    fn poll_injected(&mut self) -> Option<RunEvent> {
        let text = self.notes.pop()?;
        Some(RunEvent::Log(pumpbench_host_core::events::LogLine {
            t_s: f64::NAN,
            level: pumpbench_host_core::events::LogLevel::Info,
            message: format!("note: {text}"),
            name: "pumpbench.live".into(),
        }))
    }
}

/// Text from a client made safe for a terminal and the log: control characters (C0, DEL,
/// C1: escape sequences, carriage returns, new lines), bidirectional overrides and other
/// invisible format characters are written as `\u{…}` (`\n`, `\t`, `\r` as such);
/// at most `max_chars` characters are kept (`…` marks a cut).
pub fn escape_text(text: &str, max_chars: usize) -> String {
    use std::fmt::Write;
    let mut out = String::with_capacity(text.len().min(4 * max_chars));
    for (i, c) in text.chars().enumerate() {
        if i >= max_chars {
            out.push('…');
            break;
        }
        match c {
            '\n' => out.push_str("\\n"),
            '\t' => out.push_str("\\t"),
            '\r' => out.push_str("\\r"),
            c if is_unsafe_char(c) => {
                let _ = write!(out, "\\u{{{:x}}}", c as u32);
            }
            c => out.push(c),
        }
    }
    out
}

/// Characters that move the cursor, change the terminal's state or reorder text.
fn is_unsafe_char(c: char) -> bool {
    c.is_control()
        || matches!(c,
            '\u{200b}'..='\u{200f}'   // zero-width, LRM/RLM
            | '\u{2028}'..='\u{202e}' // line/paragraph separators, bidi embeddings/overrides
            | '\u{2060}'..='\u{206f}' // word joiner, bidi isolates, deprecated formats
            | '\u{feff}'
            | '\u{fff9}'..='\u{fffb}')
}

/// Cases per property test of the live servers' request handling: 2,000, or
/// `PUMPBENCH_LIVE_FUZZ_CASES` (CI runs more, for a bounded time).
#[cfg(test)]
pub(crate) fn fuzz_cases() -> u32 {
    std::env::var("PUMPBENCH_LIVE_FUZZ_CASES")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(2000)
}

/// A token for control requests: 128 random bits, hex.
pub fn new_token() -> String {
    let bytes: [u8; 16] = rand::random();
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

/// Compares two tokens in time independent of where they differ.
pub fn token_matches(given: &str, expected: &str) -> bool {
    let (a, b) = (given.as_bytes(), expected.as_bytes());
    if a.len() != b.len() || b.is_empty() {
        return false;
    }
    a.iter().zip(b).fold(0u8, |acc, (x, y)| acc | (x ^ y)) == 0
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tokens_are_random_and_compared_whole() {
        let (a, b) = (new_token(), new_token());
        assert_eq!(a.len(), 32);
        assert_ne!(a, b);
        assert!(token_matches(&a, &a.clone()));
        assert!(!token_matches(&a, &b));
        assert!(!token_matches(&a[..31], &a));
        assert!(!token_matches("", ""));
    }

    #[test]
    fn the_note_inbox_is_bounded() {
        let n = NoteInbox::default();
        for i in 0..NOTES_PENDING {
            assert!(n.push(format!("{i}")));
        }
        assert!(!n.push("one too many".into()));
        assert_eq!(n.pop().as_deref(), Some("0"));
    }

    #[test]
    fn client_text_reaches_a_terminal_escaped() {
        assert_eq!(escape_text("plain µL/s Δp", 100), "plain µL/s Δp");
        let e = escape_text(
            "\u{1b}[2J\u{1b}]0;owned\u{7}a\rb\nc\\\u{9b}31m\u{202e}x",
            100,
        );
        assert!(!e.chars().any(is_unsafe_char), "{e:?}");
        assert_eq!(
            e,
            "\\u{1b}[2J\\u{1b}]0;owned\\u{7}a\\rb\\nc\\\\u{9b}31m\\u{202e}x"
        );
        assert_eq!(escape_text("abcdef", 3), "abc…");
    }
}
