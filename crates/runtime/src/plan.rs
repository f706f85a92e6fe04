//! A run as a validated plan, and its execution.
//!
//! [`crate::run_request::plan_run`] turns a request (the CLI's flags, the config files)
//! into a [`RunPlan`] (nothing is opened or written then); [`RunPlan::validate`] checks
//! what spans several settings; [`execute`] opens the recording and the link, runs the
//! session on the real or the virtual clock, and finishes the file. One link type ([`LinkSpec`]) covers the simulated unit, serial,
//! SocketCAN and slcan, so the session is called once.

use crate::{
    balances::{ohaus_balance, simulated_balance, BalanceTaskError, SimBalance},
    disk::{check_before_run, recording_dir, DiskError, DiskPlan, DiskWatch},
    link::{memory_link, open_host_link, serial::SerialSpec, HostRx, HostTx, LinkSpec},
    session::{run_session, BalanceFeed, Connector, SessionConfig},
    subscribers::ChannelSubscriber,
    unit_task::{faulty_unit_tx, run_unit},
};
use firmware_protocol::{LineStates, UnitConfig};
use pumpbench_host_core::{
    core::{CoreConfig, HostCore, Summary},
    events::{EventBus, LogLevel, RunEvent, Subscriber},
    sequencer::{ReconnectPolicy, SequencerConfig, SessionEnd},
    Nanos,
};
use pumpbench_record::{
    recording::RecorderSubscriber,
    split::{part_path, SplitPolicy},
    RecordError, Recorder, RecorderOptions, RecorderStats, RecordingSummary, RunMetadata,
};
use pumpbench_unit::{SimUnit, UnitSettings};
use std::{collections::BTreeMap, path::PathBuf, time::Duration};
use tokio::sync::mpsc;
use tokio_util::sync::CancellationToken;

/// Which clock the run's tasks read.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum ClockKind {
    /// The wall clock: a real bench.
    #[default]
    Real,
    /// A virtual clock that jumps to the next timer whenever every task waits (tokio's
    /// paused time): the simulated unit, the balance and the host run as fast as the
    /// CPU allows, reproducibly. Only with the simulated unit in memory.
    Virtual,
}

/// A run's policy: the batching, timeouts and periods a run uses whatever the drive,
/// with their defaults, carried in [`crate::run_request::RunRequest::options`].
#[derive(Debug, Clone, Copy, PartialEq)]
#[non_exhaustive]
pub struct RunOptions {
    /// Samples per channel in one batch from the unit (`UnitConfig::samples_per_batch`).
    pub samples_per_batch: u16,
    /// The unit vents its lines when no heartbeat arrives for this long
    /// (`UnitConfig::heartbeat_timeout_ms`).
    pub heartbeat_timeout: Duration,
    /// How often the host sends a heartbeat.
    pub heartbeat: Duration,
    /// How long the unit has to answer a command.
    pub reply_timeout: Duration,
    /// How long the link is drained after Stop and Vent.
    pub drain: Duration,
    /// How often the simulated balance prints a reading.
    pub balance_period: Duration,
    /// How often `/link/stats` and progress are emitted.
    pub stats_period: Duration,
    /// A gap of this many sample periods or more abandons the cycles it falls in (a lost
    /// link), samples.
    pub max_sample_gap_samples: f64,
    /// The simulated unit's sensor noise when none is given, V (RMS).
    pub sim_noise_v: f64,
}

impl Default for RunOptions {
    fn default() -> Self {
        RunOptions {
            samples_per_batch: 40,
            heartbeat_timeout: Duration::from_millis(500),
            heartbeat: Duration::from_millis(100),
            reply_timeout: Duration::from_secs(3),
            drain: Duration::from_millis(300),
            balance_period: Duration::from_millis(200),
            stats_period: Duration::from_secs(1),
            max_sample_gap_samples: 50.0,
            sim_noise_v: 0.002,
        }
    }
}

impl RunOptions {
    /// The longest gap between samples that does not abandon a cycle at `sample_rate_hz`, s.
    pub fn max_sample_gap_s(&self, sample_rate_hz: u32) -> f64 {
        self.max_sample_gap_samples / f64::from(sample_rate_hz.max(1))
    }

