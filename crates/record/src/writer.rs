//! The recorder: a handle that queues messages, and a dedicated writer thread
//! that owns the MCAP writer.
//!
//! ```text
//!  tasks ──try_record / record_blocking──▶ bounded queue ──▶ writer thread ──▶ file.mcap
//!        (JSON encoded on the caller)        (capacity N)     flush ≤ flush_interval,
//!                                                             finish on close / drop
//! ```
//!
//! The writer finishes the current chunk and flushes it to the OS at the
//! latest `flush_interval` (default 500 ms) after the first unflushed message,
//! so a crash of the process loses at most that much. Chunks are assembled in
//! memory and written whole, so a killed recording ends in at most one
//! partial record, which [`crate::reader::StreamingReader`] stops at.
//!
//! A split ([`RecordSender::split`]) finishes the file and continues in a new one at that
//! point of the queue, so nothing is lost or written twice at the seam: the new file gets
//! every metadata record written so far again (the same `run_config`, hence the same time
//! base), its own `split` record and a `recorder` record with its own counters.

use std::{
    collections::BTreeMap,
    fs::{File, OpenOptions},
    io::{self, BufWriter, Seek, SeekFrom, Write},
    path::{Path, PathBuf},
    sync::{
        atomic::{AtomicBool, AtomicU64, AtomicUsize, Ordering},
        mpsc::{self, Receiver, RecvTimeoutError, SyncSender, TryRecvError, TrySendError},
        Arc, Condvar, Mutex,
    },
    thread::JoinHandle,
    time::{Duration, Instant},
};

use crate::{
    error::RecordError,
    mcap_file::{IndexSpill, McapFile},
    METADATA_CALIBRATION, METADATA_RECORDER, METADATA_RUN_CONFIG, METADATA_SPLIT,
    METADATA_SPLIT_NEXT, METADATA_VERSIONS,
};
use pumpbench_host_core::{
    topics::{Topic, TopicMessage, MESSAGE_ENCODING, SCHEMA_ENCODING},
    Nanos,
};

/// How the recorder is set up. `Default` gives the values documented per field.
#[derive(Debug, Clone, PartialEq)]
pub struct RecorderOptions {
    /// Replace an existing file at the path (default false: refuse).
    pub overwrite: bool,
    /// Create missing parent directories (default false: refuse).
    pub create_dirs: bool,
    /// Messages the queue to the writer thread holds (default 8192, at least 1).
    pub queue_capacity_messages: usize,
    /// Longest time a written message waits before its chunk is flushed to the OS
    /// (default 500 ms; 1 ms ..= 1 s).
    pub flush_interval: Duration,
    /// Target uncompressed chunk size, bytes (default 1 MiB, at least 1 KiB).
    pub chunk_size_bytes: u64,
    /// zstd compression level (default 0 = zstd's default, 3).
    pub zstd_level: u32,
    /// zstd worker threads (default 0: compress on the writer thread itself).
    pub zstd_threads: u32,
}

impl Default for RecorderOptions {
    fn default() -> Self {
        RecorderOptions {
            overwrite: false,
            create_dirs: false,
            queue_capacity_messages: 8192,
            flush_interval: Duration::from_millis(500),
            chunk_size_bytes: 1024 * 1024,
            zstd_level: 0,
            zstd_threads: 0,
        }
    }
}

impl RecorderOptions {
    /// `mcap::WriteOptions` equivalent to the files the recorder writes (zstd chunks
    /// buffered in memory, so the file never holds a placeholder chunk header; no message
    /// index records). The recorder has its own writer ([`crate::mcap_file`]) whose memory
    /// does not grow with the file; this is for benchmarks that compare it against the bare
    /// `mcap` writer with identical settings.
    pub fn mcap_write_options(&self) -> mcap::WriteOptions {
        mcap::WriteOptions::new()
            .emit_message_indexes(false)
            .compression(Some(mcap::Compression::Zstd))
            .compression_level(self.zstd_level)
            .compression_threads(self.zstd_threads)
            .chunk_size(Some(self.chunk_size_bytes))
            .disable_seeking(true)
            .profile("")
            .library(concat!(
                "pumpbench/",
                env!("CARGO_PKG_VERSION"),
                " ",
                "mcap-rust"
            ))
    }

    fn validate(&self) -> Result<(), RecordError> {
        if self.queue_capacity_messages == 0 {
            return Err(RecordError::InvalidOption {
                name: "queue_capacity_messages",
                value: "0".into(),
                reason: "must be at least 1",
            });
        }
        if self.flush_interval < Duration::from_millis(1)
            || self.flush_interval > Duration::from_secs(1)
        {
            return Err(RecordError::InvalidOption {
                name: "flush_interval",
                value: format!("{:?}", self.flush_interval),
                reason: "must be 1 ms ..= 1 s",
            });
        }
        if self.chunk_size_bytes < 1024 {
            return Err(RecordError::InvalidOption {
                name: "chunk_size_bytes",
                value: self.chunk_size_bytes.to_string(),
                reason: "must be at least 1024",
            });
        }
        Ok(())
    }
}

/// What the caller puts in the file's metadata records. The recorder adds a
/// `"versions"` record itself, and a `"recorder"` record with its counters on close.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct RunMetadata {
    /// The `"run_config"` record, e.g. `config_toml` → the TOML text, `cli_args` → the
    /// command line.
    pub run_config: BTreeMap<String, String>,
    /// The `"calibration"` record (sensor offsets and spans, Q_av, …).
    pub calibration: BTreeMap<String, String>,
}

/// Counters of a recorder, readable at any time from any handle.
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub struct RecorderStats {
    /// Bytes handed to the OS so far.
    pub bytes_written: u64,
    /// Chunks flushed so far (time- or size-triggered, and explicit).
    pub flushes: u64,
    /// Messages written per topic, indexed by [`Topic::index`].
    pub messages_per_topic: [u64; Topic::COUNT],
    /// Messages dropped per topic (queue full, timeout, writer stopped).
    pub dropped_per_topic: [u64; Topic::COUNT],
    /// The first write error, formatted, if the writer failed.
    pub first_error: Option<String>,
}

