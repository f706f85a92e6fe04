//! `replay FILE --live`: a recording played through the live page, with pause, speed and
//! seek.
//!
//! The recording's inputs go through the host core once, as `replay` does, into a bus
//! whose one subscriber keeps what the page shows (not the raw batches); a progress
//! snapshot with the core's summary is added every second of run time, as a live run's
//! session emits. The player then hands those events to the live state on a playback
//! clock: `speed` times real time, held while paused; a seek clears the state and
//! replays the window before the new time at once.

use super::{
    server::{LiveOptions, LiveServer, LiveStats, ReplayCmd, StartError},
    unix_ms_now, wanted,
};
use pumpbench_host_core::{
    core::{CoreError, HostCore},
    events::{At, Collected, Collector, EventBus, EventSink, Phase, Progress, RunEvent},
};
use pumpbench_record::inputs::{describe, feed_one, InputStream, LoadError, StreamItem};
use serde_json::json;
use std::{sync::Arc, time::Duration};
use tokio_util::sync::CancellationToken;

/// How often the player moves its clock.
pub const PLAYER_TICK: Duration = Duration::from_millis(50);

/// Why a recording cannot be played.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum PlayError {
    /// The recording could not be read.
    #[error(transparent)]
    Load(#[from] LoadError),
    /// The core refused its configuration or an input.
    #[error(transparent)]
    Core(#[from] CoreError),
    /// The server did not start.
    #[error(transparent)]
    Start(#[from] StartError),
}

/// The events a recording's replay produces, in time order, and the run's length.
#[derive(Debug, Clone)]
pub struct Timeline {
    /// Events, sorted by run time.
    pub events: Vec<RunEvent>,
    /// First and last run time, s.
    pub span_s: (f64, f64),
    /// The timeline's resolution, s: of each kind of sample-like event, at most one per
    /// interval of this length is kept (0: every event).
    pub resolution_s: f64,
}

/// Most events a timeline holds (about 150 MB): a longer recording is kept at a coarser
/// resolution (see [`TimelineSink`]).
pub const TIMELINE_EVENTS: usize = 1 << 20;

/// Keeps the page's events at a resolution that coarsens (doubling) whenever more than
/// `budget` are held: of each kind of event, at most one per interval of the resolution;
/// log lines, faults, link gaps and the run summary are all kept.
pub struct TimelineSink {
    events: Vec<RunEvent>,
    budget: usize,
    resolution_s: f64,
    last: std::collections::HashMap<std::mem::Discriminant<RunEvent>, i64>,
}

impl TimelineSink {
    /// An empty timeline of at most `budget` events.
    pub fn new(budget: usize) -> Self {
        TimelineSink {
            events: Vec::new(),
            budget: budget.max(16),
            resolution_s: 0.0,
            last: std::collections::HashMap::new(),
        }
    }

    fn always(e: &RunEvent) -> bool {
        matches!(
            e,
            RunEvent::Log(_) | RunEvent::Fault(_) | RunEvent::LinkGap(_) | RunEvent::Summary(_)
        )
    }

    /// Whether `e` is kept at the current resolution (and marks its interval taken).
    fn admit(
        last: &mut std::collections::HashMap<std::mem::Discriminant<RunEvent>, i64>,
        resolution_s: f64,
        e: &RunEvent,
    ) -> bool {
        if resolution_s <= 0.0 || Self::always(e) {
            return true;
        }
        let bucket = (e.t_s() / resolution_s).floor() as i64;
        let slot = last.entry(std::mem::discriminant(e)).or_insert(i64::MIN);
        if *slot == bucket {
            return false;
        }
        *slot = bucket;
        true
    }

    fn push(&mut self, e: RunEvent) {
        if !wanted(&e) || !e.t_s().is_finite() {
            return;
        }
        if Self::admit(&mut self.last, self.resolution_s, &e) {
            self.events.push(e);
        }
        while self.events.len() > self.budget {
            self.resolution_s = if self.resolution_s > 0.0 {
                self.resolution_s * 2.0
            } else {
                1e-3
            };
            self.last.clear();
            let (last, res) = (&mut self.last, self.resolution_s);
            self.events.retain(|e| Self::admit(last, res, e));
        }
    }

    /// The timeline, sorted by run time.
    pub fn finish(self) -> Timeline {
        let mut events = self.events;
        events.sort_by(|a, b| a.t_s().total_cmp(&b.t_s()));
        let span_s = (
            events.first().map_or(0.0, RunEvent::t_s),
            events.last().map_or(0.0, RunEvent::t_s),
        );
        Timeline {
            events,
            span_s,
            resolution_s: self.resolution_s,
        }
    }
}

impl EventSink for TimelineSink {
    fn emit(&mut self, _at: At, ev: RunEvent) {
        self.push(ev);
    }
}

/// Replays a recording's stream through the core into a timeline of at most `budget`
/// events (with a progress snapshot every second of run time): memory is bounded by the
/// budget, whatever the recording's length.
pub fn timeline(data: &mut InputStream, budget: usize) -> Result<Timeline, PlayError> {
    let mut core = HostCore::new(data.cfg.clone())?;
    let got = Collected::default();
    let start = (data.start_unix_ns > 0).then_some(data.start_unix_ns);
    let mut bus = EventBus::new(data.start_unix_ns, Some(start.unwrap_or(0)));
    bus.subscribe(Box::new(Collector::new(got.clone(), wanted)));
    let mut sink = TimelineSink::new(budget);
    let mut next_progress = f64::NEG_INFINITY;
    let mut i = 0usize;
    while let Some(item) = data.next_item()? {
        let StreamItem::Input(input) = item else {
            continue;
        };
        feed_one(&mut core, &input, &mut bus).map_err(|e| CoreError::At {
            input: describe(i, &input),
            source: Box::new(e),
        })?;
        i += 1;
        let t = core.run_time_s();
        if t.is_finite() && t >= next_progress && bus.start().is_some() {
            next_progress = t.floor() + 1.0;
            let phase = if t < 0.0 {
                Phase::ZeroReading
            } else {
                Phase::Running
            };
            bus.emit(At::Run(t), progress(&core, data.crc_errors, t, phase));
        }
        for (_, e) in got.take() {
            sink.push(e);
        }
    }
    let t_end = core.run_time_s();
    bus.emit(
        At::Run(t_end),
        progress(&core, data.crc_errors, t_end, Phase::Done),
    );
    bus.finish();
    drop(bus);
    for (_, e) in got.take() {
        sink.push(e);
    }
    Ok(sink.finish())
}

/// A progress snapshot at run time `t_s`, as a live run's session emits every second.
fn progress(core: &HostCore, crc_errors: u64, t_s: f64, phase: Phase) -> RunEvent {
    let mut summary = core.summary();
    summary.crc_errors = crc_errors;
    RunEvent::Progress(Box::new(Progress {
        t_s,
        phase,
        duration_s: None,
        link_open: phase != Phase::Done,
        summary,
    }))
}

/// The player's position.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Playback {
    /// Run time now, s.
    pub t_s: f64,
    /// Times real time.
    pub speed: f64,
    /// Held.
    pub paused: bool,
}

/// Serves the run recorded in `paths` (one file, or every part of a split recording) on
/// the page at `opts.addr` until `stop`; returns the server's counters.
pub fn serve_replay(
    paths: &[std::path::PathBuf],
    mut opts: LiveOptions,
    speed: f64,
    stop: CancellationToken,
    on_ready: impl FnOnce(&LiveServer),
) -> Result<Arc<LiveStats>, PlayError> {
    let mut data = InputStream::open(paths)?;
    let tl = timeline(&mut data, TIMELINE_EVENTS)?;
    if let (Some(w), _) = data.finish() {
        eprintln!("warning: {w}");
    }
    if tl.resolution_s > 0.0 {
        eprintln!(
            "replay --live: the timeline holds one sample per {:.3} s of each channel (a long recording is shown at a coarser resolution)",
            tl.resolution_s
        );
    }
    let path = paths
        .first()
        .map_or(std::path::Path::new(""), |p| p.as_path());
    let cfg = &data.cfg;
    opts.view.steps = cfg.drive.sequence.len();
    opts.view.freq_hz = cfg.drive.freq_hz;
    opts.view.mode = "replay";
    opts.view.control = false;
    opts.view.title = path.display().to_string();
    opts.control = None;
    let (tx, rx) = tokio::sync::mpsc::channel(64);
    let stats = Arc::new(LiveStats::default());
    let server = LiveServer::start_with(opts, stats.clone(), Some((tx, super::new_token())))?;
    on_ready(&server);
    let shared = server.shared.clone();
    server.spawn(play(shared, tl, rx, speed));
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .map_err(StartError::Runtime)?;
    rt.block_on(stop.cancelled());
    server.finish(&stop);
    Ok(stats)
}

async fn play(
    sh: Arc<crate::live::server::Shared>,
    tl: Timeline,
    mut rx: tokio::sync::mpsc::Receiver<ReplayCmd>,
    speed: f64,
) {
    let window = sh.lock().settings().window_s;
    let mut pb = Playback {
        t_s: tl.span_s.0,
        speed,
        paused: false,
    };
    let mut idx = 0usize;
    let mut tick = tokio::time::interval(PLAYER_TICK);
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    let mut last = tokio::time::Instant::now();
    let mut frame_due = tokio::time::Instant::now();
    let publish = |pb: &Playback| {
        let v = json!({
            "replay": {"t_s": pb.t_s, "speed": pb.speed, "paused": pb.paused,
                       "start_s": tl.span_s.0, "end_s": tl.span_s.1}
        });
        *sh.extra.lock().unwrap_or_else(|p| p.into_inner()) = v.clone();
        let mut frame = v;
        frame["type"] = json!("replay");
        sh.send([frame]);
    };
    loop {
        tokio::select! {
            cmd = rx.recv() => {
                let Some(cmd) = cmd else { return };
                match cmd {
                    ReplayCmd::Pause => pb.paused = true,
                    ReplayCmd::Play => {
                        if pb.t_s >= tl.span_s.1 {
                            // At the end: play again from the start.
                            seek(&sh, &tl, &mut idx, tl.span_s.0, window);
                            pb.t_s = tl.span_s.0;
                        }
                        pb.paused = false;
                    }
                    ReplayCmd::Speed(s) => pb.speed = s,
                    ReplayCmd::Seek(t) => {
                        let t = t.clamp(tl.span_s.0, tl.span_s.1);
                        seek(&sh, &tl, &mut idx, t, window);
                        pb.t_s = t;
                    }
                }
                publish(&pb);
            }
            _ = tick.tick() => {
                let now = tokio::time::Instant::now();
                let dt = now.duration_since(last).as_secs_f64();
                last = now;
                if !pb.paused {
                    pb.t_s = (pb.t_s + dt * pb.speed).min(tl.span_s.1);
                    let arrived = unix_ms_now();
                    while idx < tl.events.len() && tl.events[idx].t_s() <= pb.t_s {
                        sh.on_event(&tl.events[idx], arrived);
                        idx += 1;
                    }
                    if pb.t_s >= tl.span_s.1 {
                        pb.paused = true;
                        publish(&pb);
                    }
                }
                if now >= frame_due {
                    frame_due = now + crate::live::server::FRAME_PERIOD;
                    sh.flush();
                    publish(&pb);
                }
            }
        }
    }
}

/// Clears the state and feeds the window before `t` at once.
fn seek(sh: &crate::live::server::Shared, tl: &Timeline, idx: &mut usize, t: f64, window: f64) {
    let from = tl.events.partition_point(|e| e.t_s() < t - window);
    let to = tl.events.partition_point(|e| e.t_s() <= t);
    let arrived = unix_ms_now();
    let mut st = sh.lock();
    st.clear();
    // The log and the latest figures from before the window, too.
    let mut frames = Vec::new();
    for e in &tl.events[..from] {
        if matches!(e, RunEvent::Log(_) | RunEvent::Progress(_)) {
            frames.extend(st.on_event(e, arrived));
        }
    }
    for e in &tl.events[from..to] {
        frames.extend(st.on_event(e, arrived));
    }
    drop(frames);
    let _ = st.take_frame();
    drop(st);
    // Each viewer joins again and gets the new window in parts (not one frame of it all).
    sh.resync();
    *idx = to;
}