    /// `heartbeat_timeout` in the unit's milliseconds.
    pub fn heartbeat_timeout_ms(&self) -> u32 {
        u32::try_from(self.heartbeat_timeout.as_millis()).unwrap_or(u32::MAX)
    }

    /// The sequencer's settings for one drive under these options: `unit_config` sent in
    /// Configure, the warm-up states, `steps` per cycle, run for `duration` (None: until
    /// cancelled). No zero reading, one segment, a lost link reopened with
    /// [`ReconnectPolicy::default`]; change the fields for anything else.
    pub fn sequencer_config(
        &self,
        unit_config: UnitConfig,
        warm_up: LineStates,
        steps: usize,
        duration: Option<Duration>,
    ) -> SequencerConfig {
        SequencerConfig {
            watchdog: SequencerConfig::watchdog_for(&unit_config, self.heartbeat),
            unit_config,
            warm_up,
            steps,
            duration,
            heartbeat: self.heartbeat,
            drive: true,
            zero: Duration::ZERO,
            reconnect: ReconnectPolicy::default(),
            reconnects: true,
            reply_timeout: self.reply_timeout,
            drain: self.drain,
            next_segments: Vec::new(),
        }
    }
}

/// Where Q_av's balance readings come from.
#[derive(Debug, Clone)]
pub enum BalancePlan {
    /// None (Q_av given by hand).
    None,
    /// The simulated balance weighing the true pump.
    Sim(Box<SimBalance>),
    /// An OHAUS balance on a serial port.
    Ohaus(SerialSpec),
}

/// A run, validated before anything is opened.
#[derive(Debug, Clone)]
pub struct RunPlan {
    /// The link to the unit.
    pub link: LinkSpec,
    /// The simulated unit (with [`LinkSpec::Memory`]).
    pub sim_unit: Option<UnitSettings>,
    /// The host core.
    pub core: CoreConfig,
    /// The sequencer.
    pub seq: SequencerConfig,
    /// The balance.
    pub balance: BalancePlan,
    /// The recording.
    pub output: PathBuf,
    /// Recorder options.
    pub recorder: RecorderOptions,
    /// Metadata (`run_config` gets the start time when it is known).
    pub metadata: RunMetadata,
    /// Real or virtual clock.
    pub clock: ClockKind,
    /// The wall-clock start (the origin), Unix ns; None: the real start.
    pub start_time_unix_ns: Option<u64>,
    /// How often `/link/stats` and progress are emitted.
    pub stats_period: Duration,
    /// Split recordings (`--split-every`, `--split-size`): then `output` names the set and
    /// the parts are `STEM-0000.mcap`, … ([`pumpbench_record::split::part_path`]).
    pub split: SplitPolicy,
    /// The disk-space check before and during the run (None: no check).
    pub disk: Option<DiskPlan>,
    /// The run's duration, for the disk-space check (None: until cancelled).
    pub duration_s: Option<f64>,
}