impl RecorderStats {
    /// Messages written on `topic`.
    pub fn messages(&self, topic: Topic) -> u64 {
        self.messages_per_topic[topic.index()]
    }
    /// Messages dropped on `topic`.
    pub fn dropped(&self, topic: Topic) -> u64 {
        self.dropped_per_topic[topic.index()]
    }
    /// Messages written on all topics.
    pub fn total_messages(&self) -> u64 {
        self.messages_per_topic.iter().sum()
    }
    /// Messages dropped on all topics.
    pub fn total_dropped(&self) -> u64 {
        self.dropped_per_topic.iter().sum()
    }
}

/// The result of a clean close.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RecordingSummary {
    /// The file written.
    pub path: PathBuf,
    /// Final counters.
    pub stats: RecorderStats,
}

/// State shared between the handles and the writer thread.
#[derive(Debug, Default)]
struct Shared {
    bytes_written: AtomicU64,
    flushes: AtomicU64,
    written: [AtomicU64; Topic::COUNT],
    dropped: [AtomicU64; Topic::COUNT],
    stopped: AtomicBool,
    first_error: Mutex<Option<Arc<mcap::McapError>>>,
    /// Messages in the queue (incremented before a send, decremented after a receive).
    queued: AtomicUsize,
    /// Blocked senders are woken when `queued` falls to this (half the capacity), not
    /// once per freed slot: one wake-up per half queue instead of a context-switch
    /// ping-pong per message when the writer is the bottleneck.
    low_water: usize,
    /// Number of senders waiting on `space`.
    waiters: AtomicUsize,
    space_lock: Mutex<()>,
    space: Condvar,
}

impl Shared {
    fn stats(&self) -> RecorderStats {
        RecorderStats {
            bytes_written: self.bytes_written.load(Ordering::Relaxed),
            flushes: self.flushes.load(Ordering::Relaxed),
            messages_per_topic: std::array::from_fn(|i| self.written[i].load(Ordering::Relaxed)),
            dropped_per_topic: std::array::from_fn(|i| self.dropped[i].load(Ordering::Relaxed)),
            first_error: self.first_error().map(|e| error_chain(e.as_ref())),
        }
    }

    fn first_error(&self) -> Option<Arc<mcap::McapError>> {
        self.first_error.lock().ok().and_then(|g| g.clone())
    }

    fn count_drop(&self, topic: Topic) -> u64 {
        self.dropped[topic.index()].fetch_add(1, Ordering::Relaxed) + 1
    }

    /// Called by the writer after each receive.
    fn received(&self) {
        let left = self.queued.fetch_sub(1, Ordering::AcqRel).saturating_sub(1);
        if left <= self.low_water && self.waiters.load(Ordering::Acquire) > 0 {
            self.wake_senders();
        }
    }

    fn wake_senders(&self) {
        let _guard = self.space_lock.lock();
        self.space.notify_all();
    }

    /// Waits until the queue has drained to the low-water mark, the writer stopped, or
    /// `deadline` passed.
    #[allow(clippy::disallowed_methods)] // the writer thread and its callers wait on the wall clock
    fn wait_for_space(&self, deadline: Option<Instant>) {
        self.waiters.fetch_add(1, Ordering::AcqRel);
        if let Ok(mut guard) = self.space_lock.lock() {
            while self.queued.load(Ordering::Acquire) > self.low_water
                && !self.stopped.load(Ordering::Acquire)
            {
                // A bounded wait also covers a writer that exits without waking us.
                let mut wait = Duration::from_millis(20);
                if let Some(deadline) = deadline {
                    let now = Instant::now();
                    if now >= deadline {
                        break;
                    }
                    wait = wait.min(deadline - now);
                }
                match self.space.wait_timeout(guard, wait) {
                    Ok((g, _)) => guard = g,
                    Err(_) => break,
                }
            }
        }
        self.waiters.fetch_sub(1, Ordering::AcqRel);
    }
}

fn error_chain(e: &dyn std::error::Error) -> String {
    let mut s = e.to_string();
    let mut cur = e.source();
    while let Some(c) = cur {
        s.push_str(": ");
        s.push_str(&c.to_string());
        cur = c.source();
    }
    s
}

enum Offer {
    Queued,
    Full(Command),
    Stopped,
}

enum Command {
    Message {
        topic: Topic,
        log_time: Nanos,
        publish_time: Nanos,
        data: Vec<u8>,
    },
    Metadata {
        name: String,
        entries: BTreeMap<String, String>,
    },
    Flush {
        done: SyncSender<()>,
    },
    /// Finish the file and continue in `path`, with `split` as its `split` record.
    Split {
        path: PathBuf,
        split: BTreeMap<String, String>,
    },
    Close,
}

/// A cloneable, `Send` handle for queueing messages from any task or thread.
/// Obtain one with [`Recorder::sender`]; it outlives nothing: once the
/// recorder is closed, sends fail with [`RecordError::Stopped`].
#[derive(Clone)]
pub struct RecordSender {
    tx: SyncSender<Command>,
    shared: Arc<Shared>,
    path: Arc<Path>,
}

impl std::fmt::Debug for RecordSender {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("RecordSender")
            .field("path", &self.path)
            .finish_non_exhaustive()
    }
}

fn encode<M: TopicMessage>(msg: &M) -> Result<Vec<u8>, RecordError> {
    serde_json::to_vec(msg).map_err(|source| RecordError::Encode {
        topic: M::TOPIC,
        source,
    })
}

#[allow(clippy::disallowed_methods)] // a bounded wait on the wall clock (record_timeout)
impl RecordSender {
    /// Queues `msg` without blocking. `log_time` is the time the message is about: its
    /// publish time, and its log time but for a core input recorded after one logged at or
    /// after it (then 1 ns after that one, [`log_time_after`]).
    ///
    /// A full queue drops the message, counts it in [`RecorderStats::dropped_per_topic`]
    /// and returns [`RecordError::QueueFull`]; a stopped writer returns
    /// [`RecordError::Stopped`] (also counted).
    pub fn try_record<M: TopicMessage>(&self, log_time: Nanos, msg: &M) -> Result<(), RecordError> {
        let data = encode(msg)?;
        self.try_record_json(M::TOPIC, log_time, data)
    }

