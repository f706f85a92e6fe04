//! `replay FILE --live`: a recording played through the live page, with pause, speed and
//! seek.
//!
//! The recording's inputs go through the host core once, as `replay` does, into a bus
//! whose one subscriber keeps what the page shows (not the raw batches); a progress
//! snapshot with the core's summary is added every second of run time, as a live run's
//! session emits. The player then hands those events to the live state on a playback
//! clock: `speed` times real time, held while paused; a seek clears the state and
//! replays the window before the new time at once.

use crate::live::server::LiveOptions;
use crate::live::server::LiveServer;
use crate::live::server::LiveStats;
use crate::live::server::ReplayCmd;
use crate::live::server::StartError;
use crate::live::unix_ms_now;
use crate::live::wanted;
use pumpbench_host_core::core::CoreError;
use pumpbench_host_core::core::HostCore;
use pumpbench_host_core::events::At;
use pumpbench_host_core::events::Collected;
use pumpbench_host_core::events::Collector;
use pumpbench_host_core::events::EventBus;
use pumpbench_host_core::events::EventSink;
use pumpbench_host_core::events::Phase;
use pumpbench_host_core::events::Progress;
use pumpbench_host_core::events::RunEvent;
use pumpbench_record::inputs::feed;
use pumpbench_record::inputs::load_inputs;
use pumpbench_record::inputs::CoreInputs;
use pumpbench_record::inputs::LoadError;
use serde_json::json;
use std::sync::Arc;
use std::time::Duration;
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
}

/// Replays `data` through the core into a timeline (with a progress snapshot every
/// second of run time).
pub fn timeline(data: &CoreInputs) -> Result<Timeline, CoreError> {
    let mut core = HostCore::new(data.cfg.clone())?;
    let got = Collected::default();
    let start = (data.start_unix_ns > 0).then_some(data.start_unix_ns);
    let mut bus = EventBus::new(data.start_unix_ns, Some(start.unwrap_or(0)));
    bus.subscribe(Box::new(Collector::new(got.clone(), wanted)));
    let mut next_progress = f64::NEG_INFINITY;
    for i in 0..data.inputs.len() {
        feed(&mut core, &data.inputs[i..=i], &mut bus)?;
        let t = core.run_time_s();
        if t.is_finite() && t >= next_progress && bus.start().is_some() {
            next_progress = t.floor() + 1.0;
            let phase = if t < 0.0 {
                Phase::ZeroReading
            } else {
                Phase::Running
            };
            bus.emit(At::Run(t), progress(&core, data, t, phase));
        }
    }
    let t_end = core.run_time_s();
    bus.emit(At::Run(t_end), progress(&core, data, t_end, Phase::Done));
    bus.finish();
    drop(bus);
    let mut events: Vec<RunEvent> = got.take().into_iter().map(|(_, e)| e).collect();
    events.retain(|e| e.t_s().is_finite());
    events.sort_by(|a, b| a.t_s().total_cmp(&b.t_s()));
    let span_s = (
        events.first().map_or(0.0, RunEvent::t_s),
        events.last().map_or(0.0, RunEvent::t_s),
    );
    Ok(Timeline { events, span_s })
}

/// A progress snapshot at run time `t_s`, as a live run's session emits every second.
fn progress(core: &HostCore, data: &CoreInputs, t_s: f64, phase: Phase) -> RunEvent {
    let mut summary = core.summary();
    summary.crc_errors = data.crc_errors;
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

/// Serves `path` on the page at `opts.addr` until `stop`; returns the server's counters.
pub fn serve_replay(
    path: &std::path::Path,
    mut opts: LiveOptions,
    speed: f64,
    stop: CancellationToken,
    on_ready: impl FnOnce(&LiveServer),
) -> Result<Arc<LiveStats>, PlayError> {
    let data = load_inputs(path)?;
    if let Some(w) = &data.warning {
        eprintln!("warning: {w}");
    }
    let tl = timeline(&data)?;
    let cfg = &data.cfg;
    opts.view.steps = cfg.drive.sequence.len();
    opts.view.freq_hz = cfg.drive.freq_hz;
    opts.view.mode = "replay";
    opts.view.control = false;
    opts.view.title = path.display().to_string();
    opts.control = None;
    let (tx, rx) = tokio::sync::mpsc::channel(64);
    let stats = Arc::new(LiveStats::default());
    let server = LiveServer::start_with(opts, stats.clone(), Some(tx))?;
    on_ready(&server);
    let shared = server.shared.clone();
    server.spawn(play(shared, tl, rx, speed));
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .map_err(StartError::Runtime)?;
    rt.block_on(stop.cancelled());
    server.finish();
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
    sh.send([st.snapshot(json!({}))]);
    *idx = to;
}