/// A plan that cannot run.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum PlanError {
    /// Settings that contradict each other, or a value out of range.
    #[error("{0}")]
    Invalid(String),
    /// The recording could not be created.
    #[error("creating {path}")]
    Recording {
        /// The file.
        path: PathBuf,
        /// Why.
        source: RecordError,
    },
    /// The disk cannot hold the run, or its free space cannot be read.
    #[error(transparent)]
    Disk(#[from] DiskError),
    /// The core could not be built.
    #[error("setting up the signal chain: {0}")]
    Core(#[from] pumpbench_host_core::core::CoreError),
    /// The runtime could not be built.
    #[error("starting the runtime: {0}")]
    Runtime(std::io::Error),
    /// The simulated unit could not be built.
    #[error("simulated unit: {0}")]
    Unit(String),
    /// The link could not be opened.
    #[error("opening {spec}")]
    Link {
        /// The link.
        spec: LinkSpec,
        /// Why.
        source: crate::link::LinkError,
    },
}

impl RunPlan {
    /// The file the recording starts in: `output`, or part 0 of a split recording.
    pub fn first_file(&self) -> PathBuf {
        if self.split.is_active() {
            part_path(&self.output, 0)
        } else {
            self.output.clone()
        }
    }

    /// Checks what spans several settings.
    pub fn validate(&self) -> Result<(), PlanError> {
        if self.clock == ClockKind::Virtual && self.link != LinkSpec::Memory {
            return Err(PlanError::Invalid(format!(
                "--sim-clock virtual needs the simulated unit in memory (--sim), not {}",
                self.link
            )));
        }
        if (self.link == LinkSpec::Memory) != self.sim_unit.is_some() {
            return Err(PlanError::Invalid(
                "the simulated unit goes with the in-memory link".into(),
            ));
        }
        self.core
            .drive
            .validate()
            .map_err(|e| PlanError::Invalid(e.to_string()))?;
        Ok(())
    }
}

/// Renames the recording from its temporary name into place at the warm-up edge.
struct PlaceAtOrigin {
    temp: PathBuf,
    target: PathBuf,
    placed: std::sync::Arc<std::sync::atomic::AtomicBool>,
}

impl Subscriber for PlaceAtOrigin {
    fn on_event(&mut self, _log_time: Nanos, ev: &RunEvent) {
        // The warm-up edge (the first step with a line not vented): the unit took the
        // run's configuration and pumps.
        let RunEvent::Step(st) = ev else { return };
        let vented = firmware_protocol::LineState::Vented.code();
        if self.placed.load(std::sync::atomic::Ordering::SeqCst)
            || [st.lines.v1_state, st.lines.c_state, st.lines.v2_state]
                .iter()
                .all(|c| *c == vented)
        {
            return;
        }
        if std::fs::rename(&self.temp, &self.target).is_ok() {
            self.placed.store(true, std::sync::atomic::Ordering::SeqCst);
        }
    }
}

/// What a run produced.
#[derive(Debug)]
pub struct RunReport {
    /// How the session ended.
    pub end: SessionEnd,
    /// The core's summary (`output`, `crc_errors` and recorder drops filled in).
    pub summary: Summary,
    /// The recorder's counters at the end.
    pub recorder_stats: RecorderStats,
    /// Closing the file.
    pub closed: Result<RecordingSummary, RecordError>,
    /// What the zero reading did.
    pub zero_outcome: Option<String>,
    /// The simulated unit's error, if it failed.
    pub unit_error: Option<String>,
    /// The balance task's error, if it failed.
    pub balance_error: Option<BalanceTaskError>,
    /// Events the bus could not hold until the origin.
    pub pending_dropped: u64,
}

/// The host link as a [`Connector`]: the in-memory link once, a serial or CAN link opened
/// again by path after a loss.
enum PlanConnector {
    Once(Option<(HostTx, HostRx)>),
    Reopen {
        spec: LinkSpec,
        first: Option<(HostTx, HostRx)>,
    },
}

impl Connector for PlanConnector {
    type Tx = HostTx;
    type Rx = HostRx;
    async fn connect(&mut self) -> Result<(HostTx, HostRx), String> {
        match self {
            PlanConnector::Once(pair) => pair
                .take()
                .ok_or_else(|| "this link cannot be opened again".to_string()),
            PlanConnector::Reopen { spec, first } => match first.take() {
                Some(p) => Ok(p),
                None => open_host_link(spec)
                    .await
                    .map_err(|e| format!("opening {spec}: {e}")),
            },
        }
    }
    fn reconnects(&self) -> bool {
        matches!(self, PlanConnector::Reopen { .. })
    }
}

/// The run's event bus: the recorder (lossless on the virtual clock), the placing of the
/// recording at its name, the disk watch, the caller's `subscribers`; and, with the
/// simulated balance, the events it follows.
fn run_bus(
    plan: &RunPlan,
    run_config: BTreeMap<String, String>,
    recorder: &Recorder,
    place: PlaceAtOrigin,
    subscribers: Vec<Box<dyn Subscriber>>,
) -> (EventBus, Option<mpsc::Receiver<(Nanos, RunEvent)>>) {
    let mut bus = EventBus::new(Nanos::now_unix().0, plan.start_time_unix_ns);
    bus.subscribe(Box::new(
        RecorderSubscriber::new(
            recorder.sender(),
            run_config,
            plan.clock == ClockKind::Virtual,
        )
        .with_split(plan.split, &plan.output),
    ));
    bus.subscribe(Box::new(place));
    if let Some(d) = &plan.disk {
        let sender = recorder.sender();
        bus.subscribe(Box::new(DiskWatch::new(
            d.clone(),
            recording_dir(&plan.first_file()),
            Box::new(move || sender.stats().bytes_written),
        )));
    }
    for s in subscribers {
        bus.subscribe(s);
    }
    let sim_balance_events = match &plan.balance {
        BalancePlan::Sim(_) => {
            let (sub, rx, _) = ChannelSubscriber::new(4096, |e| {
                matches!(
                    e,
                    RunEvent::Step(_) | RunEvent::RawBatch(_) | RunEvent::PlanSegment(_)
                )
            });
            bus.subscribe(Box::new(sub));
            Some(rx)
        }
        _ => None,
    };
    (bus, sim_balance_events)
}

/// The plan's tokio runtime: two workers on the wall clock, one paused thread on the
/// virtual clock.
fn runtime(clock: ClockKind) -> Result<tokio::runtime::Runtime, PlanError> {
    match clock {
        ClockKind::Real => tokio::runtime::Builder::new_multi_thread()
            .worker_threads(2)
            .enable_all()
            .build(),
        ClockKind::Virtual => tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .start_paused(true)
            .build(),
    }
    .map_err(PlanError::Runtime)
}

/// The recorder's queue on the virtual clock, messages.
const LOSSLESS_QUEUE_MESSAGES: usize = 1024;

/// Runs the plan: the recording, the link, the balance and the session, on the plan's
/// clock. `subscribers` (a status line, a test) get the run's events besides the
/// recorder; `cancel` stops the run like a signal (Stop → Vent → finish the file).
pub fn execute(
    plan: RunPlan,
    subscribers: Vec<Box<dyn Subscriber>>,
    cancel: CancellationToken,
) -> Result<RunReport, PlanError> {
    plan.validate()?;
    let mut core = HostCore::new(plan.core.clone())?;
    let mut metadata = plan.metadata.clone();
    let run_config = std::mem::take(&mut metadata.run_config);
    let first_file = plan.first_file();
    let dir = recording_dir(&first_file);
    let disk_warning = match &plan.disk {
        Some(d) => check_before_run(d, &dir, plan.duration_s)?,
        None => None,
    };
    // Until the run has its warm-up edge (the unit took the configuration and pumps), the
    // recording is written under a temporary name beside the target, so that a run the
    // unit refuses leaves an existing file as it was; it is renamed into place at that
    // edge (the open file is not disturbed).
    if first_file.is_dir() || (first_file.exists() && !plan.recorder.overwrite) {
        return Err(PlanError::Recording {
            path: first_file.clone(),
            source: RecordError::AlreadyExists {
                path: first_file.clone(),
            },
        });
    }
    let lossless = plan.clock == ClockKind::Virtual;
    let mut recorder_options = plan.recorder.clone();
    if lossless {
        // Nothing waits in real time: senders wait for space, so the queue needs no room for
        // bursts (a full 8192-message queue of 10 kHz batches holds ~8 MB).
        recorder_options.queue_capacity_messages = recorder_options
            .queue_capacity_messages
            .min(LOSSLESS_QUEUE_MESSAGES);
    }
    let temp = pumpbench_record::output::temp_beside(&first_file, "partial");
    let recorder = Recorder::create_with(
        &temp,
        &metadata,
        &RecorderOptions {
            overwrite: true,
            ..recorder_options
        },
    )
    .map_err(|source| PlanError::Recording {
        path: first_file.clone(),
        source,
    })?;
    let placed = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    let (mut bus, sim_balance_events) = run_bus(
        &plan,
        run_config,
        &recorder,
        PlaceAtOrigin {
            temp: temp.clone(),
            target: first_file.clone(),
            placed: placed.clone(),
        },
        subscribers,
    );
    if let Some(w) = disk_warning {
        bus.log(LogLevel::Warning, "pumpbench.disk", w);
    }
    let rt = runtime(plan.clock)?;
    let session_cfg = SessionConfig {
        stats_period: plan.stats_period,
        planned_s: plan.duration_s,
        ..SessionConfig::new(plan.seq.clone())
    };
    // Boxed: the session's state lives on the heap, not on the caller's stack (a test
    // thread has 2 MiB).
    let ((end, link), unit_error, balance_error) = rt.block_on(Box::pin(async {
        let (bal_tx, bal_rx) = tokio::sync::mpsc::channel::<BalanceFeed>(256);
        let bal_cancel = cancel.child_token();
        let balance = {
            let bal_cancel = bal_cancel.clone();
            let plan_balance = plan.balance.clone();
            async move {
                match plan_balance {
                    BalancePlan::None => {
                        drop(bal_tx);
                        Ok(())
                    }
                    BalancePlan::Sim(s) => {
                        if let Some(rx) = sim_balance_events {
                            simulated_balance(*s, rx, bal_tx, bal_cancel).await;
                        }
                        Ok(())
                    }
                    BalancePlan::Ohaus(spec) => ohaus_balance(spec, bal_tx, bal_cancel).await,
                }
            }
        };
        let unit_cancel = cancel.child_token();
        let (connector, unit) = match (&plan.link, plan.sim_unit.clone()) {
            (LinkSpec::Memory, Some(us)) => {
                let (host, unit_side) = memory_link(1 << 20);
                let unit_tx = faulty_unit_tx(unit_side.0, &us.faults);
                let unit = SimUnit::new(us).map_err(|e| PlanError::Unit(e.to_string()))?;
                let fut = run_unit(unit, unit_tx, unit_side.1, unit_cancel.clone());
                (PlanConnector::Once(Some(HostTx::memory(host))), Some(fut))
            }
            (spec, _) => {
                // Opened here first for a clear error; opened again after a loss.
                let first = open_host_link(spec)
                    .await
                    .map_err(|source| PlanError::Link {
                        spec: spec.clone(),
                        source,
                    })?;
                (
                    PlanConnector::Reopen {
                        spec: spec.clone(),
                        first: Some(first),
                    },
                    None,
                )
            }
        };
        let session = async {
            let (end, link) = Box::pin(run_session(
                session_cfg,
                &mut core,
                connector,
                Some(bal_rx),
                &mut bus,
                Some(recorder.sender()),
                cancel.clone(),
            ))
            .await;
            unit_cancel.cancel();
            bal_cancel.cancel();
            (end, link)
        };
        let unit = async {
            match unit {
                Some(f) => f.await.err().map(|e| e.to_string()),
                None => None,
            }
        };
        let (end, unit_error, balance_end) = tokio::join!(session, unit, balance);
        Ok::<_, PlanError>((end, unit_error, balance_end.err()))
    }))?;
    if let Some(e) = &balance_error {
        bus.log(LogLevel::Warning, "pumpbench.balance", e.to_string());
    }
    // The core said the zero reading's outcome on /log when it applied it.
    let zero_outcome = core.zero_outcome().map(str::to_string);
    let mut summary = core.emit_summary(end.name(), &mut bus);
    if let Some(note) = &summary.q_av_note {
        bus.log(LogLevel::Warning, "pumpbench.session", note.clone());
    }
    bus.log(
        match end {
            SessionEnd::Completed => LogLevel::Info,
            SessionEnd::Cancelled => LogLevel::Warning,
            _ => LogLevel::Error,
        },
        "pumpbench.session",
        format!("run ended: {end}"),
    );
    let pending_dropped = bus.pending_dropped();
    bus.finish();
    drop(bus);
    let recorder_stats = recorder.stats();
    let mut closed = recorder.close();
    if !placed.load(std::sync::atomic::Ordering::SeqCst) {
        if matches!(end, SessionEnd::UnitRefused(_)) {
            // The unit did not take the run: an existing file stays as it was.
            let _ = std::fs::remove_file(&temp);
        } else if let Err(source) = std::fs::rename(&temp, &first_file) {
            closed = Err(RecordError::Open {
                path: first_file.clone(),
                source,
            });
        }
    }
    summary.output = first_file.display().to_string();
    summary.dropped += recorder_stats.total_dropped();
    summary.crc_errors = link.crc_errors;
    Ok(RunReport {
        end,
        summary,
        recorder_stats,
        closed,
        zero_outcome,
        unit_error,
        balance_error,
        pending_dropped,
    })
}