    /// Like [`Self::try_record`] for a message already encoded as JSON matching the
    /// topic's schema (e.g. copied from another recording).
    pub fn try_record_json(
        &self,
        topic: Topic,
        log_time: Nanos,
        json: Vec<u8>,
    ) -> Result<(), RecordError> {
        let cmd = Command::Message {
            topic,
            log_time,
            publish_time: log_time,
            data: json,
        };
        match self.offer(cmd) {
            Offer::Queued => Ok(()),
            Offer::Full(_) => Err(RecordError::QueueFull {
                topic,
                dropped_on_topic: self.shared.count_drop(topic),
            }),
            Offer::Stopped => Err(self.stopped(topic)),
        }
    }

    /// Queues `msg`, waiting for queue space as long as the writer runs. Returns
    /// [`RecordError::Stopped`] (message counted as dropped) if the writer has stopped.
    /// Do not call it on an async runtime thread; use [`Self::try_record`] there.
    pub fn record_blocking<M: TopicMessage>(
        &self,
        log_time: Nanos,
        msg: &M,
    ) -> Result<(), RecordError> {
        self.send_waiting(log_time, msg, None)
    }

    /// Queues `msg`, waiting at most `timeout` for queue space; on timeout the message is
    /// dropped, counted, and [`RecordError::Timeout`] returned.
    pub fn record_timeout<M: TopicMessage>(
        &self,
        log_time: Nanos,
        msg: &M,
        timeout: Duration,
    ) -> Result<(), RecordError> {
        self.send_waiting(log_time, msg, Some(Instant::now() + timeout))
            .map_err(|e| match e {
                RecordError::Timeout { topic, .. } => RecordError::Timeout {
                    topic,
                    timeout_ms: u64::try_from(timeout.as_millis()).unwrap_or(u64::MAX),
                },
                other => other,
            })
    }

    #[allow(clippy::disallowed_methods)] // the writer thread and its callers wait on the wall clock
    fn send_waiting<M: TopicMessage>(
        &self,
        log_time: Nanos,
        msg: &M,
        deadline: Option<Instant>,
    ) -> Result<(), RecordError> {
        self.send_waiting_json(M::TOPIC, log_time, encode(msg)?, deadline)
    }

    /// Like [`Self::record_blocking`] for a message already encoded as JSON matching the
    /// topic's schema.
    pub fn record_json_blocking(
        &self,
        topic: Topic,
        log_time: Nanos,
        json: Vec<u8>,
    ) -> Result<(), RecordError> {
        self.send_waiting_json(topic, log_time, json, None)
    }

    #[allow(clippy::disallowed_methods)] // the writer thread and its callers wait on the wall clock
    fn send_waiting_json(
        &self,
        topic: Topic,
        log_time: Nanos,
        data: Vec<u8>,
        deadline: Option<Instant>,
    ) -> Result<(), RecordError> {
        let mut cmd = Command::Message {
            topic,
            log_time,
            publish_time: log_time,
            data,
        };
        loop {
            match self.offer(cmd) {
                Offer::Queued => return Ok(()),
                Offer::Stopped => return Err(self.stopped(topic)),
                Offer::Full(back) => {
                    if deadline.is_some_and(|d| Instant::now() >= d) {
                        self.shared.count_drop(topic);
                        return Err(RecordError::Timeout {
                            topic,
                            timeout_ms: 0,
                        });
                    }
                    cmd = back;
                    self.shared.wait_for_space(deadline);
                }
            }
        }
    }

    /// One non-blocking attempt, keeping `queued` exact.
    fn offer(&self, cmd: Command) -> Offer {
        if self.shared.stopped.load(Ordering::Acquire) {
            return Offer::Stopped;
        }
        self.shared.queued.fetch_add(1, Ordering::AcqRel);
        match self.tx.try_send(cmd) {
            Ok(()) => Offer::Queued,
            Err(e) => {
                self.shared.queued.fetch_sub(1, Ordering::AcqRel);
                match e {
                    TrySendError::Full(cmd) => Offer::Full(cmd),
                    TrySendError::Disconnected(_) => Offer::Stopped,
                }
            }
        }
    }

    /// Queues a metadata record (blocking like [`Self::record_blocking`]), e.g. a
    /// `"calibration"` record computed at the end of the run.
    pub fn record_metadata(
        &self,
        name: &str,
        entries: BTreeMap<String, String>,
    ) -> Result<(), RecordError> {
        let cmd = Command::Metadata {
            name: name.to_string(),
            entries,
        };
        self.tx.send(cmd).map_err(|_| RecordError::Stopped {
            path: self.path.to_path_buf(),
            topic: Topic::RunSummary,
        })
    }

    /// Waits until everything queued before this call is written and flushed to the OS.
    /// Returns the writer's error if it has failed.
    pub fn flush(&self) -> Result<(), RecordError> {
        let (done, wait) = mpsc::sync_channel(1);
        if self.tx.send(Command::Flush { done }).is_err() || wait.recv().is_err() {
            return Err(self
                .failure()
                .unwrap_or_else(|| self.stopped(Topic::RunSummary)));
        }
        Ok(())
    }

    /// Asks the writer to finish its chunk and flush it, without waiting (a recording on
    /// the virtual clock flushes on run time, as a real one does on the wall clock).
    pub fn request_flush(&self) {
        let (done, _) = mpsc::sync_channel(1);
        let _ = self.tx.send(Command::Flush { done });
    }

    /// The counters so far.
    pub fn stats(&self) -> RecorderStats {
        self.shared.stats()
    }

    /// Finishes the current file after everything queued before this call and continues
    /// in a new file at `path` (created like the first: same overwrite and directory
    /// options), without waiting. The new file repeats every metadata record written so
    /// far and gets `split` as its [`crate::METADATA_SPLIT`] record. A recorder on a sink
    /// other than a file cannot split: the writer then fails with that error.
    pub fn split(&self, path: PathBuf, split: BTreeMap<String, String>) -> Result<(), RecordError> {
        self.tx
            .send(Command::Split { path, split })
            .map_err(|_| self.stopped(Topic::RunSummary))
    }

    /// The file being written.
    pub fn path(&self) -> &Path {
        &self.path
    }

    fn stopped(&self, topic: Topic) -> RecordError {
        self.shared.count_drop(topic);
        RecordError::Stopped {
            path: self.path.to_path_buf(),
            topic,
        }
    }

    fn failure(&self) -> Option<RecordError> {
        self.shared.first_error().map(|source| RecordError::Write {
            path: self.path.to_path_buf(),
            bytes_written: self.shared.bytes_written.load(Ordering::Relaxed),
            source,
        })
    }
}

