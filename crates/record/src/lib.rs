//! Recordings: one MCAP file per run (README §"The recording", its topics and metadata in
//! §"Reference tables"), written by the recorder's writer thread, read back whole,
//! streamed, or salvaged when damaged, split into parts, and decoded into the host core's
//! inputs for replay and fit.
//!
//! Above the host core (it records the core's topics); it may not depend on tokio, the
//! links, analysis or the CLI.
//!
//! ```text
//!  link / signal / model / balance tasks
//!        │ Recorder::try_record(log_time, &msg)   (JSON-encoded on the caller;
//!        ▼                                          full queue ⇒ counted drop)
//!  bounded std::sync::mpsc queue ──▶ writer thread ──▶ mcap::Writer (zstd chunks)
//!                                    flush ≤ 500 ms, finish on close/drop/error
//! ```
//!
//! - [`topics`]: every topic, its message struct and JSON Schema.
//! - [`writer`]: [`Recorder`], [`RecordSender`], options, metadata and counters.
//! - [`reader`]: [`Recording`] (finished files) and [`StreamingReader`]
//!   (tolerates a truncated file, e.g. after SIGKILL).
//! - [`salvage`]: reads a damaged file: every intact chunk, the lost time ranges, a
//!   memory budget ([`salvage::ReadLimits`]).
//!
//! Metadata records: `"run_config"` and `"calibration"` (from the caller),
//! `"versions"` (pumpbench, protocol and mcap versions) and `"recorder"`
//! (messages and drops per topic, written on close).
#![warn(missing_docs)]

pub mod error;
mod mcap_file;
pub mod reader;
pub mod salvage;
pub mod stream;
pub mod writer;

pub use error::{ReadError, RecordError};
pub use reader::{
    count_topics, decode_all, read_tolerant, ChannelInfo, RecordedMessage, Recording, StreamEnd,
    StreamingReader, TolerantRead,
};
pub use topics::{
    BalanceReading, CycleQav, DeltaP, FoxgloveLog, FoxgloveTime, LineCodes, LinePressures, LinkGap,
    LinkStats, ModelQ, PlanResult, PlanSegment, QMeasured, RawBatch, RunSummary, SegmentStatus,
    SetpointState, SignalVolts, Topic, TopicMessage, UnitFault, UnitStatus, UnitStep,
    MESSAGE_ENCODING, RECORDING_FORMAT, SCHEMA_ENCODING,
};
pub use writer::{
    versions_metadata, RecordSender, Recorder, RecorderOptions, RecorderStats, RecordingSummary,
    RunMetadata,
};

/// Name of the caller's run configuration metadata record.
pub const METADATA_RUN_CONFIG: &str = "run_config";
/// Name of the software versions metadata record.
pub const METADATA_VERSIONS: &str = "versions";
/// Name of the calibration metadata record.
pub const METADATA_CALIBRATION: &str = "calibration";
/// Name of the recorder's own counters metadata record (written on close).
pub const METADATA_RECORDER: &str = "recorder";
/// Metadata record of a split recording's part: `index` (0, 1, …), `first_file` (the
/// name of part 0), `split_every_s` / `split_size_mb` (the policy), `t_start_s` (run
/// time at which the part begins: a cycle start; absent for part 0).
pub const METADATA_SPLIT: &str = "split";
/// Metadata record a split recording's part ends with when the run goes on in another
/// part: `index` and `next_file` of that part. The last part has none.
pub const METADATA_SPLIT_NEXT: &str = "split_next";

pub mod inputs;
pub mod output;
pub mod recording;
pub mod split;

pub use pumpbench_host_core::{topics, Nanos};

#[cfg(test)]
mod tests;
