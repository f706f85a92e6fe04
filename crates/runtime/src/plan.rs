//! A run as a validated plan, and its execution.
//!
//! The CLI turns flags and config files into a [`RunPlan`] (nothing is opened or written
//! then); [`RunPlan::validate`] checks what spans several settings; [`execute`] opens the
//! recording and the link, runs the session on the real or the virtual clock, and
//! finishes the file. One link type ([`LinkSpec`]) covers the simulated unit, serial,
//! SocketCAN and slcan, so the session is called once.

use crate::balances::ohaus_balance;
use crate::balances::simulated_balance;
use crate::balances::BalanceTaskError;
use crate::balances::SimBalance;
use crate::disk::check_before_run;
use crate::disk::recording_dir;
use crate::disk::DiskError;
use crate::disk::DiskPlan;
use crate::disk::DiskWatch;
use crate::link::memory_link;
use crate::link::open_host_link;
use crate::link::serial::SerialSpec;
use crate::link::HostRx;
use crate::link::HostTx;
use crate::link::LinkSpec;
use crate::session::run_session;
use crate::session::BalanceFeed;
use crate::session::Connector;
use crate::session::SessionConfig;
use crate::subscribers::ChannelSubscriber;
use crate::unit_task::faulty_unit_tx;
use crate::unit_task::run_unit;
use pumpbench_host_core::core::CoreConfig;
use pumpbench_host_core::core::HostCore;
use pumpbench_host_core::core::Summary;
use pumpbench_host_core::events::EventBus;
use pumpbench_host_core::events::LogLevel;
use pumpbench_host_core::events::RunEvent;
use pumpbench_host_core::events::Subscriber;
use pumpbench_host_core::sequencer::SequencerConfig;
use pumpbench_host_core::sequencer::SessionEnd;
use pumpbench_host_core::Nanos;
use pumpbench_record::recording::RecorderSubscriber;
use pumpbench_record::split::part_path;
use pumpbench_record::split::SplitPolicy;
use pumpbench_record::RecordError;
use pumpbench_record::Recorder;
use pumpbench_record::RecorderOptions;
use pumpbench_record::RecorderStats;
use pumpbench_record::RecordingSummary;
use pumpbench_record::RunMetadata;
use pumpbench_unit::SimUnit;
use pumpbench_unit::UnitSettings;
use std::path::PathBuf;
use std::time::Duration;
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

/// Messages per second besides the raw batches and the decimated rows (unit status at
/// 10 Hz, balance readings, link stats, steps, cycle records), an upper estimate.
const OTHER_MESSAGES_PER_S: f64 = 25.0;
/// Topics with a row per decimated sample: `/signal/volts`, `/signal/delta_p`,
/// `/signal/q_measured`, `/model/q`, `/lines/pressure`.
const DECIMATED_TOPICS: f64 = 5.0;
/// JSON payload bytes per channel per sample of `/unit/raw_batch`, and of everything else
/// per second (the decimated rows at 100 Hz, status, balance, …): fitted to `--sim`
/// recordings of 5 channels, 331 kB/s at 10 kHz and 88 kB/s at 1 kHz.
const PAYLOAD_BYTES_PER_CHANNEL_SAMPLE: f64 = 5.4;
const PAYLOAD_BYTES_PER_S_FIXED: f64 = 61_000.0;
/// Safety factor on the payload estimate (real noise prints more digits).
const PAYLOAD_MARGIN: f64 = 1.1;

/// The longest run time one recording of `plan` can span and still be read whole by
/// `replay` and `fit`, s: the least of what their per-file limits allow
/// ([`pumpbench_record::inputs::MAX_BATCHES`] raw batches; the reader's file size, message payloads
/// and message count, [`pumpbench_record::salvage::DEFAULT_READ_LIMITS`]) at the plan's
/// sample rate, channels, batch size, decimation and estimated recording rate. At 10 kHz ×
/// 5 channels the payloads bind (about 1.6 h), at 1 kHz too (about 6 h).
pub fn readable_span_s(plan: &RunPlan) -> f64 {
    let u = &plan.seq.unit_config;
    let rate = f64::from(u.sample_rate_hz.max(1));
    let batches_per_s = rate / f64::from(u.samples_per_batch.max(1));
    let messages_per_s = batches_per_s
        + DECIMATED_TOPICS * rate / f64::from(plan.core.decimate.max(1))
        + OTHER_MESSAGES_PER_S;
    let channels = f64::from(u.channel_mask.channel_count());
    let payload_per_s = PAYLOAD_MARGIN
        * (PAYLOAD_BYTES_PER_CHANNEL_SAMPLE * channels * rate + PAYLOAD_BYTES_PER_S_FIXED);
    let limits = pumpbench_record::salvage::DEFAULT_READ_LIMITS;
    let mut span = (pumpbench_record::inputs::MAX_BATCHES as f64 / batches_per_s)
        .min(limits.max_messages as f64 / messages_per_s)
        .min(limits.max_message_bytes as f64 / payload_per_s);
    if let Some(d) = &plan.disk {
        span = span.min(limits.max_file_bytes as f64 / d.bytes_per_s.max(1.0));
    }
    span
}