/// The recorder: owns the writer thread. Closing it (or dropping it) finishes the file.
#[derive(Debug)]
pub struct Recorder {
    sender: RecordSender,
    thread: Option<JoinHandle<()>>,
}

impl Recorder {
    /// Creates `path` with default [`RecorderOptions`] (no overwrite, no directory
    /// creation), writes schemas, channels and metadata, flushes them, and starts the
    /// writer thread. Fails before the run if the file cannot be written.
    pub fn create(path: impl AsRef<Path>, metadata: &RunMetadata) -> Result<Recorder, RecordError> {
        Recorder::create_with(path, metadata, &RecorderOptions::default())
    }

    /// Like [`Recorder::create`] with explicit options.
    pub fn create_with(
        path: impl AsRef<Path>,
        metadata: &RunMetadata,
        options: &RecorderOptions,
    ) -> Result<Recorder, RecordError> {
        options.validate()?;
        let path = path.as_ref().to_path_buf();
        let file = open_file(&path, options)?;
        let opts = options.clone();
        let reopen: Reopen<File> = Box::new(move |p: &Path| open_file(p, &opts));
        let spill = IndexSpill::beside(&path);
        Recorder::start_with(path, file, metadata, options, Some(reopen), spill)
    }

    /// Starts a recorder on any seekable sink (tests use failing sinks). `path` is only
    /// used in messages.
    #[cfg(test)]
    pub(crate) fn start<W: Write + Seek + Send + 'static>(
        path: PathBuf,
        sink: W,
        metadata: &RunMetadata,
        options: &RecorderOptions,
    ) -> Result<Recorder, RecordError> {
        Recorder::start_with(
            path,
            sink,
            metadata,
            options,
            None,
            IndexSpill::Memory(Vec::new()),
        )
    }

    fn start_with<W: Write + Seek + Send + 'static>(
        path: PathBuf,
        sink: W,
        metadata: &RunMetadata,
        options: &RecorderOptions,
        reopen: Option<Reopen<W>>,
        spill: IndexSpill,
    ) -> Result<Recorder, RecordError> {
        options.validate()?;
        let shared = Arc::new(Shared {
            low_water: options.queue_capacity_messages / 2,
            ..Shared::default()
        });
        let counting = CountingWriter {
            inner: sink,
            shared: shared.clone(),
        };
        let fail = |source: mcap::McapError, shared: &Shared| RecordError::Write {
            path: path.clone(),
            bytes_written: shared.bytes_written.load(Ordering::Relaxed),
            source: Arc::new(source),
        };
        let mut writer = new_mcap_file(counting, options, spill).map_err(|e| fail(e, &shared))?;
        write_initial_metadata(&mut writer, metadata).map_err(|e| fail(e, &shared))?;
        let channel_ids = register_topics(&mut writer).map_err(|e| fail(e, &shared))?;
        writer.flush().map_err(|e| fail(e, &shared))?;

        let (tx, rx) = mpsc::sync_channel(options.queue_capacity_messages);
        let path: Arc<Path> = Arc::from(path.as_path());
        let thread_shared = shared.clone();
        let flush_interval = options.flush_interval;
        let write_options = options.clone();
        let repeated: Vec<(String, BTreeMap<String, String>)> = [
            (METADATA_RUN_CONFIG, metadata.run_config.clone()),
            (METADATA_VERSIONS, versions_metadata()),
            (METADATA_CALIBRATION, metadata.calibration.clone()),
        ]
        .into_iter()
        .filter(|(name, e)| !e.is_empty() || *name == METADATA_VERSIONS)
        .map(|(n, e)| (n.to_string(), e))
        .collect();
        let thread = std::thread::Builder::new()
            .name("pumpbench-recorder".into())
            .spawn(move || {
                let state = WriterThread {
                    writer: Some(writer),
                    channel_ids,
                    sequences: [0; Topic::COUNT],
                    last_input_log_ns: None,
                    shared: thread_shared,
                    flush_interval,
                    reopen,
                    write_options,
                    repeated,
                    file_base: [0; Topic::COUNT],
                    file_base_dropped: [0; Topic::COUNT],
                };
                state.run(rx);
            })
            .map_err(|source| RecordError::Open {
                path: path.to_path_buf(),
                source,
            })?;
        Ok(Recorder {
            sender: RecordSender { tx, shared, path },
            thread: Some(thread),
        })
    }

    /// A cloneable handle for other tasks / threads.
    pub fn sender(&self) -> RecordSender {
        self.sender.clone()
    }

    /// See [`RecordSender::try_record`].
    pub fn try_record<M: TopicMessage>(&self, log_time: Nanos, msg: &M) -> Result<(), RecordError> {
        self.sender.try_record(log_time, msg)
    }

    /// See [`RecordSender::record_blocking`].
    pub fn record_blocking<M: TopicMessage>(
        &self,
        log_time: Nanos,
        msg: &M,
    ) -> Result<(), RecordError> {
        self.sender.record_blocking(log_time, msg)
    }

    /// See [`RecordSender::record_timeout`].
    pub fn record_timeout<M: TopicMessage>(
        &self,
        log_time: Nanos,
        msg: &M,
        timeout: Duration,
    ) -> Result<(), RecordError> {
        self.sender.record_timeout(log_time, msg, timeout)
    }

    /// See [`RecordSender::record_metadata`].
    pub fn record_metadata(
        &self,
        name: &str,
        entries: BTreeMap<String, String>,
    ) -> Result<(), RecordError> {
        self.sender.record_metadata(name, entries)
    }

    /// See [`RecordSender::flush`].
    pub fn flush(&self) -> Result<(), RecordError> {
        self.sender.flush()
    }

    /// The counters so far.
    pub fn stats(&self) -> RecorderStats {
        self.sender.stats()
    }

    /// The file being written.
    pub fn path(&self) -> &Path {
        self.sender.path()
    }

    /// Writes everything queued, finishes the file (summary, footer) and syncs it to disk.
    /// Returns the first write error if the writer failed at any point.
    pub fn close(mut self) -> Result<RecordingSummary, RecordError> {
        self.shutdown()
    }

    fn shutdown(&mut self) -> Result<RecordingSummary, RecordError> {
        let Some(thread) = self.thread.take() else {
            return Ok(self.summary());
        };
        // Err means the thread already stopped (after a failure); join tells the rest.
        let _ = self.sender.tx.send(Command::Close);
        if thread.join().is_err() {
            return Err(RecordError::WriterPanicked {
                path: self.sender.path.to_path_buf(),
            });
        }
        match self.sender.failure() {
            Some(err) => Err(err),
            None => Ok(self.summary()),
        }
    }

    fn summary(&self) -> RecordingSummary {
        RecordingSummary {
            path: self.sender.path.to_path_buf(),
            stats: self.sender.stats(),
        }
    }
}

impl Drop for Recorder {
    /// Finishes the file like [`Recorder::close`]. An error cannot be returned from
    /// here, so it is logged (tracing, error level; it is also in [`RecordSender::stats`]).
    fn drop(&mut self) {
        if let Err(err) = self.shutdown() {
            tracing::error!(target: "pumpbench", "recorder: {}", error_chain(&err));
        }
    }
}

fn open_file(path: &Path, options: &RecorderOptions) -> Result<File, RecordError> {
    if path.file_name().is_none() {
        return Err(RecordError::NotAFile {
            path: path.to_path_buf(),
        });
    }
    let dir = match path.parent() {
        Some(p) if !p.as_os_str().is_empty() => p.to_path_buf(),
        _ => PathBuf::from("."),
    };
    if !dir.is_dir() {
        if !options.create_dirs {
            return Err(RecordError::MissingDirectory { dir });
        }
        std::fs::create_dir_all(&dir).map_err(|source| RecordError::CreateDirectory {
            dir: dir.clone(),
            source,
        })?;
    }
    if path.is_dir() {
        return Err(RecordError::AlreadyExists {
            path: path.to_path_buf(),
        });
    }
    let mut open = OpenOptions::new();
    open.write(true);
    if options.overwrite {
        open.create(true).truncate(true);
    } else {
        open.create_new(true);
    }
    open.open(path).map_err(|source| {
        if source.kind() == io::ErrorKind::AlreadyExists {
            RecordError::AlreadyExists {
                path: path.to_path_buf(),
            }
        } else {
            RecordError::Open {
                path: path.to_path_buf(),
                source,
            }
        }
    })
}

fn register_topics<W: Write>(
    writer: &mut McapFile<W>,
) -> Result<[u16; Topic::COUNT], mcap::McapError> {
    let mut ids = [0u16; Topic::COUNT];
    for topic in Topic::ALL {
        // A Value always serializes.
        let schema = serde_json::to_vec(&topic.json_schema()).unwrap_or_default();
        let schema_id = writer.add_schema(topic.schema_name(), SCHEMA_ENCODING, &schema)?;
        ids[topic.index()] = writer.add_channel(schema_id, topic.name(), MESSAGE_ENCODING)?;
    }
    Ok(ids)
}

/// The `"versions"` metadata record.
pub fn versions_metadata() -> BTreeMap<String, String> {
    BTreeMap::from([
        (
            "pumpbench".to_string(),
            env!("CARGO_PKG_VERSION").to_string(),
        ),
        (
            "protocol_version".to_string(),
            firmware_protocol::PROTOCOL_VERSION.to_string(),
        ),
        ("mcap_rust".to_string(), mcap::VERSION.to_string()),
        (
            "recording_format".to_string(),
            pumpbench_host_core::topics::RECORDING_FORMAT.to_string(),
        ),
    ])
}

fn write_initial_metadata<W: Write>(
    writer: &mut McapFile<W>,
    metadata: &RunMetadata,
) -> Result<(), mcap::McapError> {
    for (name, entries) in [
        (METADATA_RUN_CONFIG, metadata.run_config.clone()),
        (METADATA_VERSIONS, versions_metadata()),
        (METADATA_CALIBRATION, metadata.calibration.clone()),
    ] {
        if entries.is_empty() && name != METADATA_VERSIONS {
            // Written later (a run's configuration once its start time is known).
            continue;
        }
        writer.write_metadata(name, &entries)?;
    }
    Ok(())
}

/// Counts bytes handed to the OS.
struct CountingWriter<W> {
    inner: W,
    shared: Arc<Shared>,
}

impl<W: Write> Write for CountingWriter<W> {
    fn write(&mut self, buf: &[u8]) -> io::Result<usize> {
        let n = self.inner.write(buf)?;
        self.shared
            .bytes_written
            .fetch_add(n as u64, Ordering::Relaxed);
        Ok(n)
    }
    fn flush(&mut self) -> io::Result<()> {
        self.inner.flush()
    }
}

impl<W: Seek> Seek for CountingWriter<W> {
    fn seek(&mut self, pos: SeekFrom) -> io::Result<u64> {
        self.inner.seek(pos)
    }
}

/// Something that can be synced to disk at the end (a `File`; other sinks do nothing).
trait SyncAll {
    fn sync_all_data(&mut self) -> io::Result<()>;
}

impl<W: Write + Seek + Send + 'static> SyncAll for W {
    fn sync_all_data(&mut self) -> io::Result<()> {
        let any: &mut dyn std::any::Any = self;
        match any.downcast_mut::<File>() {
            Some(file) => file.sync_all(),
            None => Ok(()),
        }
    }
}

/// Opens the next file of a split recording.
type Reopen<W> = Box<dyn FnMut(&Path) -> Result<W, RecordError> + Send>;

/// How long the writer thread sleeps when the queue runs dry in a burst of messages, before
/// it blocks (see `WriterThread::serve`): at most this much is added to a message's way to the
/// file, against the `flush_interval` of 500 ms.
const BATCH_WAIT: Duration = Duration::from_millis(2);

type McapWriter<W> = McapFile<BufWriter<CountingWriter<W>>>;

/// Starts an MCAP file on `counting` with the recorder's options.
fn new_mcap_file<W: Write>(
    counting: CountingWriter<W>,
    options: &RecorderOptions,
    spill: IndexSpill,
) -> Result<McapWriter<W>, mcap::McapError> {
    McapFile::new(
        BufWriter::with_capacity(64 * 1024, counting),
        concat!("pumpbench/", env!("CARGO_PKG_VERSION")),
        options.chunk_size_bytes,
        options.zstd_level,
        options.zstd_threads,
        spill,
    )
}

/// The topics the host core takes as its inputs (`replay` and `fit` feed them back to a
/// core): their log times are the recording's clock ([`log_time_after`]), so that their
/// order is known from the times alone. Every other topic (what the core computes, what
/// passes through it) is logged at the time it is about.
pub const CORE_INPUT_TOPICS: [Topic; 4] = [
    Topic::UnitStep,
    Topic::UnitRawBatch,
    Topic::BalanceReading,
    Topic::LinkGap,
];