/// A warning when one file of `plan` would span more run time than `replay` and `fit`
/// read from one recording ([`readable_span_s`]), naming the `--split-every`
/// that keeps each file within it. None for a run without a duration or a split limit.
pub fn readable_span_warning(plan: &RunPlan) -> Option<String> {
    let by_size = match (plan.split.size_bytes, &plan.disk) {
        (Some(b), Some(d)) => Some(b as f64 / d.bytes_per_s.max(1.0)),
        _ => None,
    };
    let file_span_s = [plan.duration_s, plan.split.every_s, by_size]
        .into_iter()
        .flatten()
        .fold(f64::INFINITY, f64::min);
    let max_s = readable_span_s(plan);
    if !file_span_s.is_finite() || file_span_s <= max_s {
        return None;
    }
    let hours = |s: f64| s / 3600.0;
    // A round --split-every below the limit: whole hours from 2 h, tens of minutes from
    // 30 min, else whole minutes.
    let minutes = max_s / 60.0;
    let split = if minutes >= 120.0 {
        format!("{}h", (minutes / 60.0).floor())
    } else if minutes >= 30.0 {
        format!("{}min", (minutes / 10.0).floor() * 10.0)
    } else {
        format!("{}min", minutes.floor().max(1.0))
    };
    let limits = pumpbench_record::salvage::DEFAULT_READ_LIMITS;
    let gib = |b: u64| b as f64 / f64::from(1u32 << 30);
    Some(format!(
        "one file of this run would span {:.1} h, but replay and fit read at most about {:.1} h of one recording at {} Hz (per file: {:.0} GiB of messages, {} messages, {} raw batches, {:.0} GiB of file): record with --split-every {split} or less so that each file can be analysed",
        hours(file_span_s),
        hours(max_s),
        plan.seq.unit_config.sample_rate_hz,
        gib(limits.max_message_bytes),
        limits.max_messages,
        pumpbench_record::inputs::MAX_BATCHES,
        gib(limits.max_file_bytes),
    ))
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
    let mut bus = EventBus::new(Nanos::now_unix().0, plan.start_time_unix_ns);
    bus.subscribe(Box::new(
        RecorderSubscriber::new(recorder.sender(), run_config, lossless)
            .with_split(plan.split, &plan.output),
    ));
    bus.subscribe(Box::new(PlaceAtOrigin {
        temp: temp.clone(),
        target: first_file.clone(),
        placed: placed.clone(),
    }));
    if let Some(d) = &plan.disk {
        let sender = recorder.sender();
        bus.subscribe(Box::new(DiskWatch::new(
            d.clone(),
            dir.clone(),
            Box::new(move || sender.stats().bytes_written),
        )));
    }
    for s in subscribers {
        bus.subscribe(s);
    }
    if let Some(w) = disk_warning {
        bus.log(LogLevel::Warning, "pumpbench.disk", w);
    }
    if let Some(w) = readable_span_warning(&plan) {
        bus.log(LogLevel::Warning, "pumpbench.recording", w);
    }
    let sim_balance_events = match &plan.balance {
        BalancePlan::Sim(_) => {
            let (sub, rx, _) = ChannelSubscriber::new(4096, |e| {
                matches!(e, RunEvent::Step(_) | RunEvent::RawBatch(_))
            });
            bus.subscribe(Box::new(sub));
            Some(rx)
        }
        _ => None,
    };
    let rt = match plan.clock {
        ClockKind::Real => tokio::runtime::Builder::new_multi_thread()
            .worker_threads(2)
            .enable_all()
            .build(),
        ClockKind::Virtual => tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .start_paused(true)
            .build(),
    }
    .map_err(PlanError::Runtime)?;
    let session_cfg = SessionConfig {
        seq: plan.seq.clone(),
        stats_period: plan.stats_period,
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
    let zero_outcome = core.zero_outcome().map(str::to_string);
    if let Some(z) = &zero_outcome {
        bus.log(
            LogLevel::Info,
            "pumpbench.core",
            format!("zero reading: {z}"),
        );
    }
    let mut summary = core.emit_summary(end.name(), &mut bus);
    if let Some(note) = &summary.q_av_note {
        bus.log(LogLevel::Warning, "pumpbench.core", note.clone());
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