/// The log time of a core input ([`CORE_INPUT_TOPICS`]) recorded after one logged at
/// `last_ns`, whose own time (the time it is about, its publish time) is `t_ns`: `t_ns`, or
/// 1 ns after the input before it when that is later. The inputs' log times so strictly
/// increase in the order the core took them (a balance reading is about the host time it
/// arrived at, which can be earlier than the first sample of a batch taken before it; a
/// batch can arrive after a step event later than its first sample): a reader that sorts
/// by log time, as MCAP readers do, gets that order back from a file whose channels or
/// chunks are in any order ([`crate::RECORDING_FORMAT`] 3).
pub fn log_time_after(last_ns: Option<u64>, t_ns: u64) -> u64 {
    match last_ns {
        Some(l) if t_ns <= l => l.saturating_add(1),
        _ => t_ns,
    }
}

struct WriterThread<W: Write + Seek + Send + 'static> {
    /// None only after a split failed half-way (the writer thread then stops with it).
    writer: Option<McapWriter<W>>,
    channel_ids: [u16; Topic::COUNT],
    /// Per-channel sequence numbers, continued across a split (unique over the set).
    sequences: [u32; Topic::COUNT],
    /// The recording's clock: the log time of the last core input written (continued
    /// across a split), see [`log_time_after`].
    last_input_log_ns: Option<u64>,
    shared: Arc<Shared>,
    flush_interval: Duration,
    /// Opens the next file of a split (None: the sink is not a file).
    reopen: Option<Reopen<W>>,
    write_options: RecorderOptions,
    /// Every metadata record written so far but `recorder`, repeated in the next file.
    repeated: Vec<(String, BTreeMap<String, String>)>,
    /// Messages written and dropped per topic before the current file began.
    file_base: [u64; Topic::COUNT],
    file_base_dropped: [u64; Topic::COUNT],
}

impl<W: Write + Seek + Send + 'static> WriterThread<W> {
    fn run(mut self, rx: Receiver<Command>) {
        let shared = self.shared.clone();
        let result = match self.serve(&rx) {
            Ok(()) => self.finish(),
            Err(err) => {
                // Dropping the mcap writer after a failure attempts nothing more.
                drop(self);
                Err(err)
            }
        };
        shared.stopped.store(true, Ordering::Release);
        shared.wake_senders();
        if let Err(err) = result {
            if let Ok(mut first) = shared.first_error.lock() {
                first.get_or_insert(Arc::new(err));
            }
        }
        // Messages still queued (sent while we were finishing) are lost: count them.
        while let Ok(cmd) = rx.try_recv() {
            if let Command::Message { topic, .. } = cmd {
                shared.received();
                shared.count_drop(topic);
            }
        }
    }

    /// Writes commands until Close or until every sender is gone.
    #[allow(clippy::disallowed_methods)] // the writer thread and its callers wait on the wall clock
    fn serve(&mut self, rx: &Receiver<Command>) -> Result<(), mcap::McapError> {
        let mut dirty_since: Option<Instant> = None;
        // Whether a message arrived since the thread last slept or blocked.
        let mut busy = false;
        loop {
            // In a burst, take what is queued; when the queue runs dry, sleep BATCH_WAIT
            // once before blocking. A receiver blocked in `recv` is woken by a futex call
            // in every sender's `try_send`; that ping-pong was a fifth of a run's CPU.
            let queued = match rx.try_recv() {
                Ok(cmd) => Some(cmd),
                Err(TryRecvError::Disconnected) => return Ok(()),
                Err(TryRecvError::Empty) if busy => {
                    busy = false;
                    let left = dirty_since.map_or(BATCH_WAIT, |since| {
                        self.flush_interval.saturating_sub(since.elapsed())
                    });
                    std::thread::sleep(left.min(BATCH_WAIT));
                    self.flush_if_due(&mut dirty_since)?;
                    continue;
                }
                Err(TryRecvError::Empty) => None,
            };
            let cmd = match (queued, dirty_since) {
                (Some(cmd), _) => cmd,
                (None, None) => match rx.recv() {
                    Ok(cmd) => cmd,
                    Err(_) => return Ok(()),
                },
                (None, Some(since)) => {
                    let left = self.flush_interval.saturating_sub(since.elapsed());
                    match rx.recv_timeout(left) {
                        Ok(cmd) => cmd,
                        Err(RecvTimeoutError::Timeout) => {
                            self.flush()?;
                            dirty_since = None;
                            continue;
                        }
                        Err(RecvTimeoutError::Disconnected) => return Ok(()),
                    }
                }
            };
            if matches!(cmd, Command::Message { .. }) {
                self.shared.received();
                busy = true;
            }
            match cmd {
                Command::Close => {
                    self.shared.stopped.store(true, Ordering::Release);
                    // Write what was accepted before the stop became visible.
                    loop {
                        match rx.try_recv() {
                            Ok(Command::Message {
                                topic,
                                log_time,
                                publish_time,
                                data,
                            }) => {
                                self.shared.received();
                                self.write(topic, log_time, publish_time, &data)?
                            }
                            Ok(Command::Metadata { name, entries }) => {
                                self.metadata(name, entries)?
                            }
                            Ok(Command::Flush { done }) => {
                                let _ = done.send(());
                            }
                            Ok(Command::Split { path, split }) => self.split(&path, split)?,
                            Ok(Command::Close) => {}
                            Err(TryRecvError::Empty | TryRecvError::Disconnected) => break,
                        }
                    }
                    return Ok(());
                }
                Command::Message {
                    topic,
                    log_time,
                    publish_time,
                    data,
                } => {
                    self.write(topic, log_time, publish_time, &data)?;
                    dirty_since.get_or_insert_with(Instant::now);
                }
                Command::Metadata { name, entries } => {
                    self.metadata(name, entries)?;
                    dirty_since.get_or_insert_with(Instant::now);
                }
                Command::Flush { done } => {
                    self.flush()?;
                    dirty_since = None;
                    let _ = done.send(());
                    continue;
                }
                Command::Split { path, split } => {
                    self.split(&path, split)?;
                    dirty_since = None;
                    continue;
                }
            }
            self.flush_if_due(&mut dirty_since)?;
        }
    }

    /// Flushes once the oldest unflushed write (`dirty_since`) is `flush_interval` old.
    #[allow(clippy::disallowed_methods)] // the writer thread waits on the wall clock
    fn flush_if_due(&mut self, dirty_since: &mut Option<Instant>) -> Result<(), mcap::McapError> {
        if dirty_since.is_some_and(|since| since.elapsed() >= self.flush_interval) {
            self.flush()?;
            *dirty_since = None;
        }
        Ok(())
    }

    fn write(
        &mut self,
        topic: Topic,
        log_time: Nanos,
        publish_time: Nanos,
        data: &[u8],
    ) -> Result<(), mcap::McapError> {
        let i = topic.index();
        let sequence = self.sequences[i];
        self.sequences[i] = sequence.wrapping_add(1);
        let channel_id = self.channel_ids[i];
        let log_ns = if CORE_INPUT_TOPICS.contains(&topic) {
            let l = log_time_after(self.last_input_log_ns, log_time.0);
            self.last_input_log_ns = Some(l);
            l
        } else {
            log_time.0
        };
        self.mcap()?
            .write_message(channel_id, sequence, log_ns, publish_time.0, data)?;
        self.shared.written[i].fetch_add(1, Ordering::Relaxed);
        Ok(())
    }

    fn metadata(
        &mut self,
        name: String,
        entries: BTreeMap<String, String>,
    ) -> Result<(), mcap::McapError> {
        // Closes the open chunk first.
        self.mcap()?.write_metadata(&name, &entries)?;
        if name != METADATA_RECORDER {
            match self.repeated.iter_mut().find(|(n, _)| *n == name) {
                Some(slot) => slot.1 = entries,
                None => self.repeated.push((name, entries)),
            }
        }
        Ok(())
    }

    /// Finishes this file and continues in `path` (see [`RecordSender::split`]).
    fn split(
        &mut self,
        path: &Path,
        split: BTreeMap<String, String>,
    ) -> Result<(), mcap::McapError> {
        let Some(reopen) = self.reopen.as_mut() else {
            return Err(mcap::McapError::Io(io::Error::other(
                "this recorder writes to a sink that is not a file: it cannot split",
            )));
        };
        let file = reopen(path).map_err(|e| mcap::McapError::Io(io::Error::other(e)))?;
        // Finish this file first, so that its chunk buffer and compressor are freed before
        // the next file's are allocated (the heap does not grow at each split).
        let stats = self.shared.stats();
        if let Some(mut done) = self.writer.take() {
            // This part says that the run goes on, and where: a set whose last part is
            // missing is told from a complete one by it.
            let mut next_part = BTreeMap::new();
            next_part.insert(
                "next_file".to_string(),
                path.file_name()
                    .map(|n| n.to_string_lossy().into_owned())
                    .unwrap_or_default(),
            );
            if let Some(i) = split.get("index") {
                next_part.insert("index".to_string(), i.clone());
            }
            done.write_metadata(METADATA_SPLIT_NEXT, &next_part)?;
            finish_file(
                done,
                recorder_entries(&stats, &self.file_base, &self.file_base_dropped),
            )?;
        }
        let mut next = new_mcap_file(
            CountingWriter {
                inner: file,
                shared: self.shared.clone(),
            },
            &self.write_options,
            IndexSpill::beside(path),
        )?;
        match self.repeated.iter_mut().find(|(n, _)| n == METADATA_SPLIT) {
            Some(slot) => slot.1 = split,
            None => self.repeated.push((METADATA_SPLIT.to_string(), split)),
        }
        for (name, entries) in &self.repeated {
            next.write_metadata(name, entries)?;
        }
        self.channel_ids = register_topics(&mut next)?;
        next.flush()?;
        self.writer = Some(next);
        self.file_base = stats.messages_per_topic;
        self.file_base_dropped = stats.dropped_per_topic;
        Ok(())
    }

    fn mcap(&mut self) -> Result<&mut McapWriter<W>, mcap::McapError> {
        self.writer.as_mut().ok_or_else(|| {
            mcap::McapError::Io(io::Error::other(
                "the recording was not continued after a failed split",
            ))
        })
    }

    fn flush(&mut self) -> Result<(), mcap::McapError> {
        self.mcap()?.flush()?;
        self.shared.flushes.fetch_add(1, Ordering::Relaxed);
        Ok(())
    }

    /// Writes the `"recorder"` record, the summary and footer, and syncs the file.
    fn finish(self) -> Result<(), mcap::McapError> {
        let stats = self.shared.stats();
        let entries = recorder_entries(&stats, &self.file_base, &self.file_base_dropped);
        match self.writer {
            Some(w) => finish_file(w, entries),
            None => Ok(()),
        }
    }
}

/// The `"recorder"` record of one file: its own counters (those since `base`).
fn recorder_entries(
    stats: &RecorderStats,
    base: &[u64; Topic::COUNT],
    base_dropped: &[u64; Topic::COUNT],
) -> BTreeMap<String, String> {
    let mut entries = BTreeMap::new();
    let mut dropped_total = 0;
    for topic in Topic::ALL {
        let i = topic.index();
        let dropped = stats.dropped(topic).saturating_sub(base_dropped[i]);
        dropped_total += dropped;
        entries.insert(
            format!("messages{}", topic.name()),
            stats.messages(topic).saturating_sub(base[i]).to_string(),
        );
        entries.insert(format!("dropped{}", topic.name()), dropped.to_string());
    }
    entries.insert("dropped_total".into(), dropped_total.to_string());
    entries
}

/// Writes `writer`'s `"recorder"` record (`entries`), summary and footer, and syncs its file.
fn finish_file<W: Write + Seek + Send + 'static>(
    mut writer: McapWriter<W>,
    entries: BTreeMap<String, String>,
) -> Result<(), mcap::McapError> {
    writer.flush()?;
    writer.write_metadata(METADATA_RECORDER, &entries)?;
    let mut counting = writer
        .finish()?
        .into_inner()
        .map_err(|e| mcap::McapError::Io(e.into_error()))?;
    counting.inner.sync_all_data()?;
    Ok(())
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::{
        salvage::{salvage_bytes, ReadLimits},
        tests::FillingDisk,
        METADATA_RUN_CONFIG,
    };
    use pumpbench_host_core::topics::{BalanceReading, RawBatch};

    /// Batch `i` of 4 channels × 5 samples, 48 ms after the one before.
    pub(crate) fn batch(i: u32) -> RawBatch {
        RawBatch {
            t_s: f64::from(i) * 0.048,
            t0_us: u64::from(i) * 48_000,
            dt_us: 9_600,
            sequence: i,
            channel_count: 4,
            counts: (0..20u32)
                .map(|k| ((i.wrapping_mul(2_654_435_761) ^ k.wrapping_mul(40_503)) % 4096) as u16)
                .collect(),
        }
    }

    /// Log time of batch `i`.
    pub(crate) fn batch_time(i: u32) -> Nanos {
        Nanos(u64::from(i) * 48_000_000)
    }

    /// A finished recording of `n` batches in chunks of about 1 KiB (a few batches each),
    /// with a `run_config` record; its bytes.
    pub(crate) fn recording(n: u32) -> Vec<u8> {
        let disk = FillingDisk::new(usize::MAX);
        let metadata = RunMetadata {
            run_config: BTreeMap::from([("cli_args".into(), "run --sim".into())]),
            ..RunMetadata::default()
        };
        let options = RecorderOptions {
            chunk_size_bytes: 1024,
            ..RecorderOptions::default()
        };
        let rec = Recorder::start("/mem/rec.mcap".into(), disk.clone(), &metadata, &options)
            .expect("an in-memory recorder");
        for i in 0..n {
            rec.record_blocking(batch_time(i), &batch(i)).unwrap();
        }
        let summary = rec.close().expect("the recording finishes");
        assert_eq!(summary.stats.messages(Topic::UnitRawBatch), u64::from(n));
        assert_eq!(summary.stats.total_dropped(), 0);
        disk.bytes()
    }

    fn batches(bytes: &[u8]) -> Vec<(Nanos, RawBatch)> {
        salvage_bytes(bytes, &ReadLimits::default())
            .unwrap()
            .messages
            .iter()
            .filter(|m| m.topic() == Some(Topic::UnitRawBatch))
            .map(|m| (m.log_time, serde_json::from_slice(&m.data).unwrap()))
            .collect()
    }

    #[test]
    fn every_message_reads_back_in_order_across_chunks_and_their_index() {
        let n = 300;
        let bytes = recording(n);
        let summary = mcap::Summary::read(&bytes).unwrap().expect("a summary");
        let chunks = &summary.chunk_indexes;
        assert!(chunks.len() >= 10, "{} chunks", chunks.len());
        // The index: chunks in file order, each after the one before in time, covering
        // every batch's time once.
        for w in chunks.windows(2) {
            assert!(w[0].chunk_start_offset + w[0].chunk_length <= w[1].chunk_start_offset);
            assert!(w[0].message_end_time < w[1].message_start_time, "{w:?}");
        }
        let in_chunks: u64 = (0..n)
            .map(|i| {
                let t = batch_time(i).0;
                chunks
                    .iter()
                    .filter(|c| c.message_start_time <= t && t <= c.message_end_time)
                    .count() as u64
            })
            .sum();
        assert_eq!(in_chunks, u64::from(n));
        // The messages: every batch, in order, at its time, with its sequence number.
        let salvaged = salvage_bytes(&bytes, &ReadLimits::default()).unwrap();
        assert!(salvaged.damage.is_intact(), "{:?}", salvaged.damage);
        assert!(salvaged.damage.used_index);
        let got = batches(&bytes);
        assert_eq!(got.len(), n as usize);
        for (i, (t, b)) in got.iter().enumerate() {
            assert_eq!((*t, b), (batch_time(i as u32), &batch(i as u32)));
        }
        let seqs: Vec<u32> = salvaged
            .messages
            .iter()
            .filter(|m| m.topic() == Some(Topic::UnitRawBatch))
            .map(|m| m.sequence)
            .collect();
        assert_eq!(seqs, (0..n).collect::<Vec<_>>());
        // The metadata: the caller's, the versions and the recorder's counters.
        let md = &salvaged.metadata;
        assert_eq!(md[METADATA_RUN_CONFIG]["cli_args"], "run --sim");
        assert!(md.contains_key(crate::METADATA_VERSIONS));
        assert!(md.contains_key(crate::METADATA_RECORDER));
    }

    #[test]
    fn core_inputs_are_logged_after_the_input_before_and_other_topics_at_their_own_time() {
        let disk = FillingDisk::new(usize::MAX);
        let rec = Recorder::start(
            "/mem/inputs.mcap".into(),
            disk.clone(),
            &RunMetadata::default(),
            &RecorderOptions::default(),
        )
        .unwrap();
        let reading = |t_s: f64| BalanceReading {
            t_s,
            mass_g: 1.5,
            stable: true,
            raw_line: "     1.5000 g".into(),
        };
        // A batch whose first sample is at 1 s, then a balance reading taken at 0.9 s of
        // host time, another at the same time, and a later one.
        rec.record_blocking(Nanos(1_000_000_000), &batch(0))
            .unwrap();
        rec.record_blocking(Nanos(900_000_000), &reading(0.9))
            .unwrap();
        rec.record_blocking(Nanos(900_000_000), &reading(0.9))
            .unwrap();
        rec.record_blocking(Nanos(2_000_000_000), &reading(2.0))
            .unwrap();
        // Not a core input: logged at its own time.
        rec.record_blocking(Nanos(500_000_000), &log_line())
            .unwrap();
        rec.close().unwrap();
        let m = salvage_bytes(&disk.bytes(), &ReadLimits::default())
            .unwrap()
            .messages;
        let times: Vec<(u64, u64)> = m.iter().map(|m| (m.log_time.0, m.publish_time.0)).collect();
        assert_eq!(
            times,
            [
                (1_000_000_000, 1_000_000_000),
                (1_000_000_001, 900_000_000),
                (1_000_000_002, 900_000_000),
                (2_000_000_000, 2_000_000_000),
                (500_000_000, 500_000_000),
            ]
        );
    }

    fn log_line() -> pumpbench_host_core::topics::FoxgloveLog {
        pumpbench_host_core::topics::FoxgloveLog {
            timestamp: pumpbench_host_core::topics::FoxgloveTime::from_unix_ns(500_000_000),
            level: 2,
            message: "a line".into(),
            name: "pumpbench.test".into(),
            file: String::new(),
            line: 0,
        }
    }
}
